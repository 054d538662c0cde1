//! The input transform: what the networks see of a noisy render, the same in training,
//! validation, evaluation and whole-frame or tiled denoising.
//!
//! - **Colour** enters the networks as `log1p(c)` ([`log_color`]; inverse `expm1`); the
//!   kernels filter the linear colour, so no inverse is applied to an output.
//! - **Depth** is divided by the maximum depth of the *whole frame* (over all samples for
//!   per-sample data), once, when a render is made ([`normalize_depth`]). Training crops,
//!   augmentations, padding and inference tiles are cut from the normalised frame, so a crop
//!   or tile sees exactly the values the whole frame has there.
//! - **Exposure** (models with `model.normalize_exposure`): every render carries a scale `s`
//!   ([`exposure`]) that maps the log-average luminance of its whole noisy frame to
//!   [`EXPOSURE_KEY`], the way Open Image Denoise's auto-exposure does. Such a model denoises
//!   `s * c` and divides its output by `s`; its kernels filter linear radiance, so it is then
//!   scale-equivariant (to float precision, but see "Exactness" below): a frame 100 times
//!   brighter gives an output 100 times brighter.
//! - **Fireflies** (models with `model.firefly_clamp = tau`): after the exposure scale, a pixel
//!   whose luminance exceeds `tau` times the mean luminance of its 7x7 neighbourhood (itself
//!   left out) plus [`FIREFLY_FLOOR`] is scaled down to that limit ([`clamp_fireflies`]),
//!   before the networks see it and before the kernels filter it. This is biased (it drops the
//!   outlier's energy), as every firefly clamp is; it keeps a KPAL kernel from spreading one
//!   pixel's spike into a blotch. A pixel at a training crop's border sees an edge-replicated
//!   neighbourhood that holds copies of itself (3 of the 48 at an edge, 15 at a corner), so
//!   there it is clamped less. Inference tiles overlap by more than the window, so tiles equal
//!   the whole frame. With the clamp on, the leaves `denoise --components` writes hold the
//!   clamped radiance, so their noisy parts no longer sum to the input exactly.
//! - Exactness: the exposure is exactly inverse to a scale of the light except where blocks
//!   cross its 1e-8 darkness threshold (a frame scaled by 0.01 whose darkest blocks lie
//!   between 1e-8 and 1e-6).
//! - **Albedo** and **normals** are used as loaded (albedo clamped to [0, 1], normals in
//!   [-1, 1] by the loader), except that an albedo of 0 on a surface hit is read as 1, once,
//!   when a render is made (`data::albedo_convention`: renderers that write no albedo for
//!   specular surfaces). Normals are world-space in the built-in data, so the training
//!   augmentations (flips, transposes of the image) leave their values alone.

use crate::io::channels::Buffer;
use crate::io::frame::Frame;
use burn::prelude::*;

/// The colour as the networks see it: log1p of linear radiance.
pub fn log_color(c: Tensor<4>) -> Tensor<4> {
    c.log1p()
}

/// The 5-D (per-sample) form of [`log_color`].
pub fn log_color5(c: Tensor<5>) -> Tensor<5> {
    c.log1p()
}

/// The luminance the exposure is set to: the log-average luminance of a frame times its
/// [`exposure`] (OIDN's auto-exposure uses the same key).
pub const EXPOSURE_KEY: f32 = 0.18;

/// Side of the blocks whose mean luminances [`exposure`] averages in log space.
const EXPOSURE_BLOCK: usize = 8;

/// The exposure scale of a noisy frame: [`EXPOSURE_KEY`] over the geometric mean of the mean
/// luminance of its 8x8 blocks, the blocks darker than 1e-8 left out (so black backgrounds do
/// not count, and one firefly moves it only through its own block). 1 for a frame without
/// light (or without colour); never 0 or infinite.
pub fn exposure(frame: &Frame) -> f32 {
    let Some(c) = frame.get(Buffer::Color) else {
        return 1.0;
    };
    let (w, h) = (frame.width, frame.height);
    let n = w * h;
    let (mut log_sum, mut blocks) = (0f64, 0usize);
    for by in (0..h).step_by(EXPOSURE_BLOCK) {
        for bx in (0..w).step_by(EXPOSURE_BLOCK) {
            let (mut sum, mut count) = (0f64, 0usize);
            for y in by..(by + EXPOSURE_BLOCK).min(h) {
                for x in bx..(bx + EXPOSURE_BLOCK).min(w) {
                    let i = y * w + x;
                    let l = luminance(c[i], c[n + i], c[2 * n + i]);
                    if l.is_finite() {
                        sum += l.max(0.0) as f64;
                        count += 1;
                    }
                }
            }
            let mean = sum / count.max(1) as f64;
            if mean > 1e-8 {
                log_sum += mean.log2();
                blocks += 1;
            }
        }
    }
    if blocks == 0 {
        return 1.0;
    }
    let s = EXPOSURE_KEY as f64 / (log_sum / blocks as f64).exp2();
    s.clamp(1e-8, 1e8) as f32
}

