//! The f32 forward pass of a 3x3, stride-1, size-preserving convolution whose output channels
//! come in blocks of 8 or 12, straight from the input rows (no im2col), on CPUs with AVX-512F:
//! the cpu width's layers (12, 24, 48 channels), the shipped `kpal-c`'s (16, 32, 64) and most of
//! the paper width's (64, 128, 256).
//!
//! Narrow layers spend much of [`conv::forward_im2col`] in im2col: a patch element of a 12 -> 12
//! layer feeds only 12 multiply-adds, so copying each input pixel into its nine patch rows costs
//! as much as the gemm that reads them (in `perf` of a cpu-width Ours-C4 `bench` inference at
//! 512 px, the copies took 25% and the gemm 37%). Here one task copies its band of input rows,
//! with their zero border, into a scratch buffer that stays in the L2, and a kernel keeps a
//! block of output channels x 32 pixels of one row (or 16 of each of two rows, for the rows of
//! 16 pixels of a training patch's second level) in registers ([`Form`]) while it runs over
//! every input channel and tap: two loads of the input rows and a weight broadcast per output
//! channel for every two fused multiply-adds per channel. The input gradient of such a layer is
//! a convolution of the same kind ([`conv::backward_input`]), so it runs here too where the
//! layer's input channels come in such blocks ([`input_gradient`], which packs the flipped,
//! transposed kernel straight from the layer's weights).
//!
//! Each output is summed in its own fixed order (from the bias, over the input channels and,
//! within each, its nine taps), on any thread count; the order differs from the gemm's, so the
//! two paths agree to rounding (tested against the naive loops and the im2col path).

use crate::ops::conv::{self, ConvShape};
use crate::ops::SharedMut;
use rayon::prelude::*;

/// The kernel's register block: 12 output channels x 32 pixels (of one row, or 16 of each of
/// two rows of [`PAIRED_ROW`]; 24 AVX-512 accumulators) where the output channels come in blocks of 12, else 8 x 32 (16) where they
/// come in blocks of 8. (8 x 48, three vectors a channel and 24 accumulators, measured slower
/// than 8 x 32 at every shape tried: 32 -> 32 at 256 px 2.67-2.76 ms against 2.29-2.42, 64 -> 64
/// at 128 px 2.64-2.65 against 2.32-2.33, 8 images of 16 -> 16 at 32 px 0.122 against 0.083-0.086.)
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Form {
    Twelve,
    Eight,
}

impl Form {
    fn of(cout: usize) -> Option<Form> {
        if cout % 12 == 0 {
            Some(Form::Twelve)
        } else if cout % 8 == 0 {
            Some(Form::Eight)
        } else {
            None
        }
    }
}

/// Output pixels of one block: two AVX-512 vectors (along a row, or one of each of two rows
/// of [`PAIRED_ROW`]).
const PIXELS: usize = 32;

/// Output rows of one task; it copies their input rows and the one above and below each band.
/// Even, for [`pair_blocks`].
const BAND: usize = 4;
const _: () = assert!(BAND % 2 == 0, "pair_blocks takes a band's rows two at a time");

