//! Convolutions whose input has a few channels more than a multiple of 32, stride 1 (the
//! U-Nets' first convolution in KPAL and in the decomposition modules: 3 log-colour channels
//! and 64 features, 67): im2col would run all of them at the im2col passes' rate, and padding
//! to 96 channels would waste 30% of the products. A convolution is linear in its input
//! channels, so the first `r` (the 3) and the other `cin - r` (the 64, on the direct passes
//! of [`super::direct`], read in place) are two convolutions. The first `r` channels' taps are
//! few (27 for 3 channels of a 3x3 kernel), so they run as a 1x1 convolution at the output's
//! size of their `r k k` shifted copies ([`TapRows`], one input channel per (channel, tap),
//! padded to a multiple of 32), on the same direct passes:
//!
//! - forward: `y = conv(x[r..], w[:, r..]) + conv1x1(taps(x[..r]), w[:, ..r]) + bias`, the
//!   ReLU after the sum: the tap channels' blocks are more steps of each output block's sum
//!   ([`direct::Pointwise`], packed beside the other channels at the output's pixels);
//! - input gradient: `dx[r..]` from its part of the kernel; `dx[..r]` the 1x1 convolution of
//!   `dy` into the tap channels, each added back at its tap's offset (col2im, [`add_taps`]);
//!   the f32 pass where `cout` is not a multiple of 32 (the direct passes' input channels);
//! - weight gradient: `dw[:, r..]` from its input channels, `dw[:, ..r]` the 1x1 weight
//!   gradient of the tap channels, whose `r k k` inputs are the weights' own order.
//!
//! This replaced an f32 convolution of the first channels (and a bf16 im2col weight
//! gradient), whose few long sums ran badly: on the Zen 5 EPYC, one 67 -> 64 image at 128 px,
//! medians of 100 calls, three rounds alternating with the old code, input gradient 1.98-2.01
//! ms against 2.23-2.26, weight gradient 2.05-2.06 against 2.38-2.42 (64 -> 64 took 1.41-1.48
//! and 1.70-1.73), forward 1.76-1.79 against 2.06-2.09 with the tap channels as a 1x1 pass of
//! their own, and 1.66-1.72 against that form's 1.82-1.90 as steps of the same sums (4 images:
//! 6.07-6.81 against 7.77-8.22; docs/benchmarks.md).
//!
//! The input gradient of a convolution with a few output channels past a multiple of 32 splits
//! the same way, as the forward pass of the flipped kernel from those channels.

use super::direct::{self, bf16_row, pair_row, Channels, Input, Output, PairGrid, Pointwise};
use super::taps;
use crate::ops::conv::{self, ConvShape};
use crate::ops::tiles::round_up;
use crate::ops::{chunks_written, write_copy};
use rayon::prelude::*;
use std::cell::RefCell;
use std::mem::MaybeUninit;

/// The most input channels split off into their taps.
const MAX_SPLIT: usize = 8;

/// `Some(r)` where `s` runs its first `r` input channels as their taps ([`TapRows`]) and the
/// other `cin - r` (a multiple of 32) on the direct passes: stride 1, `cin` more than 32 and `r = cin % 32` at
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

/// The first `r` input channels of `s` as the input of a 1x1 convolution at the output's size
/// ([`tap_shape`]): its channel `c k k + t` (tap `t = ky k + kx`) at output pixel `(oy,
/// ox)` of image `b` is `x[b][c][oy + ky - pad][ox + kx - pad]`, zero outside the image, and
/// the channels from `r k k` up to [`tap_channels`] are zero.
struct TapRows<'a> {
    x: &'a [f32],
    s: &'a ConvShape,
    r: usize,
}

