//! Inference on whole frames: one fixed sequence (pad to a multiple of 4 by edge replication ->
//! network -> crop), optionally in overlapping tiles so memory stays bounded on large frames.

pub mod classical;
pub mod denoise;
pub mod ensemble;
pub mod oidn;

use crate::backend::to_vec;
use crate::data::inputs::Render;
use crate::io::frame::crop_plane;
use crate::model::Denoiser;
use anyhow::{bail, Result};
use burn::prelude::*;

/// The U-Net has 3 scales: inputs must be multiples of 4.
pub use crate::model::blocks::SIZE_MULTIPLE;

/// Per-leaf images of a denoised frame, each `[3, H, W]`.
#[derive(Debug, Clone)]
pub struct LeafImages {
    pub noisy: Vec<f32>,
    pub mask: Option<Vec<f32>>,
    pub denoised: Vec<f32>,
}

#[derive(Debug, Clone)]
pub struct Denoised {
    pub width: usize,
    pub height: usize,
    /// `[3, H, W]` linear radiance.
    pub image: Vec<f32>,
    pub leaves: Vec<LeafImages>,
    /// The feature prefilter's albedo and normal `[6, H, W]` (models with
    /// `model.feature_prefilter`), of the frame as given (an ensemble keeps its first pass's).
    pub prefiltered: Option<Vec<f32>>,
}

/// Tiling: square tiles of `tile` pixels, of which `overlap` on each side are discarded.
#[derive(Debug, Clone, Copy)]
pub struct Tiling {
    pub tile: usize,
    pub overlap: usize,
}

impl Tiling {
    /// The default tile side for a model (`denoise --tile`). Each tile's context is computed
    /// again by its neighbours, so larger tiles cost less time and more memory: on a 1024x1024
    /// frame the shipped pixel models took up to 1.9x as long in 512 px tiles as whole
    /// (`kpal-c-dropout`, with the smallest overlap, about even), at 1.0-2.5 GiB whole
    /// (docs/benchmarks.md, 2026-12-22). Sample-based models keep 512: their per-sample
    /// activations doubled the peak (5.8 against 2.9 GiB for S-LD-C4 at 8 spp) for no gain in
    /// time.
    pub fn default_tile(model: &Denoiser) -> usize {
        if model.is_sample_based() {
            512
        } else {
            1024
        }
    }

    /// Checked for every frame, whether or not it is larger than a tile.
    pub fn check(&self) -> Result<()> {
        if self.tile % SIZE_MULTIPLE != 0 || self.overlap % SIZE_MULTIPLE != 0 || self.tile <= 2 * self.overlap {
            bail!(
                "--tile {} and --overlap {}: both must be multiples of 4 and the tile larger than twice the overlap (e.g. --tile {})",
                self.tile,
                self.overlap,
                (2 * self.overlap + 64).div_ceil(SIZE_MULTIPLE) * SIZE_MULTIPLE
            );
        }
        Ok(())
    }
}

/// Denoise a frame of any size >= 1x1. With `tiling`, frames larger than a tile are cut into
/// overlapping tiles whose centres are stitched together.
pub fn denoise_frame(model: &Denoiser, render: &Render, device: &Device, tiling: Option<Tiling>) -> Result<Denoised> {
    let frame = &render.frame;
    if let Some(t) = tiling {
        t.check()?;
    }
    match tiling {
        Some(t) if frame.width > t.tile || frame.height > t.tile => denoise_tiled(model, render, device, t),
        _ => denoise_whole(model, render, device),
    }
}

fn denoise_whole(model: &Denoiser, render: &Render, device: &Device) -> Result<Denoised> {
    let padded = render.pad(SIZE_MULTIPLE);
    let inputs = model.inputs(&[&padded], device)?;
    let out = model.forward(&inputs);
    let (pw, ph, w, h) = (padded.frame.width, padded.frame.height, render.frame.width, render.frame.height);
    let crop = |t: Tensor<4>| crop_plane(&to_vec(t), 3, pw, ph, 0, 0, w, h);
    let features = crate::model::prefilter::FILTERED;
    Ok(Denoised {
        width: w,
        height: h,
        prefiltered: out.prefiltered.map(|t| crop_plane(&to_vec(t), features, pw, ph, 0, 0, w, h)),
        image: crop(out.image),
        leaves: out
            .leaves
            .into_iter()
            .map(|l| LeafImages {
                noisy: crop(l.noisy),
                mask: l.mask.map(crop),
                denoised: crop(l.denoised),
            })
            .collect(),
    })
}