/// Whether [`forward`] runs `s`: a 3x3 kernel, stride 1, padding 1, output channels in whole
/// blocks of 12 or 8, rows of one block of 32 pixels or more whose blocks' lanes are at most a
/// quarter padding or rows of exactly [`PAIRED_ROW`], and AVX-512F. Measured against [`conv::forward_im2col`] (a throwaway timing,
/// medians, the two in turn in one process, 2026-12-24 on a Zen 5):
/// - blocks of 12: 12 -> 12 at 512 px 1.37-1.60 against 2.10-2.55 ms, at 1024 px 6.28-6.38
///   against 10.74-10.98, 8 images at 32 px 0.051 against 0.076-0.078, one at 32 px 0.010-0.012
///   against 0.016-0.021; 24 -> 24 at 256 px 1.30-1.35 against 1.60-1.69, 2 images at 32 px
///   0.051 against 0.070; 48 -> 48 at 128 px 1.32-1.40 against 1.45-1.53, at 32 px 0.143 against
///   0.146; 36 -> 12 at 512 px 4.41-5.28 against 6.88-8.55; 72 -> 24 at 256 px 3.95-4.49
///   against 5.09-6.25;
/// - blocks of 8: 16 -> 16 at 512 px 2.68-2.93 against 3.93-5.47, at 1024 px 11.1-11.3 against
///   20.2, 8 images at 32 px 0.083-0.087 against 0.125-0.130; 32 -> 32 at 256 px 2.29-2.42
///   against 3.04-3.34; 64 -> 64 at 128 px 2.32-2.42 against 2.62-2.72, 2 images at 64 px
///   1.20-1.26 against 1.43-1.49; 10 -> 64 at 128 px 0.36 against 0.52-0.53; 67 -> 64 2.46-2.54
///   against 2.88; 192 -> 64 7.03-7.19 against 8.00-8.06; 128 -> 128 at 64 px 2.36-2.38 against
///   2.55-2.56; 256 -> 256 at 32 px 2.53-2.60 against 2.69-2.70; even or a little slower with
///   many input channels on short rows: 384 -> 128 at 64 px 7.69-7.95 against 7.98-8.36, 128 ->
///   128 at 32 px 0.77-0.80 against 0.74-0.75;
/// - rows a quarter padding still gain (2 x 12 -> 12 at 48 px 0.037 against 0.046-0.048, 97 px
///   0.072 against 0.127-0.151); with more of it even (24 -> 24 at 40 px, 37% padding,
///   0.061-0.062 against 0.060; 2 x 12 -> 12 at 33 px, 48%, 0.028 against 0.028-0.029) and
///   slower for rows shorter than a block (8 x 24 -> 24 at 16 px 0.092 against 0.073): those
///   stay on im2col,
/// - but for rows of exactly 16 pixels, whose blocks are one vector of each of two rows
///   ([`pair_blocks`]; `examples/conv_passes --cpu`, two rounds, 2026-12-24): 8 x 24 -> 24 at 16
///   px 0.05-0.06 ms against 0.07-0.08 and its input gradient 0.06 against 0.07-0.08, 8 x 72 ->
///   24 0.16-0.17 against 0.22 and its input gradient (24 -> 72) 0.17 against 0.17. At 12 px that
///   input gradient lost (0.14 against 0.11), so rows of 12-15 pixels stay on im2col, as do
///   rows of 8 (a layout with the rows end to end, tried, lost there: docs/benchmarks.md).
pub(in crate::ops) fn applies(s: &ConvShape) -> bool {
    let shape = Form::of(s.cout).is_some() && s.kernel == 3 && s.stride == 1 && s.pad == 1;
    let rows = s.w >= PIXELS && 4 * s.w >= 3 * s.w.next_multiple_of(PIXELS);
    shape && (rows || s.w == PAIRED_ROW) && std::arch::is_x86_feature_detected!("avx512f")
}

/// The row length whose blocks are two rows of one vector each ([`pair_blocks`]): the 16 px
/// level of a 32 px training patch.
const PAIRED_ROW: usize = 16;

/// `y = conv(x, weight) + bias`, then `max(y, 0)` with `relu`, as [`conv::forward`] (whose
/// arguments these are), for a shape of [`applies`].
pub(in crate::ops) fn forward(x: &[f32], weight: &[f32], bias: Option<&[f32]>, relu: bool, s: &ConvShape) -> Vec<f32> {
    assert!(applies(s), "internal: a convolution the direct pass does not cover: {s:?}");
    assert_eq!(
        (x.len(), weight.len()),
        (s.input_len(), s.weight_len()),
        "conv buffers do not match {s:?}"
    );
    let form = Form::of(s.cout).expect("internal: checked by applies");
    let weights = packed(s, form, Taps::AsTheyAre, |co, ci| &weight[(co * s.cin + ci) * 9..][..9]);
    run(x, &weights, bias, relu, s)
}

