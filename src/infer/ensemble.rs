//! Self-ensembling over the symmetries of the square: denoise the frame flipped and transposed
//! as in training (crate::io::frame::augment), undo each symmetry on its output, and combine
//! the outputs pixel by pixel. The networks are not equivariant to these symmetries, so their
//! outputs differ by a little prediction noise, which the combination reduces.
//!
//! The image is the **median** of the outputs, channel by channel (for an even count, the mean
//! of the two middle values), not their mean: next to a directly seen HDR emitter each
//! symmetry's kernels leak a little of it in their own directions, and a mean adds up those
//! leaks while a median keeps only what most outputs agree on. Measured on the large test
//! split (README, "Self-ensembles"): the same SMAPE as the mean to 4 decimals, and relMSE at
//! 16 spp 0.0133 where the mean had 0.0344. The leaves of `denoise --components` are the
//! means of the outputs' leaves (they then need not sum exactly to the median image).

use super::{denoise_frame, Denoised, LeafImages, Tiling};
use crate::data::inputs::Render;
use crate::model::Denoiser;
use anyhow::{bail, Result};
use burn::prelude::*;

pub use crate::config::ENSEMBLE_SIZES as SIZES;

/// A self-ensemble of `size` symmetries (one of `SIZES`; 1: the frame as it is).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ensemble {
    size: usize,
}

impl Ensemble {
    pub const NONE: Ensemble = Ensemble { size: 1 };

    pub fn new(size: usize) -> Result<Ensemble> {
        if !SIZES.contains(&size) {
            bail!(
                "--ensemble {size}: the number of symmetries to average must be 1 (off), 2 (flip x), 4 (flips) or 8 (flips and transposes)"
            );
        }
        Ok(Ensemble { size })
    }

    /// What a run's config asks `eval` and `denoise` for unless their `--ensemble` says
    /// otherwise (inference.ensemble, checked when the config loaded).
    pub fn configured(c: &crate::config::InferenceConfig) -> Ensemble {
        Ensemble::new(c.ensemble).expect("inference.ensemble is validated with the config")
    }

    /// `--ensemble 1,8`: each size checked, none twice.
    pub fn list(sizes: &[usize]) -> Result<Vec<Ensemble>> {
        let mut out: Vec<Ensemble> = Vec::new();
        for &n in sizes {
            let e = Ensemble::new(n)?;
            if out.contains(&e) {
                bail!("--ensemble {n} is given twice; give each size once");
            }
            out.push(e);
        }
        if out.is_empty() {
            bail!("--ensemble needs at least one size (1: off)");
        }
        Ok(out)
    }

    pub fn size(&self) -> usize {
        self.size
    }
}

/// The symmetry that undoes `t` (crate::io::frame::augment's numbering: bit 0 flip x, bit 1
/// flip y, bit 2 transpose). Flips undo themselves; after a transpose, a flip of the input's x
/// is a flip of the output's y, so the inverse swaps the two flip bits.
pub fn inverse(t: usize) -> usize {
    if t & 4 == 0 {
        t
    } else {
        4 | (t & 1) << 1 | (t & 2) >> 1
    }
}

/// `denoise_frame` on the ensemble's symmetries: the image their per-pixel median, the leaves
/// their means; a feature prefilter's output is that of the frame as given (the first pass).
pub fn denoise_ensemble(
    model: &Denoiser,
    render: &Render,
    device: &Device,
    tiling: Option<Tiling>,
    ensemble: Ensemble,
) -> Result<Denoised> {
    let mut combined = denoise_frame(model, render, device, tiling)?;
    if ensemble.size == 1 {
        return Ok(combined);
    }
    // The identity's output holds the leaves' running sums; its image moves into the list.
    let mut images = vec![std::mem::take(&mut combined.image)];
    for t in 1..ensemble.size {
        let out = denoise_frame(model, &render.augment(t), device, tiling)?;
        let undo = |plane: &[f32]| unaugment(plane, out.width, out.height, inverse(t));
        images.push(undo(&out.image));
        for (m, l) in combined.leaves.iter_mut().zip(&out.leaves) {
            add(&mut m.noisy, &undo(&l.noisy));
            add(&mut m.denoised, &undo(&l.denoised));
            if let (Some(mm), Some(lm)) = (m.mask.as_mut(), l.mask.as_ref()) {
                add(mm, &undo(lm));
            }
        }
    }
    combined.image = median(&images);
    let k = 1.0 / ensemble.size as f32;
    let scale = |p: &mut Vec<f32>| p.iter_mut().for_each(|v| *v *= k);
    for LeafImages { noisy, mask, denoised } in &mut combined.leaves {
        scale(noisy);
        scale(denoised);
        if let Some(m) = mask {
            scale(m);
        }
    }
    Ok(combined)
}

/// The element-wise median of equally long planes (for an even count, the mean of the two
/// middle values).
fn median(planes: &[Vec<f32>]) -> Vec<f32> {
    let n = planes.len();
    let mut v = vec![0f32; n];
    (0..planes[0].len())
        .map(|i| {
            v.iter_mut().zip(planes).for_each(|(x, p)| *x = p[i]);
            v.sort_unstable_by(f32::total_cmp);
            if n % 2 == 1 {
                v[n / 2]
            } else {
                0.5 * (v[n / 2 - 1] + v[n / 2])
            }
        })
        .collect()
}

