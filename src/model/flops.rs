//! Convolution FLOP counts of a forward pass (2 FLOPs per multiply-add), from the architecture
//! as built in this crate. Benchmarks divide them by measured times to report GFLOP/s; a
//! training step counts 3x the forward (forward, and backward for inputs and weights).

use crate::config::{MethodKind, ModelConfig, SldVariant, UserDecomposition};
use crate::model::blocks::ENCODER_INPUT;
use crate::model::sld::SAMPLE_INPUT;

/// FLOPs of a k x k convolution `cin -> cout` producing `pixels` outputs, per image.
fn conv(cin: usize, cout: usize, k: usize, pixels: usize) -> f64 {
    2.0 * (cin * cout * k * k) as f64 * pixels as f64
}

/// The 3-scale U-Net of [`crate::model::blocks::UNet`] on an `h x w` image.
pub fn unet(cin: usize, w: usize, pixels: usize) -> f64 {
    let (p0, p1, p2) = (pixels, pixels / 4, pixels / 16);
    conv(cin, w, 3, p0)
        + conv(w, w, 3, p0)
        + conv(w, 2 * w, 2, p1)
        + 2.0 * conv(2 * w, 2 * w, 3, p1)
        + conv(2 * w, 4 * w, 2, p2)
        + 2.0 * conv(4 * w, 4 * w, 3, p2)
        + conv(6 * w, 2 * w, 3, p1)
        + conv(2 * w, 2 * w, 3, p1)
        + conv(3 * w, w, 3, p0)
        + conv(w, w, 3, p0)
}

fn resblock(w: usize, pixels: usize) -> f64 {
    2.0 * conv(w, w, 3, pixels)
}

fn encoder(w: usize, pixels: usize) -> f64 {
    conv(ENCODER_INPUT, w, 3, pixels) + 2.0 * resblock(w, pixels)
}

fn kpal(features: usize, w: usize, k: usize, scales: usize, pixels: usize) -> f64 {
    let ch = [w, 2 * w, 4 * w];
    let mut f = unet(3 + features, w, pixels);
    for (s, &c) in ch.iter().enumerate().take(scales) {
        let p = pixels >> (2 * s);
        f += conv(c, k * k, 1, p);
        if s + 1 < scales {
            f += conv(c, 1, 1, p);
        }
    }
    f
}

fn decomposer(w: usize, pixels: usize) -> f64 {
    unet(3 + w, w, pixels) + conv(w, 3, 1, pixels) + 2.0 * resblock(w, pixels)
}

/// Forward convolution FLOPs of a whole model on `batch` images of `pixels` pixels with `spp`
/// samples (S-LD only).
pub fn model_forward(cfg: &ModelConfig, batch: usize, pixels: usize, spp: usize) -> f64 {
    let (w, k) = (cfg.width, cfg.kernel_size);
    let b = batch as f64;
    match cfg.method {
        MethodKind::Kpal => {
            let n = if cfg.user_decomposition == UserDecomposition::None {
                1.0
            } else {
                2.0
            };
            n * b * (encoder(w, pixels) + kpal(w, w, k, cfg.kernel_scales, pixels))
        }
        MethodKind::Ours => {
            let kk = cfg.components as f64;
            b * (encoder(w, pixels) + (kk - 1.0) * decomposer(w, pixels) + kk * kpal(w, w, k, cfg.kernel_scales, pixels))
        }
        MethodKind::Sld => {
            let layers = cfg.components;
            let s = spp as f64;
            let e = 32;
            match cfg.sld_variant {
                SldVariant::Original => {
                    let ctx = 2 * w;
                    b * (s * (conv(SAMPLE_INPUT, e, 1, pixels) + 2.0 * conv(e, e, 1, pixels))
                        + unet(e, ctx, pixels)
                        + s * (conv(e + ctx, 32, 1, pixels) + conv(32, 16, 1, pixels) + conv(16, layers, 1, pixels))
                        + layers as f64 * (conv(e + ctx, 4 * w, 1, pixels) + conv(4 * w, 4 * w, 1, pixels) + conv(4 * w, k * k, 1, pixels)))
                }
                SldVariant::Improved => {
                    let ctx = (w / 2).max(1);
                    b * (s * conv(SAMPLE_INPUT, e, 1, pixels)
                        + unet(e, ctx, pixels)
                        + s * conv(e + ctx, layers, 1, pixels)
                        + layers as f64 * (conv(e + ctx, w, 1, pixels) + kpal(w, w, k, cfg.kernel_scales, pixels)))
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unet_by_hand() {
        // cin 1, w 1, 4x4 image (16 px): full-res convs 1*1*9*16 x4 (enc0 a,b; dec0 b) ... by hand:
        // enc0: 9*16 + 9*16; down0: 1*2*4*4=8 per px * 4 px; enc1: 2*(2*2*9)*4; down1: 2*4*4 * 1;
        // bottleneck: 2*(4*4*9)*1; dec1: 6*2*9*4 + 2*2*9*4; dec0: 3*1*9*16 + 1*1*9*16.
        let macs = 9 * 16 + 9 * 16 + 8 * 4 + 2 * 36 * 4 + 32 + 2 * 144 + 108 * 4 + 36 * 4 + 27 * 16 + 9 * 16;
        assert_eq!(unet(1, 1, 16), 2.0 * macs as f64);
    }
}