/// The input gradient of the stride-1 convolution `s` (`dy` and `weight` as
/// [`conv::backward_input`] takes them) where its transposed convolution ([`conv::transposed`],
/// the convolution of `dy` with the flipped, transposed kernel) is a shape of [`applies`]. The
/// kernel is packed from `weight` as it is, flipped and transposed on the way: the same values
/// in the same places as [`forward`] with [`conv::flipped_transposed`]'s kernel packs, so the
/// same bits, without the flipped copy.
pub(in crate::ops) fn input_gradient(dy: &[f32], weight: &[f32], s: &ConvShape) -> Vec<f32> {
    let t = conv::transposed(s);
    assert!(
        s.stride == 1 && applies(&t),
        "internal: an input gradient the direct pass does not cover: {s:?}"
    );
    assert_eq!(
        (dy.len(), weight.len()),
        (s.output_len(), s.weight_len()),
        "conv buffers do not match {s:?}"
    );
    let form = Form::of(t.cout).expect("internal: checked by applies");
    // Output channel `co` of the transposed convolution is input channel `co` of `s`, its input
    // channel `ci` output channel `ci` of `s`, and its taps those of `s` mirrored.
    let weights = packed(&t, form, Taps::Mirrored, |co, ci| &weight[(ci * s.cin + co) * 9..][..9]);
    run(dy, &weights, None, false, &t)
}

/// [`forward`] with its kernel [`packed`].
fn run(x: &[f32], weights: &[f32], bias: Option<&[f32]>, relu: bool, s: &ConvShape) -> Vec<f32> {
    let zeros = vec![0.0; s.cout];
    let bias = bias.unwrap_or(&zeros);
    assert_eq!(bias.len(), s.cout, "conv bias does not match {s:?}");
    let band = Band::new(s);
    let tasks: Vec<(usize, usize)> = (0..s.batch).flat_map(|b| (0..s.h).step_by(BAND).map(move |oy0| (b, oy0))).collect();
    // SAFETY: the tasks' bands cover every output row of every image once, and each writes all
    // columns of every output channel of its rows (`band_pass`).
    unsafe {
        conv::written_vec(s.output_len(), |dst| {
            tasks.into_par_iter().for_each(|(b, oy0)| {
                conv::with_scratch(|grid| {
                    band.copy_rows(x, b, oy0, grid);
                    band_pass(&band, grid, weights, bias, relu, b, oy0, dst);
                })
            })
        })
    }
}

/// How [`packed`] reads the nine taps of a kernel it is given.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Taps {
    AsTheyAre,
    /// Backwards: the kernel turned by 180 degrees (a flip in both axes reverses the row-major
    /// taps).
    Mirrored,
}

/// The kernel of the convolution `s` as the kernel reads it, `[cout / block][cin][9 taps][block]`
/// for the blocks of `form`: the block's output channels at one input channel and tap side by
/// side, the taps of output channel `co` at input channel `ci` read from `kernel(co, ci)`.
fn packed<'a>(s: &ConvShape, form: Form, taps: Taps, kernel: impl Fn(usize, usize) -> &'a [f32]) -> Vec<f32> {
    match (form, taps) {
        (Form::Twelve, Taps::AsTheyAre) => packed_in::<12, false>(s, kernel),
        (Form::Twelve, Taps::Mirrored) => packed_in::<12, true>(s, kernel),
        (Form::Eight, Taps::AsTheyAre) => packed_in::<8, false>(s, kernel),
        (Form::Eight, Taps::Mirrored) => packed_in::<8, true>(s, kernel),
    }
}

