//! Receptive radius of every model, counted from its blocks: how far (in pixels of the input)
//! a pixel's output can depend on the input. Tiled inference needs at least this much context
//! on each side of a tile to equal whole-frame inference; `denoise`'s default `--overlap` is
//! this radius rounded up to a multiple of 4. The counts are upper bounds (every coarse-scale
//! step is charged its full footprint); a test checks them against impulse responses.

use crate::config::{MethodKind, ModelConfig, SldVariant};

/// A 3x3 convolution at a scale of `s` input pixels per pixel.
const fn conv3(s: usize) -> usize {
    s
}

/// The 3-scale U-Net (`blocks::UNet`): two 3x3 convs per level, 2x2 stride-2 convs down,
/// nearest up-sampling (each charged the coarse scale's full pixel).
pub const UNET: usize = {
    let enc0 = 2 * conv3(1);
    let down0 = 1;
    let enc1 = 2 * conv3(2);
    let down1 = 2;
    let bottleneck = 2 * conv3(4);
    let up1 = 4;
    let dec1 = 2 * conv3(2);
    let up0 = 2;
    let dec0 = 2 * conv3(1);
    enc0 + down0 + enc1 + down1 + bottleneck + up1 + dec1 + up0 + dec0
};

/// The feature encoder: a 3x3 lift and 2 residual blocks of two 3x3 convs.
pub const ENCODER: usize = 1 + 2 * 2;

/// A residual block: two 3x3 convs.
pub const RES_BLOCK: usize = 2;

/// The shared KPAL denoiser with `k`x`k` kernels at `scales` scales: its U-Net, the kernels at
/// the coarsest scale (k/2 pixels there), the 2x2 averaging down and nearest up to reach it,
/// and the last `up(down(fine))` of the scale combination.
pub fn kpal(k: usize, scales: usize) -> usize {
    let coarse = 1usize << (scales - 1);
    UNET + (k / 2) * coarse + 2 * coarse + 2
}

/// The radius of a model of this config. A firefly clamp (`model.firefly_clamp`) adds the
/// half-width of its neighbourhood in front of everything, a feature prefilter
/// (`model.feature_prefilter`) its own KPAL radius. (The exposure scale of
/// `model.normalize_exposure` comes from the whole frame and is handed to every tile, so it
/// adds nothing here.)
pub fn radius(cfg: &ModelConfig) -> usize {
    let denoiser = kpal(cfg.kernel_size, cfg.kernel_scales);
    // A feature prefilter (a KPAL network of its own) reads the clamped colour, and the
    // model reads its output.
    let prefilter = cfg.feature_prefilter.map_or(0, |p| kpal(p.kernel_size, p.kernel_scales));
    let front = prefilter
        + if cfg.firefly_clamp.is_some() {
            crate::data::transform::FIREFLY_WINDOW / 2
        } else {
            0
        };
    match cfg.method {
        MethodKind::Kpal => front + ENCODER + denoiser,
        MethodKind::Ours => {
            let depth = crate::model::tree::Topology::new(cfg.components).levels() - 1;
            front + ENCODER + depth * (UNET + RES_BLOCK) + denoiser
        }
        // Per-sample 1x1 layers add nothing; the context U-Net does.
        MethodKind::Sld => match cfg.sld_variant {
            SldVariant::Original => UNET + cfg.kernel_size / 2,
            SldVariant::Improved => UNET + denoiser,
        },
    }
}