thread_local! {
    /// Two rows of floats for [`TapRows`]' packing.
    static ROWS: RefCell<(Vec<f32>, Vec<f32>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

/// The tap channels of `s`'s first `r` input channels ([`TapRows`]): `r k k` rounded up to a
/// multiple of 32 (the direct passes' blocks).
fn tap_channels(s: &ConvShape, r: usize) -> usize {
    round_up(r * s.kernel * s.kernel, 32)
}

/// The 1x1 convolution the tap channels are the input of: [`tap_channels`] to `cout` at the
/// output's size.
fn tap_shape(s: &ConvShape, r: usize) -> ConvShape {
    ConvShape {
        batch: s.batch,
        cin: tap_channels(s, r),
        cout: s.cout,
        h: s.out_h(),
        w: s.out_w(),
        kernel: 1,
        stride: 1,
        pad: 0,
    }
}

impl TapRows<'_> {
    /// Output row `oy` of tap channel `k` of image `b` (`out_w` floats) into `dst`.
    fn row(&self, b: usize, k: usize, oy: usize, dst: &mut [f32]) {
        let s = self.s;
        let kk = s.kernel * s.kernel;
        let (c, t) = (k / kk, k % kk);
        let (ky, kx) = (t / s.kernel, t % s.kernel);
        let sy = (oy + ky).checked_sub(s.pad).filter(|&y| y < s.h);
        let (lo, hi) = inside(s, kx);
        dst.fill(0.0);
        if let (Some(sy), true, true) = (sy, c < self.r, lo < hi) {
            let src = &self.x[((b * s.cin + c) * s.h + sy) * s.w..][..s.w];
            dst[lo..hi].copy_from_slice(&src[lo + kx - s.pad..hi + kx - s.pad]);
        }
    }
}

/// The first `r` channels' weights `w_lo` (`cout x r x k x k`) as the 1x1 convolution's of
/// [`tap_shape`], `cout x tap_channels`: the same order, zero past `r k k`.
fn tap_weight(w_lo: &[f32], s: &ConvShape, r: usize) -> Vec<f32> {
    let (n, channels) = (r * s.kernel * s.kernel, tap_channels(s, r));
    w_lo.chunks_exact(n)
        .flat_map(|row| row.iter().copied().chain(std::iter::repeat_n(0.0, channels - n)))
        .collect()
}

impl Input for TapRows<'_> {
    fn write_pairs(&self, s: &ConvShape, b: usize, pair: usize, iy: usize, dst: &mut [MaybeUninit<u32>]) {
        ROWS.with_borrow_mut(|(lo, hi)| {
            lo.resize(s.w, 0.0);
            hi.resize(s.w, 0.0);
            self.row(b, 2 * pair, iy, lo);
            self.row(b, 2 * pair + 1, iy, hi);
            pair_row(dst, lo, hi);
        })
    }

    fn write_bf16(&self, s: &ConvShape, b: usize, c: usize, iy: usize, dst: &mut [MaybeUninit<u16>]) {
        ROWS.with_borrow_mut(|(row, _)| {
            row.resize(s.w, 0.0);
            self.row(b, c, iy, row);
            bf16_row(dst, row);
        })
    }
}

/// The output columns `[lo, hi)` of `s` whose tap column `kx` reads inside the input row, at
/// `ox + kx - pad` (an empty range where none does).
fn inside(s: &ConvShape, kx: usize) -> (usize, usize) {
    let ow = s.out_w();
    let lo = s.pad.saturating_sub(kx).min(ow);
    (lo, (s.w + s.pad).saturating_sub(kx).clamp(lo, ow))
}

/// `y = conv(x, weight) + bias`, then `max(y, 0)` with `relu`.
pub(super) fn forward(x: &[f32], weight: &[f32], bias: Option<&[f32]>, relu: bool, s: &ConvShape, r: usize) -> Vec<f32> {
    with_parts(x, weight, s, r, |rest, wt, taps, hi| {
        direct::forward_with(rest, wt, Some(taps), bias, relu, hi, Output::Result)
    })
}

/// [`forward`] with the ReLU, its output stored as the packed input of `next`
/// ([`direct::forward_to_grid`]).
pub(super) fn forward_to_grid(x: &[f32], weight: &[f32], bias: Option<&[f32]>, s: &ConvShape, r: usize, next: &ConvShape) -> PairGrid {
    with_parts(x, weight, s, r, |rest, wt, taps, hi| {
        direct::forward_to_grid(rest, wt, Some(taps), bias, hi, next)
    })
}

/// `run(rest, wt, taps, hi)` on the forward pass's two parts: the channels past the first `r`
/// with their tap matrices `wt` (the direct pass of shape `hi`), and the tap channels of the
/// first `r` as its pointwise channels.
fn with_parts<T>(
    x: &[f32],
    weight: &[f32],
    s: &ConvShape,
    r: usize,
    run: impl FnOnce(&Channels, &[u16], &Pointwise, &ConvShape) -> T,
) -> T {
    let hi = shapes(s, r).1;
    let (w_lo, w_hi) = split_weight(weight, s, r);
    let tail = TapRows { x, s, r };
    let shape = tap_shape(s, r);
    let weights = taps::forward(&tap_weight(&w_lo, s, r), &shape);
    let tap_channels = Pointwise {
        input: &tail,
        shape,
        weights: &weights,
    };
    run(&rest(x, s, r), &taps::forward(&w_hi, &hi), &tap_channels, &hi)
}