/// [`packed`] in blocks of `CB` output channels, the taps read backwards with `MIRRORED` (the
/// loops of a fixed size, so unrolled and without bounds checks).
fn packed_in<'a, const CB: usize, const MIRRORED: bool>(s: &ConvShape, kernel: impl Fn(usize, usize) -> &'a [f32]) -> Vec<f32> {
    let mut out = vec![0.0; s.weight_len()];
    for (k, dst) in out.chunks_exact_mut(9 * CB).enumerate() {
        let (cb, ci) = (k / s.cin, k % s.cin);
        let dst = &mut dst[..9 * CB];
        for c in 0..CB {
            let src: &[f32; 9] = kernel(cb * CB + c, ci).try_into().expect("nine taps");
            for t in 0..9 {
                dst[t * CB + c] = src[if MIRRORED { 8 - t } else { t }];
            }
        }
    }
    out
}

/// A task's copy of its input rows: for every input channel, `BAND + 2` rows of `row` floats
/// (a zero column, the input row, zeros to a whole number of blocks, or of vectors for rows of
/// [`PAIRED_ROW`], and one more), the rows
/// above the image and below it zero, channels `plane` floats apart. (Channels spaced by 21
/// more cache lines measured the same.)
struct Band {
    s: ConvShape,
    form: Form,
    row: usize,
    plane: usize,
}

impl Band {
    fn new(s: &ConvShape) -> Self {
        let form = Form::of(s.cout).expect("internal: checked by applies");
        let row = s.w.next_multiple_of(if s.w == PAIRED_ROW { PAIRED_ROW } else { PIXELS }) + 2;
        Band {
            s: *s,
            form,
            row,
            plane: (BAND + 2) * row,
        }
    }

    /// Fills `grid` with the rows `oy0 - 1 ..= oy0 + BAND` of image `b` of `x`.
    fn copy_rows(&self, x: &[f32], b: usize, oy0: usize, grid: &mut Vec<f32>) {
        let (s, row) = (&self.s, self.row);
        grid.resize(s.cin * self.plane, 0.0);
        for ci in 0..s.cin {
            let channel = &x[(b * s.cin + ci) * s.h * s.w..][..s.h * s.w];
            for r in 0..BAND + 2 {
                let dst = &mut grid[ci * self.plane + r * row..][..row];
                match (oy0 + r).checked_sub(1).filter(|&iy| iy < s.h) {
                    Some(iy) => {
                        dst[0] = 0.0;
                        dst[1..1 + s.w].copy_from_slice(&channel[iy * s.w..][..s.w]);
                        dst[1 + s.w..].fill(0.0);
                    }
                    None => dst.fill(0.0),
                }
            }
        }
    }
}

/// The output rows `oy0..` of image `b` (up to `BAND`), every block of output channels and
/// pixels, from the task's `grid` ([`Band::copy_rows`]) into `dst`, with the band's [`Form`].
#[allow(clippy::too_many_arguments)]
fn band_pass(band: &Band, grid: &[f32], weights: &[f32], bias: &[f32], relu: bool, b: usize, oy0: usize, dst: SharedMut) {
    let at = Task { b, oy0, dst };
    match (band.form, band.s.w == PAIRED_ROW) {
        (Form::Twelve, false) => row_blocks::<12>(band, grid, weights, bias, relu, at),
        (Form::Eight, false) => row_blocks::<8>(band, grid, weights, bias, relu, at),
        (Form::Twelve, true) => pair_blocks::<12>(band, grid, weights, bias, relu, at),
        (Form::Eight, true) => pair_blocks::<8>(band, grid, weights, bias, relu, at),
    }
}

/// Where a task's outputs go: rows `oy0..` of image `b` of the output at `dst`.
#[derive(Clone, Copy)]
struct Task {
    b: usize,
    oy0: usize,
    dst: SharedMut,
}

/// The weights and bias of block `cb` of `CB` output channels.
fn block_params<'a, const CB: usize>(s: &ConvShape, weights: &'a [f32], bias: &'a [f32], cb: usize) -> (&'a [f32], &'a [f32; CB]) {
    let w = &weights[cb * s.cin * 9 * CB..][..s.cin * 9 * CB];
    (w, bias[cb * CB..][..CB].try_into().expect("a block of bias"))
}