/// The default tile overlap for a model: its radius rounded up to a multiple of 4.
pub fn default_overlap(cfg: &ModelConfig) -> usize {
    radius(cfg).div_ceil(super::blocks::SIZE_MULTIPLE) * super::blocks::SIZE_MULTIPLE
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::inputs::Render;
    use crate::io::channels::Buffer;
    use crate::io::frame::Frame;
    use crate::model::Denoiser;

    fn frame(n: usize, seed: u64) -> Frame {
        let mut r = crate::rng::Rng::new(seed);
        let mut f = Frame::new(n, n);
        for b in [Buffer::Color, Buffer::Albedo, Buffer::Normal, Buffer::Depth] {
            f.buffers.insert(b, (0..b.channels() * n * n).map(|_| r.f32()).collect());
        }
        f
    }

    /// An impulse at the centre changes the output only within the counted radius (Chebyshev
    /// distance), for every kind of model. Outside it the output is bit-for-bit unchanged up
    /// to 1e-6 relative (the same arithmetic on the same inputs).
    #[test]
    fn impulse_response_stays_within_the_radius() {
        let dev = crate::backend::cpu();
        let cases: Vec<ModelConfig> = vec![
            ModelConfig {
                method: MethodKind::Kpal,
                components: 1,
                width: 4,
                kernel_size: 5,
                ..Default::default()
            },
            ModelConfig {
                method: MethodKind::Ours,
                components: 2,
                width: 4,
                kernel_size: 3,
                ..Default::default()
            },
            ModelConfig {
                method: MethodKind::Kpal,
                components: 1,
                width: 4,
                kernel_size: 3,
                // Low enough that the brighter tenth of the background is clamped, so that
                // the impulse moves its neighbours' limits 3 px away.
                firefly_clamp: Some(1.5),
                ..Default::default()
            },
            ModelConfig {
                method: MethodKind::Ours,
                components: 4,
                width: 4,
                kernel_size: 3,
                ..Default::default()
            },
            ModelConfig {
                method: MethodKind::Kpal,
                components: 1,
                width: 4,
                kernel_size: 3,
                feature_prefilter: Some(crate::config::PrefilterConfig {
                    width: 4,
                    kernel_size: 5,
                    kernel_scales: 3,
                }),
                ..Default::default()
            },
            ModelConfig {
                method: MethodKind::Sld,
                components: 2,
                width: 4,
                kernel_size: 3,
                sld_variant: SldVariant::Improved,
                ..Default::default()
            },
            ModelConfig {
                method: MethodKind::Sld,
                components: 2,
                width: 4,
                kernel_size: 9,
                sld_variant: SldVariant::Original,
                ..Default::default()
            },
        ];
        for cfg in cases {
            let model = Denoiser::new_seeded(&cfg, &dev, 11).unwrap();
            let r = radius(&cfg);
            let n = (2 * r + 24).div_ceil(4) * 4;
            let (c, s) = (n / 2, 2);
            let make = |poke: bool| {
                let samples: Vec<Frame> = (0..s)
                    .map(|i| {
                        let mut f = frame(n, 100 + i as u64);
                        if poke {
                            for ch in 0..3 {
                                f.buffers.get_mut(&Buffer::Color).unwrap()[ch * n * n + c * n + c] += 5.0;
                            }
                        }
                        f
                    })
                    .collect();
                let mut pixel = frame(n, 1);
                if poke {
                    for ch in 0..3 {
                        pixel.buffers.get_mut(&Buffer::Color).unwrap()[ch * n * n + c * n + c] += 5.0;
                    }
                }
                Render::new(pixel, model.is_sample_based().then_some(samples))
            };
            let a = crate::infer::denoise_frame(&model, &make(false), &dev, None).unwrap().image;
            let b = crate::infer::denoise_frame(&model, &make(true), &dev, None).unwrap().image;
            let mut reach = 0;
            for ch in 0..3 {
                for y in 0..n {
                    for x in 0..n {
                        let i = ch * n * n + y * n + x;
                        let d = (a[i] - b[i]).abs();
                        let dist = x.abs_diff(c).max(y.abs_diff(c));
                        if d > 1e-6 * (1.0 + a[i].abs()) {
                            reach = reach.max(dist);
                        }
                    }
                }
            }
            assert!(reach > 0, "{cfg:?}: the impulse changed nothing");
            assert!(
                reach <= r,
                "{cfg:?}: the output moved {reach} px away, beyond the counted radius {r}"
            );
        }
    }

    /// The default overlaps of the shipped models, as the README quotes them.
    #[test]
    fn shipped_models_default_overlaps() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
        for (name, want) in [
            ("kpal-c", 96),
            ("kpal-c-albedo", 96),
            ("kpal-c-dropout", 56),
            ("ours-c2", 84),
            ("ours-c4", 116),
        ] {
            let cfg = crate::config::Config::load(&root.join(name).join("config.toml"), &[]).unwrap();
            assert_eq!(default_overlap(&cfg.model), want, "{name}");
        }
    }
}
