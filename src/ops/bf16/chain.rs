//! A convolution's output kept as the next convolution's packed input: the two 3x3
//! convolutions of a U-Net level (and of a residual block), `relu(conv(x, Wa) + ba)` read by
//! `conv(., Wb) + bb`. The first pass rounds its sums to bf16 and stores them as VNNI pairs of
//! channels on the second's zero-bordered grid ([`PairGrid`], `crate::ops::tiles::Store::pairs`),
//! so that the second pass reads its tiles from there with no packing pass, and the
//! intermediate is never written in f32: half the bytes, and one pass over it fewer. The
//! backward passes read it from there too: the second convolution's weight gradient (its
//! input, as bf16 rows) and the first's ReLU mask.
//!
//! The numbers are those of the two passes run one after the other in bf16: the second pass
//! packs its input rounded to bf16 in the same way (`tiles::bf16_high`), and the ReLU mask is
//! read from the rounded value, positive exactly where the f32 output is, except where that
//! output is at most 2^-134, which rounds to zero: sums the hardware units cannot produce (they
//! flush subnormal results), only the emulation (`tiles::emulated`).

use super::direct::{self, Channels, Output, PairGrid};
use super::{check, judged, pays, split, taps, Pass};
use crate::ops::conv::{self, ConvShape};

/// Whether `a`, with its ReLU, and then `b` run with `a`'s output kept as `b`'s packed input:
/// both forward passes and `b`'s weight gradient pay in bf16, and `a` (or, where it splits, its
/// direct part) runs on the direct passes with output rows and channels of whole blocks of 32
/// into `b`, a direct pass reading that output ([`direct::to_grid_applies`]). These are the
/// kernels the two passes take when run apart: [`super::forward`] and [`super::backward_weight`]
/// choose the split where it applies, else the direct passes for stride 1.
pub fn chains(a: &ConvShape, b: &ConvShape) -> bool {
    let bf16 = pays(Pass::Forward, a) && pays(Pass::Forward, b) && pays(Pass::WeightGradient, b);
    bf16 && direct::to_grid_applies(&judged(a), b)
}

/// `relu(conv(x, weight) + bias)` in bf16 as the packed input of `next` (where [`chains`]).
pub fn forward_kept(x: &[f32], weight: &[f32], bias: Option<&[f32]>, s: &ConvShape, next: &ConvShape) -> PairGrid {
    check(s, x.len(), weight.len(), (s.input_len(), s.weight_len()));
    assert!(chains(s, next), "internal: {s:?} does not chain into {next:?}");
    match split::split(s) {
        Some(r) => split::forward_to_grid(x, weight, bias, s, r, next),
        None => direct::forward_to_grid(&Channels::all(x, s), &taps::forward(weight, s), None, bias, s, next),
    }
}

/// [`super::forward`] of `s` from its input kept by [`forward_kept`]: the same sums.
pub fn forward_from_kept(x: &PairGrid, weight: &[f32], bias: Option<&[f32]>, relu: bool, s: &ConvShape) -> Vec<f32> {
    assert_eq!(weight.len(), s.weight_len(), "conv buffers do not match {s:?}");
    direct::forward_from_grid(x, &taps::forward(weight, s), bias, relu, s, Output::Result)
}

/// [`super::backward_weight`] of `s` from its input kept by [`forward_kept`].
pub fn backward_weight_from_kept(x: &PairGrid, dy: &[f32], s: &ConvShape) -> Vec<f32> {
    assert!(x.shape == *s && dy.len() == s.output_len(), "conv buffers do not match {s:?}");
    direct::backward_weight(x, dy, s)
}

/// Through the ReLU of convolution `s`, whose output is kept as `y` ([`forward_kept`]): `dy`
/// where the output is positive, else 0, and the bias gradient of `s`
/// ([`conv::relu_backward_with_bias`] on the kept bf16 values: positive where the sign bit is
/// clear and the value not zero, which would also take a positive NaN, but the ReLU's output
/// holds none).
pub fn relu_backward_kept(dy: &[f32], y: &PairGrid, s: &ConvShape) -> (Vec<f32>, Vec<f32>) {
    let n = &y.shape;
    assert_eq!(
        (n.batch, n.cin, n.h, n.w),
        (s.batch, s.cout, s.out_h(), s.out_w()),
        "internal: a pair grid of another output than {s:?}'s"
    );
    let ow = s.out_w();
    // SAFETY: the mask writes every element of its plane: `ow` for each of the `out_h` rows
    // (`row` gives `s.w = ow` pairs, `g` and `out` are rows of `ow`).
    unsafe {
        conv::relu_backward_by(dy, s, |p, g, out| {
            let (b, co) = (p / s.cout, p % s.cout);
            let shift = 16 * (co % 2);
            for (oy, (out, g)) in out.chunks_exact_mut(ow).zip(g.chunks_exact(ow)).enumerate() {
                for ((o, &g), &v) in out.iter_mut().zip(g).zip(y.row(b, co / 2, oy)) {
                    o.write(if ((v >> shift) as u16 as i16) > 0 { g } else { 0.0 });
                }
            }
        })
    }
}