/// The Rec. 709 luminance weights of R, G and B.
pub const LUMINANCE: [f32; 3] = [0.2126, 0.7152, 0.0722];

/// Rec. 709 luminance.
pub fn luminance(r: f32, g: f32, b: f32) -> f32 {
    LUMINANCE[0] * r + LUMINANCE[1] * g + LUMINANCE[2] * b
}

/// The absolute part of the firefly limit, in the units [`clamp_fireflies`] sees (after the
/// exposure scale, for models that normalise it): a pixel in a black neighbourhood keeps up to
/// `tau` times this.
pub const FIREFLY_FLOOR: f32 = 1e-3;

/// Side of the neighbourhood of [`clamp_fireflies`].
pub const FIREFLY_WINDOW: usize = 7;

/// Scale down the pixels of `c: [B, 3, H, W]` (linear radiance) whose luminance is above
/// `tau * (m + FIREFLY_FLOOR)`, `m` the mean luminance of the other pixels of their 7x7
/// neighbourhood (edges replicated), to exactly that limit, keeping their chromaticity.
pub fn clamp_fireflies(c: Tensor<4>, tau: f32) -> Tensor<4> {
    let [b, _, h, w] = c.dims();
    let lum = (0..3)
        .map(|ch| c.clone().narrow(1, ch, 1).mul_scalar(LUMINANCE[ch]))
        .reduce(|a, b| a + b)
        .expect("three channels")
        .clamp_min(0.0); // [B, 1, H, W]
    let r = FIREFLY_WINDOW / 2;
    let cells = FIREFLY_WINDOW * FIREFLY_WINDOW;
    let padded = lum.clone().pad((r, r, r, r), burn::tensor::ops::PadMode::Edge);
    // The mean of the 48 others as a convolution with a ring of ones: a window sum minus the
    // centre would lose the others to rounding next to a spike of 1e7.
    let mut ring = vec![1.0 / (cells - 1) as f32; cells];
    ring[cells / 2] = 0.0;
    let ring = Tensor::<4>::from_data(TensorData::new(ring, [1, 1, FIREFLY_WINDOW, FIREFLY_WINDOW]), &c.device());
    let others = burn::tensor::module::conv2d(padded, ring, None, burn::tensor::ops::ConvOptions::new([1, 1], [0, 0], [1, 1], 1));
    debug_assert_eq!(others.dims(), [b, 1, h, w]);
    let limit = others.add_scalar(FIREFLY_FLOOR).mul_scalar(tau);
    let over = lum.clone().greater(limit.clone());
    let scale = (limit / lum.clone().clamp_min(1e-30)).mask_fill(over.bool_not(), 1.0);
    c * scale
}

/// The largest depth of a set of frames (0 when none has depth).
pub fn depth_scale<'a>(frames: impl IntoIterator<Item = &'a Frame>) -> f32 {
    frames
        .into_iter()
        .filter_map(|f| f.get(Buffer::Depth))
        .flat_map(|d| d.iter().copied())
        .filter(|d| d.is_finite())
        .fold(0.0f32, f32::max)
}

/// Divide depth by `scale` in place (no-op for a scale of 0 or a frame without depth).
pub fn scale_depth(frame: &mut Frame, scale: f32) {
    if scale > 0.0 {
        if let Some(d) = frame.buffers.get_mut(&Buffer::Depth) {
            d.iter_mut().for_each(|v| *v /= scale);
        }
    }
}

/// Normalise a whole render's depth: the pixel frame by its own maximum, the per-sample
/// frames by their maximum over all samples. Idempotent.
pub fn normalize_depth(frame: &mut Frame, samples: Option<&mut Vec<Frame>>) {
    let s = depth_scale([&*frame]);
    scale_depth(frame, s);
    if let Some(samples) = samples {
        let s = depth_scale(samples.iter());
        samples.iter_mut().for_each(|f| scale_depth(f, s));
    }
}

