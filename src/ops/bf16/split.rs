//! Convolutions whose input has a few channels more than a multiple of 32, stride 1 (the
//! U-Nets' first convolution in KPAL and in the decomposition modules: 3 log-colour channels
//! and 64 features, 67): im2col would run all of them at the im2col passes' rate, and padding
//! to 96 channels would waste 30% of the products. A convolution is linear in its input
//! channels, so the first `r` (the 3) run as their own f32 convolution and the other `cin - r`
//! (the 64) on the direct bf16 passes ([`super::direct`]), read in place:
//!
//! - forward: `y = conv(x[r..], w[:, r..]) + conv(x[..r], w[:, ..r]) + bias`, the ReLU after
//!   the sum: the f32 part's output (with the bias) is where the bf16 part's sums start;
//! - input gradient: `dx[..r]` and `dx[r..]` each from its own part of the kernel;
//! - weight gradient: `dw[:, ..r]` and `dw[:, r..]` each from its own input channels, the first
//!   `r` on the bf16 im2col passes where they pay ([`super::pays`]: 3 -> 64 at 128 px, 0.9 ms
//!   against 2.3 ms in f32, whose long sums over few rows run badly).
//!
//! The input gradient of a convolution with a few output channels past a multiple of 32 splits
//! the same way, as the forward pass of the flipped kernel from those channels.

use super::direct::{self, Channels, Start};
use super::{pays, taps, Pass};
use crate::ops::conv::{self, ConvShape};
use crate::ops::{chunks_written, write_copy};

/// The most input channels split off into f32.
const MAX_SPLIT: usize = 8;

/// `Some(r)` where `s` runs its first `r` input channels in f32 and the other `cin - r` (a
/// multiple of 32) on the direct passes: stride 1, `cin` more than 32 and `r = cin % 32` at
/// most [`MAX_SPLIT`].
pub(super) fn split(s: &ConvShape) -> Option<usize> {
    let r = s.cin % 32;
    (s.stride == 1 && s.cin > 32 && (1..=MAX_SPLIT).contains(&r)).then_some(r)
}

/// The two convolutions: of the first `r` input channels, and of the rest.
pub(super) fn shapes(s: &ConvShape, r: usize) -> (ConvShape, ConvShape) {
    (ConvShape { cin: r, ..*s }, ConvShape { cin: s.cin - r, ..*s })
}

/// `weight` (`cout x cin x k x k`) as its first `r` input channels and the rest.
fn split_weight(weight: &[f32], s: &ConvShape, r: usize) -> (Vec<f32>, Vec<f32>) {
    let kk = s.kernel * s.kernel;
    let (mut lo, mut hi) = (Vec::with_capacity(s.cout * r * kk), Vec::with_capacity(s.cout * (s.cin - r) * kk));
    for row in weight.chunks_exact(s.cin * kk) {
        lo.extend_from_slice(&row[..r * kk]);
        hi.extend_from_slice(&row[r * kk..]);
    }
    (lo, hi)
}

/// Channels `[r, cin)` of every image of `x`, in place: the bf16 part's input.
fn rest<'a>(x: &'a [f32], s: &ConvShape, r: usize) -> Channels<'a> {
    Channels {
        data: x,
        total: s.cin,
        first: r,
    }
}

/// Channels `[0, r)` of every image of `x` (`batch x cin x h x w`), contiguous.
fn first_channels(x: &[f32], s: &ConvShape, r: usize) -> Vec<f32> {
    let hw = s.h * s.w;
    x.chunks_exact(s.cin * hw).flat_map(|image| &image[..r * hw]).copied().collect()
}

/// `y = conv(x, weight) + bias`, then `max(y, 0)` with `relu`.
pub(super) fn forward(x: &[f32], weight: &[f32], bias: Option<&[f32]>, relu: bool, s: &ConvShape, r: usize) -> Vec<f32> {
    let (lo, hi) = shapes(s, r);
    let (w_lo, w_hi) = split_weight(weight, s, r);
    let y_lo = conv::forward(&first_channels(x, s, r), &w_lo, bias, false, &lo);
    direct::forward(&rest(x, s, r), &taps::forward(&w_hi, &hi), Start::Sums(y_lo), relu, &hi)
}

/// The gradient of the input: the bf16 part's channels from [`super::backward_input`], the
/// first `r` from [`conv::backward_input`].
pub(super) fn backward_input(dy: &[f32], weight: &[f32], s: &ConvShape, r: usize) -> Vec<f32> {
    let (lo, hi) = shapes(s, r);
    let (w_lo, w_hi) = split_weight(weight, s, r);
    let dx_hi = super::backward_input(dy, &w_hi, &hi);
    let dx_lo = conv::backward_input(dy, &w_lo, &lo);
    let hw = s.h * s.w;
    // SAFETY: each image's channels are written whole, the first r from the f32 part, the rest
    // from the bf16 one.
    unsafe {
        chunks_written(s.input_len(), s.cin * hw, |b, image| {
            let (lo, hi) = image.split_at_mut(r * hw);
            write_copy(lo, &dx_lo[b * r * hw..][..r * hw]);
            write_copy(hi, &dx_hi[b * (s.cin - r) * hw..][..(s.cin - r) * hw]);
        })
    }
}

/// The gradient of the weight: `cout x cin x k x k`, the first `r` input channels' from
/// [`super::backward_weight`] where that pays, else from [`conv::backward_weight`].
pub(super) fn backward_weight(x: &[f32], dy: &[f32], s: &ConvShape, r: usize) -> Vec<f32> {
    let (lo, hi) = shapes(s, r);
    let dw_hi = direct::backward_weight(&rest(x, s, r), dy, &hi);
    let x_lo = first_channels(x, s, r);
    let dw_lo = if pays(Pass::WeightGradient, &lo) {
        super::backward_weight(&x_lo, dy, &lo)
    } else {
        conv::backward_weight(&x_lo, dy, &lo)
    };
    let kk = s.kernel * s.kernel;
    let mut dw = Vec::with_capacity(s.weight_len());
    for (part_lo, part_hi) in dw_lo.chunks_exact(r * kk).zip(dw_hi.chunks_exact((s.cin - r) * kk)) {
        dw.extend_from_slice(part_lo);
        dw.extend_from_slice(part_hi);
    }
    dw
}
