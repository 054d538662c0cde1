//! The U-Nets' down-sampling, a 2x2 stride-2 convolution, in bf16 as 1x1 convolutions on the
//! direct passes ([`super::direct`]). Its patches do not overlap, so it is a 1x1 convolution of
//! its input seen as `4 cin` channels at half the size, one per (input channel, tap), `4 ci + 2
//! ky + kx` (space to depth): the weight, `cout x cin x 2 x 2`, is already that 1x1
//! convolution's `cout x 4 cin`. So:
//!
//! - forward: the 1x1 forward pass of that input ([`SpaceToDepth`], read in place: channels `4
//!   ci + 2 ky` and `4 ci + 2 ky + 1` are neighbouring pixels of input row `2 oy + ky`, so each
//!   VNNI pair of channels is a pair of neighbouring floats);
//! - weight gradient: the 1x1 weight gradient of that input;
//! - input gradient: a 1x1 convolution of `dy` into the `4 cin` channels, spread back onto
//!   the 2x2 patches (depth to space): `dx[ci][2 oy + ky][2 ox + kx] = sum over co of
//!   w[co][ci][ky][kx] dy[co][oy][ox]`. (The f32 pass it replaces scattered a col2im.)

use super::direct::{self, bf16_row, Channels, Input, Output};
use super::{taps, Pass};
use crate::ops::conv::ConvShape;
use crate::ops::tiles::to_bf16;
use crate::ops::{chunks_written, write_copy};
use std::mem::MaybeUninit;

/// Whether `pass` of `s` runs here: 2x2, stride 2, no padding, even sides, and the 1x1
/// convolution's input channels a multiple of 32 (for the direct passes): `4 cin` for the
/// forward pass and the weight gradient, `cout` for the input gradient. Against the im2col
/// passes on the Zen 4 (docs/benchmarks.md, "The fourth Zen 4 session"), the direct ones were
/// faster at every paper-width shape, and at the cpu width's 8 x 24 -> 48 at 16 px for the
/// forward pass, but not for its weight gradient.
pub(super) fn applies(pass: Pass, s: &ConvShape) -> bool {
    let down = s.kernel == 2 && s.stride == 2 && s.pad == 0 && s.h % 2 == 0 && s.w % 2 == 0;
    down && match pass {
        Pass::Forward => (4 * s.cin) % 32 == 0,
        Pass::InputGradient => s.cout % 32 == 0,
        // The direct weight gradient sums whole rows of 32 output pixels only where there are
        // such rows: at 8 x 8 outputs it took 0.33 ms against im2col's 0.22 (8 x 24 -> 48).
        Pass::WeightGradient => (4 * s.cin) % 32 == 0 && (s.w / 2) % 32 == 0,
    }
}

/// The 1x1 convolution of the space-to-depth input, `4 cin -> cout` channels at the output's
/// size.
fn pointwise_shape(s: &ConvShape) -> ConvShape {
    ConvShape {
        batch: s.batch,
        cin: 4 * s.cin,
        cout: s.cout,
        h: s.h / 2,
        w: s.w / 2,
        kernel: 1,
        stride: 1,
        pad: 0,
    }
}

/// The input `x` (`batch x cin x h x w`) of the down-sampling `s`, read as the `4 cin`
/// channels at half the size of [`pointwise_shape`].
struct SpaceToDepth<'a> {
    x: &'a [f32],
    s: &'a ConvShape,
}

impl SpaceToDepth<'_> {
    /// Input row `2 oy + ky` of channel `ci` of image `b` (`w` floats).
    fn row(&self, b: usize, ci: usize, y: usize) -> &[f32] {
        let s = self.s;
        &self.x[((b * s.cin + ci) * s.h + y) * s.w..][..s.w]
    }
}