/// The gradient of the input: the bf16 part's channels from [`super::backward_input`], the
/// first `r` from [`tap_input_gradient`] (or [`conv::backward_input`] where `cout` is not a
/// multiple of 32).
pub(super) fn backward_input(dy: &[f32], weight: &[f32], s: &ConvShape, r: usize) -> Vec<f32> {
    let (lo, hi) = shapes(s, r);
    let (w_lo, w_hi) = split_weight(weight, s, r);
    // Copied into `dx` below, but left to the streaming stores of a result: kept in the caches
    // instead, one 67 -> 64 image's input gradient at 128 px took 1.96-2.02 ms against
    // 1.87-1.91 (the Zen 5, medians of 100 calls, three rounds in turn), the copy's plain
    // stores into a new buffer reading each line first either way.
    let dx_hi = super::backward_input(dy, &w_hi, &hi);
    let dx_lo = if s.cout % 32 == 0 {
        tap_input_gradient(dy, &w_lo, s, r)
    } else {
        conv::backward_input(dy, &w_lo, &lo)
    };
    let hw = s.h * s.w;
    // SAFETY: each image's channels are written whole, the first r from the tap part, the rest
    // from the bf16 one.
    unsafe {
        chunks_written(s.input_len(), s.cin * hw, |b, image| {
            let (lo, hi) = image.split_at_mut(r * hw);
            write_copy(lo, &dx_lo[b * r * hw..][..r * hw]);
            write_copy(hi, &dx_hi[b * (s.cin - r) * hw..][..(s.cin - r) * hw]);
        })
    }
}

/// The gradient of the first `r` input channels (`batch x r x h x w`): the 1x1 convolution of
/// `dy` (`cout` channels, a multiple of 32) into the tap channels of [`TapRows`], `g[c k k + t] =
/// sum over co of w_lo[co][c][t] dy[co]`, each added back where its tap read ([`add_taps`]).
fn tap_input_gradient(dy: &[f32], w_lo: &[f32], s: &ConvShape, r: usize) -> Vec<f32> {
    let (n, channels) = (r * s.kernel * s.kernel, tap_channels(s, r));
    let t1 = ConvShape {
        cin: s.cout,
        cout: channels,
        ..tap_shape(s, r)
    };
    // The 1x1 weight, `channels x cout`: row k holds w_lo[co][k] over co, zero from r k k.
    let mut w1 = vec![0f32; channels * s.cout];
    for (co, row) in w_lo.chunks_exact(n).enumerate() {
        for (k, &v) in row.iter().enumerate() {
            w1[k * s.cout + co] = v;
        }
    }
    let g = direct::forward(
        &Channels::all(dy, &t1),
        &taps::forward(&w1, &t1),
        None,
        false,
        &t1,
        Output::Intermediate,
    );
    add_taps(&g, s, r, channels)
}

/// Col2im: `dx[b][c][oy + ky - pad][ox + kx - pad] += g[b][c k k + t][oy][ox]` over the taps
/// and the output pixels whose tap reads inside the image, `g` holding `channels` planes of
/// the output's size per image.
fn add_taps(g: &[f32], s: &ConvShape, r: usize, channels: usize) -> Vec<f32> {
    let (kk, hw, (oh, ow)) = (s.kernel * s.kernel, s.h * s.w, (s.out_h(), s.out_w()));
    let mut dx = vec![0f32; s.batch * r * hw];
    dx.par_chunks_mut(hw).enumerate().for_each(|(plane, out)| {
        let (b, c) = (plane / r, plane % r);
        for t in 0..kk {
            let (ky, kx) = (t / s.kernel, t % s.kernel);
            let src = &g[(b * channels + c * kk + t) * oh * ow..][..oh * ow];
            let (lo, hi) = inside(s, kx);
            if lo == hi {
                continue;
            }
            for oy in 0..oh {
                let Some(iy) = (oy + ky).checked_sub(s.pad).filter(|&y| y < s.h) else {
                    continue;
                };
                let dst = &mut out[iy * s.w + lo + kx - s.pad..][..hi - lo];
                for (d, &v) in dst.iter_mut().zip(&src[oy * ow + lo..oy * ow + hi]) {
                    *d += v;
                }
            }
        }
    });
    dx
}

/// The gradient of the weight: `cout x cin x k x k`, the first `r` input channels' from the 1x1
/// weight gradient of their tap channels ([`TapRows`]: `r k k` columns in the weights' order).
pub(super) fn backward_weight(x: &[f32], dy: &[f32], s: &ConvShape, r: usize) -> Vec<f32> {
    let hi = shapes(s, r).1;
    let dw_hi = direct::backward_weight(&rest(x, s, r), dy, &hi);
    let dw_lo = direct::backward_weight(&TapRows { x, s, r }, dy, &tap_shape(s, r));
    let (kk, channels) = (s.kernel * s.kernel, tap_channels(s, r));
    let mut dw = Vec::with_capacity(s.weight_len());
    for (part_lo, part_hi) in dw_lo.chunks_exact(channels).zip(dw_hi.chunks_exact((s.cin - r) * kk)) {
        dw.extend_from_slice(&part_lo[..r * kk]);
        dw.extend_from_slice(part_hi);
    }
    dw
}
