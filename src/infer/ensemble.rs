//! Self-ensembling over the symmetries of the square: denoise the frame flipped and transposed
//! as in training (crate::io::frame::augment), undo each symmetry on its output and average.
//! The networks are not equivariant to these symmetries, so their outputs differ by a little
//! prediction noise, which the mean reduces; the kernels still filter the input's radiance,
//! so the mean stays a per-pixel weighted mean of noisy pixels (weights summing to one).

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

/// `denoise_frame` averaged over the ensemble's symmetries. Leaves are averaged like the image.
pub fn denoise_ensemble(
    model: &Denoiser,
    render: &Render,
    device: &Device,
    tiling: Option<Tiling>,
    ensemble: Ensemble,
) -> Result<Denoised> {
    let mut mean = denoise_frame(model, render, device, tiling)?;
    for t in 1..ensemble.size {
        let out = denoise_frame(model, &render.augment(t), device, tiling)?;
        let undo = |plane: &[f32]| unaugment(plane, out.width, out.height, inverse(t));
        add(&mut mean.image, &undo(&out.image));
        for (m, l) in mean.leaves.iter_mut().zip(&out.leaves) {
            add(&mut m.noisy, &undo(&l.noisy));
            add(&mut m.denoised, &undo(&l.denoised));
            if let (Some(mm), Some(lm)) = (m.mask.as_mut(), l.mask.as_ref()) {
                add(mm, &undo(lm));
            }
        }
    }
    let k = 1.0 / ensemble.size as f32;
    let scale = |p: &mut Vec<f32>| p.iter_mut().for_each(|v| *v *= k);
    scale(&mut mean.image);
    for LeafImages { noisy, mask, denoised } in &mut mean.leaves {
        scale(noisy);
        scale(denoised);
        if let Some(m) = mask {
            scale(m);
        }
    }
    Ok(mean)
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

    /// The ensemble of 8 is the mean of the eight outputs, each brought back by hand; an
    /// ensemble of 1 is plain inference.
    #[test]
    fn ensemble_is_the_mean_of_the_unaugmented_outputs() {
        let dev = crate::backend::cpu();
        dev.seed(3);
        let cfg = crate::model::tests_support::cfg(MethodKind::Kpal, 1, UserDecomposition::None);
        let model = Denoiser::new(&cfg, &dev).unwrap();
        let render = Render::pixels_only(frame(12, 8, 2));
        let one = denoise_ensemble(&model, &render, &dev, None, Ensemble::NONE).unwrap();
        assert_eq!(one.image, denoise_frame(&model, &render, &dev, None).unwrap().image);
        let eight = denoise_ensemble(&model, &render, &dev, None, Ensemble::new(8).unwrap()).unwrap();
        let mut naive = vec![0f32; 3 * 12 * 8];
        let mut spread = 0f32;
        for t in 0..8 {
            let out = denoise_frame(&model, &render.augment(t), &dev, None).unwrap();
            let mut f = Frame::new(out.width, out.height);
            f.buffers.insert(Buffer::Color, out.image);
            let back = augment(&f, inverse(t)).buffers.remove(&Buffer::Color).unwrap();
            spread = spread.max(back.iter().zip(&one.image).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max));
            naive.iter_mut().zip(&back).for_each(|(a, b)| *a += b / 8.0);
        }
        let err = naive.iter().zip(&eight.image).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(err < 1e-5, "ensemble differs from the naive mean by {err}");
        // The outputs under the symmetries do differ (the test would pass trivially otherwise).
        assert!(spread > 1e-4, "the symmetric outputs are identical ({spread})");
    }

    #[test]
    fn sizes_other_than_1_2_4_8_are_refused() {
        for n in [0, 3, 5, 16] {
            let e = Ensemble::new(n).unwrap_err().to_string();
            assert!(e.contains("--ensemble") && e.contains("1 (off)"), "{e}");
        }
    }
}