impl Input for SpaceToDepth<'_> {
    /// Channels `2 pair` and `2 pair + 1` are taps `(ky, 0)` and `(ky, 1)` of channel `pair /
    /// 2`, `ky = pair % 2`: at output pixel `ox`, the floats `2 ox` and `2 ox + 1` of input row
    /// `2 iy + ky`, so the row of pairs is that input row in bf16.
    fn write_pairs(&self, _: &ConvShape, b: usize, pair: usize, iy: usize, dst: &mut [MaybeUninit<u32>]) {
        let row = self.row(b, pair / 2, 2 * iy + pair % 2);
        assert_eq!(2 * dst.len(), row.len(), "internal: a row of pairs of the down-sampling's input");
        // SAFETY: a u32 is two u16s, the first the low half (x86 is little-endian), which is the
        // pair's first channel (`tiles::pair`); the view covers exactly `dst`'s memory.
        let halves = unsafe { std::slice::from_raw_parts_mut(dst.as_mut_ptr() as *mut MaybeUninit<u16>, 2 * dst.len()) };
        bf16_row(halves, row);
    }

    /// Channel `c` is tap `(ky, kx) = (c / 2 % 2, c % 2)` of channel `c / 4`: every other float,
    /// from `kx`, of input row `2 iy + ky`.
    fn write_bf16(&self, _: &ConvShape, b: usize, c: usize, iy: usize, dst: &mut [MaybeUninit<u16>]) {
        let row = self.row(b, c / 4, 2 * iy + c / 2 % 2);
        if c % 2 == 0 {
            every_other_bf16::<0>(dst, row)
        } else {
            every_other_bf16::<1>(dst, row)
        }
    }
}

/// `dst[i] = bf16(src[2 i + FIRST])`, vectorised where the CPU has AVX-512F (the column is a
/// constant, so that the loop compiles to shuffles).
fn every_other_bf16<const FIRST: usize>(dst: &mut [MaybeUninit<u16>], src: &[f32]) {
    #[target_feature(enable = "avx512f")]
    unsafe fn wide<const FIRST: usize>(dst: &mut [MaybeUninit<u16>], src: &[f32]) {
        body::<FIRST>(dst, src)
    }
    #[inline(always)]
    fn body<const FIRST: usize>(dst: &mut [MaybeUninit<u16>], src: &[f32]) {
        for (d, pair) in dst.iter_mut().zip(src.chunks_exact(2)) {
            d.write(to_bf16(pair[FIRST]));
        }
    }
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F (just checked).
        unsafe { wide::<FIRST>(dst, src) }
    } else {
        body::<FIRST>(dst, src)
    }
}

/// `y = conv(x, weight) + bias`, then `max(y, 0)` with `relu`: `batch x cout x h/2 x w/2`.
pub(super) fn forward(x: &[f32], weight: &[f32], bias: Option<&[f32]>, relu: bool, s: &ConvShape) -> Vec<f32> {
    assert!(applies(Pass::Forward, s), "internal: not a bf16 down-sampling forward pass: {s:?}");
    let t = pointwise_shape(s);
    direct::forward(&SpaceToDepth { x, s }, &taps::forward(weight, &t), bias, relu, &t, Output::Result)
}

/// The gradient of the weight, `cout x cin x 2 x 2` (the 1x1 convolution's `cout x 4 cin`).
pub(super) fn backward_weight(x: &[f32], dy: &[f32], s: &ConvShape) -> Vec<f32> {
    assert!(
        applies(Pass::WeightGradient, s),
        "internal: not a bf16 down-sampling weight gradient: {s:?}"
    );
    direct::backward_weight(&SpaceToDepth { x, s }, dy, &pointwise_shape(s))
}

/// The 1x1 convolution of `dy` (`cout` channels at the output's size) into the `4 cin`
/// channels `ci * 4 + ky * 2 + kx`.
fn gradient_shape(s: &ConvShape) -> ConvShape {
    ConvShape {
        cin: s.cout,
        cout: 4 * s.cin,
        ..pointwise_shape(s)
    }
}

/// The gradient of the input, `batch x cin x h x w`.
pub(super) fn backward_input(dy: &[f32], weight: &[f32], s: &ConvShape) -> Vec<f32> {
    assert!(
        applies(Pass::InputGradient, s),
        "internal: not a 2x2 stride-2 convolution for the bf16 input gradient: {s:?}"
    );
    let t = gradient_shape(s);
    let patches = direct::forward(
        &Channels::all(dy, &t),
        &taps::down_input_gradient(weight, s),
        None,
        false,
        &t,
        Output::Intermediate,
    );
    depth_to_space(&patches, s)
}

