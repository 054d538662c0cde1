//! Convolution FLOP counts of a forward pass (2 FLOPs per multiply-add), counted by running the
//! networks themselves on a constant 4x4 input (one image) while `ops::count_conv_flops`
//! tallies every convolution they run (its weight's shape times its output's size). Nothing
//! here describes the architecture a second time: a change to a network changes its count.
//! Every convolution's output has (side/4)^2 times the pixels of the 4x4 case at any side that
//! is a multiple of 4 (a frame of another side is padded to one, as inference does), and the
//! count is linear in the batch, so the 4x4 count scales exactly. It includes what runs: the
//! decomposition module's 1x1 mask head runs twice, once more on the detached U-Net output for
//! the variance penalty. Benchmarks divide the counts by measured times to report GFLOP/s; a
//! training step counts 3x the forward (forward, and backward for inputs and weights).

use super::blocks::UNet;
use super::Denoiser;
use crate::config::ModelConfig;
use crate::data::inputs::Render;
use crate::io::channels::Buffer;
use crate::io::frame::Frame;
use crate::ops::count_conv_flops;
use anyhow::Result;
use burn::prelude::*;

/// How many times the 4x4 count a frame of `side`^2 pixels (padded to a multiple of 4) costs.
fn scale(side: usize) -> f64 {
    let padded = side.div_ceil(super::blocks::SIZE_MULTIPLE) * super::blocks::SIZE_MULTIPLE;
    ((padded / 4) * (padded / 4)) as f64
}

/// The 3-scale U-Net of [`UNet`] (`cin` inputs, widths w/2w/4w) on `batch` images of `side`^2
/// pixels.
pub fn unet(cin: usize, w: usize, side: usize, batch: usize) -> f64 {
    let device = crate::backend::cpu();
    let net = super::built(|| UNet::new(cin, w, &device));
    let x: Tensor<4> = Tensor::zeros([1, cin, 4, 4], &device);
    count_conv_flops(|| net.forward(x)).1 * scale(side) * batch as f64
}

/// A frame of `side`^2 pixels with every buffer at 0.5 (and `spp` per-sample frames).
fn constant_render(side: usize, spp: Option<usize>) -> Render {
    let frame = || {
        let mut f = Frame::new(side, side);
        for b in Buffer::ALL {
            f.buffers.insert(b, vec![0.5; b.channels() * side * side]);
        }
        f
    };
    Render::new(frame(), spp.map(|s| (0..s).map(|_| frame()).collect()))
}

/// Forward convolution FLOPs of `model` on `batch` images of `side`^2 pixels (padded to a
/// multiple of 4), with `spp` samples per pixel for the sample-based S-LD.
pub fn forward(model: &Denoiser, batch: usize, side: usize, spp: usize, device: &Device) -> Result<f64> {
    let render = constant_render(4, model.is_sample_based().then_some(spp));
    let inputs = model.inputs(&[&render], device)?;
    Ok(count_conv_flops(|| model.forward(&inputs)).1 * scale(side) * batch as f64)
}

/// [`forward`] for a fresh model of `cfg` on the CPU.
pub fn model_forward(cfg: &ModelConfig, batch: usize, side: usize, spp: usize) -> Result<f64> {
    let device = crate::backend::cpu();
    forward(&Denoiser::new(cfg, &device)?, batch, side, spp, &device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::MethodKind;

    #[test]
    fn unet_by_hand() {
        // cin 1, w 1, 4x4 image (16 px), multiply-adds by hand:
        // enc0: 9*16 + 9*16; down0: 1*2*4 per px * 4 px; enc1: 2*(2*2*9)*4; down1: 2*4*4 * 1;
        // bottleneck: 2*(4*4*9)*1; dec1: 6*2*9*4 + 2*2*9*4; dec0: 3*1*9*16 + 1*1*9*16.
        let macs = 9 * 16 + 9 * 16 + 8 * 4 + 2 * 36 * 4 + 32 + 2 * 144 + 108 * 4 + 36 * 4 + 27 * 16 + 9 * 16;
        assert_eq!(unet(1, 1, 4, 1), 2.0 * macs as f64);
        assert_eq!(unet(1, 1, 4, 3), 3.0 * 2.0 * macs as f64, "linear in the batch");
    }

    #[test]
    fn kpal_c_by_hand() {
        // KPAL-C, width 2, kernel 3, 1 scale, on 4x4: the feature encoder (lift 10->2 3x3,
        // two residual blocks of two 2->2 3x3), the backbone U-Net on colour 3 + features 2,
        // and the 1x1 kernel head 2 -> 9.
        let cfg = ModelConfig {
            method: MethodKind::Kpal,
            components: 1,
            width: 2,
            kernel_size: 3,
            kernel_scales: 1,
            ..Default::default()
        };
        let px = 16.0;
        let encoder = 2.0 * (10.0 * 2.0 * 9.0 + 4.0 * 2.0 * 2.0 * 9.0) * px;
        let head = 2.0 * (2.0 * 9.0) * px;
        let want = encoder + unet(5, 2, 4, 1) + head;
        assert_eq!(model_forward(&cfg, 1, 4, 1).unwrap(), want);
        assert_eq!(model_forward(&cfg, 2, 4, 1).unwrap(), 2.0 * want);
    }

    #[test]
    fn counts_scale_with_the_frame_as_a_full_count_does() {
        // The 4x4 count scaled to 12x12 equals a count of the network run at 12x12, and a side
        // of 10 costs what its padded 12 does.
        let device = crate::backend::cpu();
        let net = crate::model::built(|| UNet::new(3, 2, &device));
        let x: Tensor<4> = Tensor::zeros([2, 3, 12, 12], &device);
        let full = count_conv_flops(|| net.forward(x)).1;
        assert_eq!(unet(3, 2, 12, 2), full);
        assert_eq!(unet(3, 2, 10, 2), full);
        let cfg = ModelConfig {
            method: MethodKind::Ours,
            components: 3,
            width: 2,
            ..Default::default()
        };
        let model = Denoiser::new(&cfg, &device).unwrap();
        let render = constant_render(12, None);
        let inputs = model.inputs(&[&render], &device).unwrap();
        let full = count_conv_flops(|| model.forward(&inputs)).1;
        assert_eq!(forward(&model, 1, 12, 1, &device).unwrap(), full);
    }

    #[test]
    fn more_components_cost_more() {
        let cfg = |method, components| ModelConfig {
            method,
            components,
            width: 4,
            ..Default::default()
        };
        let kpal = model_forward(&cfg(MethodKind::Kpal, 1), 1, 8, 1).unwrap();
        let c2 = model_forward(&cfg(MethodKind::Ours, 2), 1, 8, 1).unwrap();
        let c4 = model_forward(&cfg(MethodKind::Ours, 4), 1, 8, 1).unwrap();
        let sld = model_forward(&cfg(MethodKind::Sld, 2), 1, 8, 4).unwrap();
        assert!(kpal > 0.0 && c2 > kpal && c4 > c2 && sld > 0.0, "{kpal} {c2} {c4} {sld}");
        // The decomposition's cost: K - 1 decomposition modules and K passes of the denoiser.
        let one_module_and_pass = c2 - kpal;
        assert!((c4 - kpal - 3.0 * one_module_and_pass).abs() < 1e-6 * c4, "{kpal} {c2} {c4}");
    }
}
