//! The input transform: what the networks see of a noisy render, the same in training,
//! validation, evaluation and whole-frame or tiled denoising.
//!
//! - **Colour** enters the networks as `log1p(c)` ([`log_color`]; inverse `expm1`); the
//!   kernels filter the linear colour, so no inverse is applied to an output.
//! - **Depth** is divided by the maximum depth of the *whole frame* (over all samples for
//!   per-sample data), once, when a render is made ([`normalize_depth`]). Training crops,
//!   augmentations, padding and inference tiles are cut from the normalised frame, so a crop
//!   or tile sees exactly the values the whole frame has there.
//! - **Albedo** and **normals** are used as loaded (albedo clamped to [0, 1], normals in
//!   [-1, 1] by the loader). Normals are world-space in the built-in data, so the training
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