/// [`band_pass`] for rows of 32 pixels or more: each block 32 pixels of one row.
fn row_blocks<const CB: usize>(band: &Band, grid: &[f32], weights: &[f32], bias: &[f32], relu: bool, at: Task) {
    let s = &band.s;
    let hw = s.h * s.w;
    for oy in at.oy0..(at.oy0 + BAND).min(s.h) {
        for cb in 0..s.cout / CB {
            let (block_weights, block_bias) = block_params::<CB>(s, weights, bias, cb);
            for ox0 in (0..s.w).step_by(PIXELS) {
                // The lanes of each vector inside the row; none (and no store, whose address may
                // lie past the output's end) in a block of `16 j` pixels or fewer.
                let n = (s.w - ox0).min(PIXELS);
                let masks = std::array::from_fn(|j| match n.saturating_sub(16 * j) {
                    0 => 0,
                    m if m >= 16 => u16::MAX,
                    m => (1u16 << m) - 1,
                });
                // SAFETY: AVX-512F is present (`applies`). The kernel reads rows `oy - oy0 ..=
                // oy - oy0 + 2 < BAND + 2` of every channel of `grid`, columns `ox0 .. ox0 + 34
                // <= row`; it writes columns `ox0 .. ox0 + n` (n <= w - ox0) of row `oy` of the
                // block's `CB` output planes of image `b`, inside the output, which no other
                // task writes (the tasks' bands are disjoint).
                unsafe {
                    block::<CB>(
                        grid.as_ptr().add((oy - at.oy0) * band.row + ox0),
                        band,
                        (block_weights, block_bias),
                        relu,
                        at.dst.0.add((at.b * s.cout + cb * CB) * hw + oy * s.w + ox0),
                        masks,
                        (16, 16),
                    )
                }
            }
        }
    }
}

/// [`band_pass`] for rows of [`PAIRED_ROW`] pixels: each block one vector of each of two rows
/// (one row in the last block of a band with an odd number of them).
fn pair_blocks<const CB: usize>(band: &Band, grid: &[f32], weights: &[f32], bias: &[f32], relu: bool, at: Task) {
    let s = &band.s;
    let hw = s.h * s.w;
    let end = (at.oy0 + BAND).min(s.h);
    for oy in (at.oy0..end).step_by(2) {
        for cb in 0..s.cout / CB {
            let (block_weights, block_bias) = block_params::<CB>(s, weights, bias, cb);
            let masks = [u16::MAX, if oy + 1 < end { u16::MAX } else { 0 }];
            // SAFETY: AVX-512F is present (`applies`). The kernel reads rows `oy - oy0 ..= oy -
            // oy0 + 3 < BAND + 2` of every channel of `grid`, columns `0 .. 18 = row`; it writes
            // rows `oy` and (where `oy + 1 < end`) `oy + 1` of the block's `CB` output planes of
            // image `b`, inside the output, which no other task writes.
            unsafe {
                block::<CB>(
                    grid.as_ptr().add((oy - at.oy0) * band.row),
                    band,
                    (block_weights, block_bias),
                    relu,
                    at.dst.0.add((at.b * s.cout + cb * CB) * hw + oy * s.w),
                    masks,
                    (band.row, s.w),
                )
            }
        }
    }
}

/// AVX-512 vectors of one block.
const VECTORS: usize = PIXELS / 16;