/// `patches` (`batch x 4 cin x h/2 x w/2`) onto the 2x2 patches of `batch x cin x h x w`.
fn depth_to_space(patches: &[f32], s: &ConvShape) -> Vec<f32> {
    let (w, ow, ohw) = (s.w, s.w / 2, s.h / 2 * (s.w / 2));
    // SAFETY: every row of every plane is written: row 2 oy + ky from taps (ky, 0) and (ky, 1)
    // of row oy, interleaved.
    unsafe {
        chunks_written(s.input_len(), s.h * w, |plane, dst| {
            // Plane (b, ci) reads planes 4 (b cin + ci) + tap of the patches.
            let tap = |t: usize| &patches[(4 * plane + t) * ohw..][..ohw];
            for (y, row) in dst.chunks_exact_mut(w).enumerate() {
                let (oy, ky) = (y / 2, y % 2);
                let (left, right) = (&tap(2 * ky)[oy * ow..][..ow], &tap(2 * ky + 1)[oy * ow..][..ow]);
                for ((pair, &l), &r) in row.chunks_exact_mut(2).zip(left).zip(right) {
                    write_copy(pair, &[l, r]);
                }
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::tiles::{from_bf16, pair};

    /// The space-to-depth input's rows against their definition, element by element: channel
    /// `4 ci + 2 ky + kx` of the 1x1 convolution at (oy, ox) is `x[ci][2 oy + ky][2 ox + kx]`,
    /// as a pair of channels (the forward pass's rows) and alone (the weight gradient's), for
    /// two images.
    #[test]
    fn space_to_depth_rows_hold_each_tap() {
        let s = ConvShape {
            batch: 2,
            cin: 8,
            cout: 32,
            h: 6,
            w: 10,
            kernel: 2,
            stride: 2,
            pad: 0,
        };
        let t = pointwise_shape(&s);
        // Integers of at most 8 bits, exact in bf16, distinct over each row.
        let x: Vec<f32> = (0..s.input_len()).map(|i| ((i * 37) % 256) as f32 - 128.0).collect();
        let at = |b: usize, c: usize, oy: usize, ox: usize| {
            let (ci, ky, kx) = (c / 4, c / 2 % 2, c % 2);
            x[((b * s.cin + ci) * s.h + 2 * oy + ky) * s.w + 2 * ox + kx]
        };
        let input = SpaceToDepth { x: &x, s: &s };
        for b in 0..s.batch {
            for oy in 0..t.h {
                for c in 0..t.cin {
                    let mut row = vec![MaybeUninit::new(0u16); t.w];
                    input.write_bf16(&t, b, c, oy, &mut row);
                    for (ox, v) in row.iter().enumerate() {
                        // SAFETY: initialised above.
                        let got = from_bf16(unsafe { v.assume_init() });
                        assert_eq!(got, at(b, c, oy, ox), "channel {c} of image {b} at ({oy}, {ox})");
                    }
                }
                for p in 0..t.cin / 2 {
                    let mut row = vec![MaybeUninit::new(0u32); t.w];
                    input.write_pairs(&t, b, p, oy, &mut row);
                    for (ox, v) in row.iter().enumerate() {
                        let want = pair(at(b, 2 * p, oy, ox), at(b, 2 * p + 1, oy, ox));
                        // SAFETY: initialised above.
                        assert_eq!(unsafe { v.assume_init() }, want, "pair {p} of image {b} at ({oy}, {ox})");
                    }
                }
            }
        }
    }

    /// The spreading of the patches, element by element: plane `4 ci + 2 ky + kx`'s pixel
    /// (oy, ox) lands at (2 oy + ky, 2 ox + kx) of plane ci, for two images.
    #[test]
    fn depth_to_space_puts_each_tap_at_its_place() {
        let s = ConvShape {
            batch: 2,
            cin: 3,
            cout: 32,
            h: 4,
            w: 6,
            kernel: 2,
            stride: 2,
            pad: 0,
        };
        let (oh, ow) = (2, 3);
        let patches: Vec<f32> = (0..s.batch * 4 * s.cin * oh * ow).map(|i| i as f32).collect();
        let dx = depth_to_space(&patches, &s);
        for b in 0..s.batch {
            for ci in 0..s.cin {
                for y in 0..s.h {
                    for x in 0..s.w {
                        let t = (y % 2) * 2 + x % 2;
                        let want = patches[((b * s.cin + ci) * 4 + t) * oh * ow + (y / 2) * ow + x / 2];
                        assert_eq!(dx[((b * s.cin + ci) * s.h + y) * s.w + x], want, "[{b},{ci},{y},{x}]");
                    }
                }
            }
        }
    }
}