/// A `[3, H, W]` plane of size `w` x `h` put through symmetry `t`.
fn unaugment(plane: &[f32], w: usize, h: usize, t: usize) -> Vec<f32> {
    let mut f = crate::io::frame::Frame::new(w, h);
    f.buffers.insert(crate::io::channels::Buffer::Color, plane.to_vec());
    crate::io::frame::augment(&f, t)
        .buffers
        .remove(&crate::io::channels::Buffer::Color)
        .expect("colour kept")
}

fn add(acc: &mut [f32], x: &[f32]) {
    acc.iter_mut().zip(x).for_each(|(a, b)| *a += b);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{MethodKind, UserDecomposition};
    use crate::io::channels::Buffer;
    use crate::io::frame::{augment, Frame};

    fn frame(w: usize, h: usize, seed: u64) -> Frame {
        let mut r = crate::rng::Rng::new(seed);
        let mut f = Frame::new(w, h);
        for b in [Buffer::Color, Buffer::Albedo, Buffer::Normal, Buffer::Depth] {
            f.buffers.insert(b, (0..b.channels() * w * h).map(|_| r.f32()).collect());
        }
        f
    }

    /// Every symmetry followed by its inverse gives back the frame, on a non-square frame.
    #[test]
    fn inverse_undoes_every_symmetry() {
        let f = frame(5, 3, 1);
        for t in 0..8 {
            let back = augment(&augment(&f, t), inverse(t));
            assert_eq!((back.width, back.height), (5, 3), "t = {t}");
            assert_eq!(back.buffers, f.buffers, "t = {t}: inverse {} does not undo it", inverse(t));
        }
        // A hand example: the transpose then flip of x; its inverse flips y then transposes.
        assert_eq!(inverse(5), 6);
        assert_eq!(inverse(6), 5);
        assert_eq!(inverse(7), 7);
    }

    /// The ensemble of 8 is the median of the eight outputs, each brought back by hand, and its
    /// leaves their mean; an ensemble of 1 is plain inference.
    #[test]
    fn ensemble_is_the_median_of_the_unaugmented_outputs() {
        let dev = crate::backend::cpu();
        let cfg = crate::model::tests_support::cfg(MethodKind::Ours, 2, UserDecomposition::None);
        let model = Denoiser::new_seeded(&cfg, &dev, 3).unwrap();
        let render = Render::pixels_only(frame(12, 8, 2));
        let one = denoise_ensemble(&model, &render, &dev, None, Ensemble::NONE).unwrap();
        assert_eq!(one.image, denoise_frame(&model, &render, &dev, None).unwrap().image);
        let eight = denoise_ensemble(&model, &render, &dev, None, Ensemble::new(8).unwrap()).unwrap();
        let back = |plane: Vec<f32>, w: usize, h: usize, t: usize| {
            let mut f = Frame::new(w, h);
            f.buffers.insert(Buffer::Color, plane);
            augment(&f, inverse(t)).buffers.remove(&Buffer::Color).unwrap()
        };
        let mut members = Vec::new();
        let mut leaf_mean = vec![0f32; 3 * 12 * 8];
        let mut spread = 0f32;
        for t in 0..8 {
            let out = denoise_frame(&model, &render.augment(t), &dev, None).unwrap();
            let (w, h) = (out.width, out.height);
            let leaf = back(out.leaves[1].denoised.clone(), w, h, t);
            leaf_mean.iter_mut().zip(&leaf).for_each(|(a, b)| *a += b / 8.0);
            let image = back(out.image, w, h, t);
            spread = spread.max(image.iter().zip(&one.image).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max));
            members.push(image);
        }
        // The median by hand: the mean of the 4th and 5th smallest of each value's 8.
        for (i, got) in eight.image.iter().enumerate() {
            let mut v: Vec<f32> = members.iter().map(|m| m[i]).collect();
            v.sort_by(|a, b| a.partial_cmp(b).unwrap());
            let want = 0.5 * (v[3] + v[4]);
            assert!((got - want).abs() < 1e-6, "value {i}: {got}, the median of {v:?} is {want}");
        }
        let err = leaf_mean
            .iter()
            .zip(&eight.leaves[1].denoised)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(err < 1e-5, "the ensemble's leaf differs from the naive mean by {err}");
        // The outputs under the symmetries do differ (the test would pass trivially otherwise).
        assert!(spread > 1e-4, "the symmetric outputs are identical ({spread})");
    }

    #[test]
    fn median_by_hand() {
        let planes = vec![vec![1.0, 5.0], vec![3.0, -1.0], vec![2.0, 100.0]];
        assert_eq!(median(&planes), vec![2.0, 5.0]);
        assert_eq!(median(&planes[..2]), vec![2.0, 2.0]);
        // One outlier of eight moves a median by at most the gap between its middle values.
        let mut eight: Vec<Vec<f32>> = (0..8).map(|k| vec![k as f32]).collect();
        eight[7][0] = 1e6;
        assert_eq!(median(&eight), vec![3.5]);
    }

    #[test]
    fn sizes_other_than_1_2_4_8_are_refused() {
        for n in [0, 3, 5, 16] {
            let e = Ensemble::new(n).unwrap_err().to_string();
            assert!(e.contains("--ensemble") && e.contains("1 (off)"), "{e}");
        }
    }
}