/// Depth of a whole frame as the networks see it, without changing the frame (the
/// cross-bilateral filter's guide).
pub fn normalized_depth(depth: &[f32]) -> Vec<f32> {
    let max = depth.iter().copied().filter(|d| d.is_finite()).fold(0.0f32, f32::max);
    if max > 0.0 {
        depth.iter().map(|d| d / max).collect()
    } else {
        depth.to_vec()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame_of(w: usize, h: usize, lum: impl Fn(usize, usize) -> f32) -> Frame {
        let mut f = Frame::new(w, h);
        let mut c = vec![0f32; 3 * w * h];
        for y in 0..h {
            for x in 0..w {
                for ch in 0..3 {
                    c[ch * w * h + y * w + x] = lum(x, y); // grey: luminance = value
                }
            }
        }
        f.buffers.insert(Buffer::Color, c);
        f
    }

    #[test]
    fn exposure_by_hand() {
        // Uniform grey 0.5: every block has mean 0.5, so s = 0.18 / 0.5.
        let s = exposure(&frame_of(16, 16, |_, _| 0.5));
        assert!((s - 0.36).abs() < 1e-6, "{s}");
        // Left half 0.02, right half 2 (8x8 blocks, 16x16): geometric mean 0.2, s = 0.9; the
        // black blocks of a 24-wide frame are left out.
        let s = exposure(&frame_of(16, 16, |x, _| if x < 8 { 0.02 } else { 2.0 }));
        assert!((s - 0.9).abs() < 1e-5, "{s}");
        let s = exposure(&frame_of(24, 16, |x, _| [0.02, 2.0, 0.0][x / 8]));
        assert!((s - 0.9).abs() < 1e-5, "{s}");
        // No light, a NaN pixel: 1, finite.
        assert_eq!(exposure(&frame_of(8, 8, |_, _| 0.0)), 1.0);
        let s = exposure(&frame_of(8, 8, |x, _| if x == 0 { f32::NAN } else { 0.18 }));
        assert!((s - 1.0).abs() < 1e-6, "{s}");
        // Scaling the light by k scales the exposure by 1/k.
        let a = exposure(&frame_of(20, 12, |x, y| 0.01 + (x * y) as f32 * 0.1));
        let b = exposure(&frame_of(20, 12, |x, y| 100.0 * (0.01 + (x * y) as f32 * 0.1)));
        assert!((a / b / 100.0 - 1.0).abs() < 1e-5, "{a} {b}");
    }

    /// The clamp against a naive loop: 7x7 neighbourhood mean without the centre, edges
    /// replicated, limit tau * (mean + floor), chromaticity kept.
    #[test]
    fn firefly_clamp_matches_a_naive_loop() {
        let (w, h, tau) = (11usize, 9usize, 4.0f32);
        let mut rng = crate::rng::Rng::new(3);
        let mut c: Vec<f32> = (0..3 * w * h).map(|_| rng.f32() * 0.2).collect();
        for (x, y, v) in [(5, 4, 50.0), (2, 2, 30.0), (10, 8, 0.9), (3, 7, 2.0)] {
            for ch in 0..3 {
                c[ch * w * h + y * w + x] = v * (1.0 + ch as f32 * 0.5);
            }
        }
        let lum = |c: &[f32], x: usize, y: usize| {
            let i = y * w + x;
            luminance(c[i], c[w * h + i], c[2 * w * h + i]).max(0.0)
        };
        let mut want = c.clone();
        let mut clamped = 0;
        for y in 0..h {
            for x in 0..w {
                let mut sum = 0f32;
                for dy in -3i32..=3 {
                    for dx in -3i32..=3 {
                        let sx = (x as i32 + dx).clamp(0, w as i32 - 1) as usize;
                        let sy = (y as i32 + dy).clamp(0, h as i32 - 1) as usize;
                        sum += lum(&c, sx, sy);
                    }
                }
                let l = lum(&c, x, y);
                let limit = tau * ((sum - l) / 48.0 + FIREFLY_FLOOR);
                if l > limit {
                    clamped += 1;
                    for ch in 0..3 {
                        want[ch * w * h + y * w + x] *= limit / l;
                    }
                }
            }
        }
        assert!(clamped >= 2, "the example must clamp something ({clamped})");
        let dev = crate::backend::cpu();
        let got = crate::backend::to_vec(clamp_fireflies(
            Tensor::from_data(TensorData::new(c.clone(), [1, 3, h, w]), &dev),
            tau,
        ));
        for (i, (g, e)) in got.iter().zip(&want).enumerate() {
            assert!((g - e).abs() <= 1e-5 * e.abs().max(1.0), "index {i}: {g} against {e}");
        }
        // The spike at (5, 4) is brought down, the pixels around it are left alone.
        assert!(got[4 * w + 5] < 5.0 && got[4 * w + 6] == c[4 * w + 6]);
        // A spike of 1e7 is brought to the limit its neighbours set, not lost to rounding.
        let mut strong = vec![0.18f32; 3 * w * h];
        for ch in 0..3 {
            strong[ch * w * h + 4 * w + 5] = 1e7;
        }
        let got = crate::backend::to_vec(clamp_fireflies(Tensor::from_data(TensorData::new(strong, [1, 3, h, w]), &dev), tau));
        let want = tau * (0.18 + FIREFLY_FLOOR);
        assert!((got[4 * w + 5] - want).abs() < 1e-4 * want, "{} against {want}", got[4 * w + 5]);
    }
}