/// One block: `CB` output channels x two vectors of 16 positions, from `g` (the task's copy at
/// the row above the first output, the column of the first output: the zero column stands for
/// the one before it), the block's weights and bias; vector `j` read `j load_step` floats on in
/// the copy and stored `j store_step` floats on from `y` (32 pixels of one row: 16 and 16; two
/// rows: the copy's row and the output's), channels `h w` floats apart, the lanes of its mask
/// only (none for an empty mask), after the ReLU with `relu`.
///
/// # Safety
/// AVX-512F; `g` must have the rows and columns [`row_blocks`] and [`pair_blocks`] name
/// readable, `y` the masks' lanes of the `CB` channels writable.
#[target_feature(enable = "avx512f")]
unsafe fn block<const CB: usize>(
    g: *const f32,
    band: &Band,
    (weights, bias): (&[f32], &[f32; CB]),
    relu: bool,
    y: *mut f32,
    masks: [u16; VECTORS],
    (load_step, store_step): (usize, usize),
) {
    use std::arch::x86_64::*;
    let s = &band.s;
    let mut acc = [[_mm512_setzero_ps(); VECTORS]; CB];
    for (a, &b) in acc.iter_mut().zip(bias) {
        *a = [_mm512_set1_ps(b); VECTORS];
    }
    for ci in 0..s.cin {
        let channel = g.add(ci * band.plane);
        let taps = weights.as_ptr().add(ci * 9 * CB);
        for ky in 0..3 {
            let row = channel.add(ky * band.row);
            for kx in 0..3 {
                let x: [__m512; VECTORS] = std::array::from_fn(|j| _mm512_loadu_ps(row.add(kx + load_step * j)));
                let w = taps.add((ky * 3 + kx) * CB);
                for (c, a) in acc.iter_mut().enumerate() {
                    let wc = _mm512_set1_ps(*w.add(c));
                    for (a, &x) in a.iter_mut().zip(&x) {
                        *a = _mm512_fmadd_ps(wc, x, *a);
                    }
                }
            }
        }
    }
    let hw = s.h * s.w;
    for (j, &mask) in masks.iter().enumerate() {
        // No store (whose address may lie past the output's end) for a vector without lanes.
        if mask == 0 {
            continue;
        }
        for (c, a) in acc.iter().enumerate() {
            let v = if relu { _mm512_max_ps(a[j], _mm512_setzero_ps()) } else { a[j] };
            _mm512_mask_storeu_ps(y.add(c * hw + store_step * j), mask, v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::conv::tests::{naive_forward, pseudo, shape3 as shape};

    /// Against the naive loops (within 1e-5 of the sum of the terms' magnitudes at each output,
    /// the rounding of a sum in another order), and against the im2col pass to the same bound,
    /// with and without bias and ReLU, in blocks of 12 and of 8 output channels: whole blocks of
    /// rows, a last block of 1 to 16 pixels (97, 130, 100 and 112 px: no upper half) and of 17
    /// to 31 (120 px, in both forms), a last band of 1, 2 and 3 rows (45, 37, 13, 9, 7 and 130
    /// rows; 6 and 5 within one band), one input channel and many, one block of output channels
    /// and several, several images; and rows of 16 in pairs of rows.
    #[test]
    fn matches_the_naive_loops_and_the_im2col_pass() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            eprintln!("no AVX-512F here: the direct pass does not run (the im2col one does)");
            return;
        }
        let cases = [
            shape(2, 12, 12, 64, 32),
            shape(1, 1, 24, 45, 97),
            shape(1, 36, 12, 37, 130),
            shape(3, 5, 48, 130, 32),
            shape(1, 12, 24, 20, 120),
            shape(2, 3, 12, 9, 112),
            shape(2, 10, 16, 13, 100),
            shape(1, 16, 8, 6, 32),
            shape(1, 67, 64, 5, 130),
            shape(1, 8, 16, 7, 120),
            // Rows of 16 in pairs: whole pairs, a last band of 1 row and one of 3 (5 and 7
            // rows), images of 1, 2 and 3 rows (one partial band, zero rows above and below),
            // blocks of 12 and of 8, 72 outputs from 24 (an input gradient's shape).
            shape(8, 24, 24, 16, 16),
            shape(2, 12, 12, 1, 16),
            shape(1, 8, 24, 2, 16),
            shape(3, 5, 8, 3, 16),
            shape(2, 3, 12, 5, 16),
            shape(1, 16, 8, 7, 16),
            shape(1, 24, 72, 6, 16),
        ];
        for (i, s) in cases.into_iter().enumerate() {
            assert!(applies(&s), "{s:?} should run on the direct pass");
            let (x, w, bias) = (pseudo(s.input_len(), 1 + i as u64), pseudo(s.weight_len(), 7), pseudo(s.cout, 9));
            let abs = |v: &[f32]| v.iter().map(|v| v.abs()).collect::<Vec<_>>();
            let bound = naive_forward(&abs(&x), &abs(&w), &abs(&bias), &s);
            let zeros = vec![0.0; s.cout];
            for (with_bias, relu) in [(true, false), (false, true), (true, true)] {
                let b = with_bias.then_some(bias.as_slice());
                let want = naive_forward(&x, &w, b.unwrap_or(&zeros), &s);
                let got = forward(&x, &w, b, relu, &s);
                let im2col = conv::forward_im2col(&x, &w, b, relu, &s);
                assert_eq!(got.len(), s.output_len());
                for (j, (&g, &o)) in got.iter().zip(&im2col).enumerate() {
                    let exact = if relu { want[j].max(0.0) } else { want[j] };
                    let tol = 1e-5 * bound[j];
                    assert!(
                        (g - exact).abs() <= tol,
                        "{s:?} bias {with_bias} relu {relu} [{j}]: {g} against {exact}"
                    );
                    assert!((g - o).abs() <= 2.0 * tol, "{s:?} [{j}]: {g} against im2col {o}");
                }
            }
        }
    }

    /// The input gradient packed from the kernel as it is gives the bits of the forward pass on
    /// the flipped, transposed copy of it (`conv::flipped_transposed`), in blocks of 12 and of 8,
    /// rows of 32 and above and of 16 in pairs, from fewer input channels than output and more.
    #[test]
    fn input_gradient_is_the_flipped_kernels_pass() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            return;
        }
        for (i, s) in [
            shape(2, 12, 12, 32, 32),
            shape(1, 24, 48, 9, 48),
            shape(3, 72, 24, 16, 16),
            shape(2, 8, 5, 7, 62),
        ]
        .into_iter()
        .enumerate()
        {
            let t = conv::transposed(&s);
            assert!(applies(&t), "{s:?}: its input gradient should run on the direct pass");
            let (dy, w) = (pseudo(s.output_len(), 11 + i as u64), pseudo(s.weight_len(), 13));
            let (flipped, t2) = conv::flipped_transposed(&w, &s);
            assert_eq!(t2, t);
            let want = forward(&dy, &flipped, None, false, &t);
            assert_eq!(input_gradient(&dy, &w, &s), want, "{s:?}");
        }
    }

    /// The same bits on one thread as on the pool's two or more: every output is one task's.
    #[test]
    fn gives_the_same_bits_on_any_thread_count() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            return;
        }
        let s = shape(2, 24, 24, 40, 64);
        let (x, w, bias) = (pseudo(s.input_len(), 3), pseudo(s.weight_len(), 4), pseudo(s.cout, 5));
        let many = forward(&x, &w, Some(&bias), true, &s);
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        assert_eq!(one.install(|| forward(&x, &w, Some(&bias), true, &s)), many);
    }

    /// Shapes the pass leaves to im2col.
    #[test]
    fn leaves_the_shapes_it_loses_on() {
        assert!(!applies(&shape(8, 24, 24, 12, 12)), "rows of 12");
        assert!(!applies(&shape(8, 48, 48, 8, 8)), "rows of 8");
        assert!(!applies(&shape(2, 24, 24, 20, 20)), "rows between 16 and a block");
        assert!(!applies(&shape(2, 12, 12, 33, 33)), "a last block almost empty");
        assert!(!applies(&shape(1, 24, 24, 40, 40)), "a last block three quarters empty");
        assert!(!applies(&shape(1, 64, 20, 128, 128)), "output channels not in blocks of 8 or 12");
        assert!(
            !applies(&ConvShape {
                kernel: 1,
                pad: 0,
                ..shape(1, 12, 12, 128, 128)
            }),
            "a 1x1 kernel"
        );
    }
}