fn denoise_tiled(model: &Denoiser, render: &Render, device: &Device, t: Tiling) -> Result<Denoised> {
    let (w, h) = (render.frame.width, render.frame.height);
    let core = t.tile - 2 * t.overlap;
    let mut out: Option<Denoised> = None;
    for cy in (0..h).step_by(core) {
        for cx in (0..w).step_by(core) {
            let (x0, y0) = (cx.saturating_sub(t.overlap), cy.saturating_sub(t.overlap));
            let (x1, y1) = ((cx + core + t.overlap).min(w), (cy + core + t.overlap).min(h));
            let (tw, th) = (x1 - x0, y1 - y0);
            let tile = denoise_whole(model, &render.crop(x0, y0, tw, th), device)?;
            let acc = out.get_or_insert_with(|| Denoised {
                width: w,
                height: h,
                image: vec![0.0; 3 * w * h],
                prefiltered: tile.prefiltered.as_ref().map(|p| vec![0.0; p.len() / (tw * th) * w * h]),
                leaves: tile
                    .leaves
                    .iter()
                    .map(|l| LeafImages {
                        noisy: vec![0.0; 3 * w * h],
                        mask: l.mask.as_ref().map(|_| vec![0.0; 3 * w * h]),
                        denoised: vec![0.0; 3 * w * h],
                    })
                    .collect(),
            });
            let (ex, ey) = ((cx + core).min(w), (cy + core).min(h));
            let paste = |dst: &mut [f32], src: &[f32]| {
                for c in 0..src.len() / (tw * th) {
                    for y in cy..ey {
                        for x in cx..ex {
                            dst[c * w * h + y * w + x] = src[c * tw * th + (y - y0) * tw + (x - x0)];
                        }
                    }
                }
            };
            paste(&mut acc.image, &tile.image);
            if let (Some(a), Some(p)) = (acc.prefiltered.as_mut(), tile.prefiltered.as_ref()) {
                paste(a, p);
            }
            for (a, l) in acc.leaves.iter_mut().zip(&tile.leaves) {
                paste(&mut a.noisy, &l.noisy);
                paste(&mut a.denoised, &l.denoised);
                if let (Some(am), Some(lm)) = (a.mask.as_mut(), l.mask.as_ref()) {
                    paste(am, lm);
                }
            }
        }
    }
    out.ok_or_else(|| anyhow::anyhow!("empty frame"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{MethodKind, ModelConfig, SldVariant};
    use crate::io::channels::Buffer;
    use crate::io::frame::Frame;

    /// A frame whose depth range differs between its halves (0-1 left, 10-50 right), so that
    /// per-tile depth normalisation would differ from the whole frame's.
    fn frame(w: usize, h: usize, seed: u64) -> Frame {
        let mut r = crate::rng::Rng::new(seed);
        let mut f = Frame::new(w, h);
        for b in [Buffer::Color, Buffer::Albedo, Buffer::Normal] {
            f.buffers.insert(b, (0..b.channels() * w * h).map(|_| r.f32()).collect());
        }
        let depth = (0..w * h)
            .map(|i| if i % w < w / 2 { r.f32() } else { 10.0 + 40.0 * r.f32() })
            .collect();
        f.buffers.insert(Buffer::Depth, depth);
        f
    }

    /// Tiled denoising at the default overlap (the model's receptive radius) equals
    /// whole-frame denoising to float precision (1e-5 relative) for KPAL-C, Ours-C2 and S-LD.
    #[test]
    fn tiled_equals_whole_frame_at_the_default_overlap() {
        let dev = crate::backend::cpu();
        let cases = [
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
                method: MethodKind::Sld,
                components: 2,
                width: 4,
                kernel_size: 3,
                sld_variant: SldVariant::Improved,
                ..Default::default()
            },
            // The input transform: the exposure of the whole frame in every tile, and a clamp
            // (on a frame with a firefly every 23 pixels) whose window the overlap must cover.
            ModelConfig {
                method: MethodKind::Kpal,
                components: 1,
                width: 4,
                kernel_size: 3,
                normalize_exposure: true,
                firefly_clamp: Some(3.0),
                ..Default::default()
            },
            // A feature prefilter in front, whose radius the overlap must cover too, with
            // the kernels filtering the colour demodulated by the prefiltered albedo, blended
            // per pixel with the plain filtering.
            ModelConfig {
                method: MethodKind::Kpal,
                components: 1,
                width: 4,
                kernel_size: 3,
                demodulate_albedo: true,
                demodulation_blend: true,
                feature_prefilter: Some(crate::config::PrefilterConfig {
                    width: 4,
                    kernel_size: 5,
                    kernel_scales: 2,
                }),
                ..Default::default()
            },
        ];
        for cfg in cases {
            let model = Denoiser::new_seeded(&cfg, &dev, 4).unwrap();
            // The default tile: 512 for the sample-based S-LD, whose activations per sample
            // double its memory at 1024, else 1024; larger than twice any default overlap.
            let default_tile = Tiling::default_tile(&model);
            assert_eq!(default_tile, if cfg.method == MethodKind::Sld { 512 } else { 1024 }, "{cfg:?}");
            let overlap = crate::model::receptive::default_overlap(&cfg);
            Tiling {
                tile: default_tile,
                overlap,
            }
            .check()
            .unwrap();
            let tile = 2 * overlap + 24;
            let (w, h) = (tile + 40, tile / 2 + 30);
            let samples = model.is_sample_based().then(|| (0..2).map(|s| frame(w, h, 10 + s)).collect());
            let mut pixels = frame(w, h, 1);
            if cfg.firefly_clamp.is_some() {
                let c = pixels.buffers.get_mut(&crate::io::channels::Buffer::Color).unwrap();
                c.iter_mut().step_by(23).for_each(|v| *v = *v * 50.0 + 10.0);
            }
            let render = Render::new(pixels, samples);
            let whole = denoise_frame(&model, &render, &dev, None).unwrap();
            let tiled = denoise_frame(&model, &render, &dev, Some(Tiling { tile, overlap })).unwrap();
            let max = whole
                .image
                .iter()
                .zip(&tiled.image)
                .map(|(a, b)| (a - b).abs() / (1.0 + a.abs()))
                .fold(0.0f32, f32::max);
            assert!(max < 1e-5, "{cfg:?}: tiled differs from whole by {max} (overlap {overlap})");
            assert_eq!(whole.prefiltered.is_some(), cfg.feature_prefilter.is_some());
            if let (Some(a), Some(b)) = (&whole.prefiltered, &tiled.prefiltered) {
                assert_eq!(a.len(), 6 * w * h);
                let max = a.iter().zip(b).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
                assert!(max < 1e-5, "the tiled prefiltered features differ by {max}");
            }
        }
    }
}
