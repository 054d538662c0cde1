//! The kernel's weights as the direct passes read them ([`super::direct`]): one bf16 matrix per
//! tap of the kernel, rows padded with zeros to a multiple of 32, for the forward pass and for
//! the input gradient (the flipped, transposed kernel of [`conv::flipped_transposed`](crate::ops::conv::flipped_transposed), packed
//! straight from the weights).
//!
//! Both are a strided gather of the `cout x cin x k x k` weights: a row of tap `t` of the
//! forward's matrix is one output channel's weights at tap `t` (stride `k * k`), a row of the
//! input gradient's is one input channel's at the mirrored tap over every output channel
//! (stride `cin * k * k`). Every pass packs its weights afresh (in training they change every
//! step), and with one image at paper width the element-wise packing was a fifth of the level-2
//! forward's time (0.7-1.2 ms for 256 -> 256 beside 3.5-4 ms of products); on AVX-512 the
//! rows are gathered 16 at a time.

use crate::ops::conv::{ConvShape, PARALLEL_WEIGHTS};
use crate::ops::tiles::{bf16_high, round_up, rounded};
use rayon::prelude::*;

/// The weights as one `coutp x cin` matrix per tap, `[kk][coutp][cin]` (`coutp` = `cout`
/// rounded up to 32, zero rows past `cout`): `y = sum over taps of W_t x_t`.
pub(super) fn forward(weight: &[f32], s: &ConvShape) -> Vec<u16> {
    let kk = s.kernel * s.kernel;
    Rows::new(kk, s.cout, s.cin, kk).gather(weight, |t, co| co * s.cin * kk + t)
}

/// The flipped, transposed kernel's matrices, `[kk][cinp][cout]` (`cinp` = `cin` rounded up to
/// 32): the forward matrices of [`conv::flipped_transposed`](crate::ops::conv::flipped_transposed)`(weight, s)`, whose convolution of
/// `dy` is the gradient of the input (stride 1).
pub(super) fn input_gradient(weight: &[f32], s: &ConvShape) -> Vec<u16> {
    let kk = s.kernel * s.kernel;
    Rows::new(kk, s.cin, s.cout, s.cin * kk).gather(weight, |t, ci| ci * kk + (kk - 1 - t))
}

/// The one matrix of [`super::down`]'s 1x1 convolution of `dy`, `[4 cin padded to 32][cout]`:
/// row `ci * 4 + ky * 2 + kx` holds `w[co][ci][ky][kx]` over `co` (`s` is 2x2, stride 2).
pub(super) fn down_input_gradient(weight: &[f32], s: &ConvShape) -> Vec<u16> {
    assert_eq!(s.kernel, 2, "internal: the down-sampling's taps for a 2x2 kernel");
    Rows::new(1, 4 * s.cin, s.cout, 4 * s.cin).gather(weight, |_, r| r)
}

/// `taps` matrices of `padded x cols` bf16: row `r < rows` of tap `t` holds
/// `src[start(t, r) + j * stride]` for `j < cols`, the rows from `rows` on are zero.
struct Rows {
    taps: usize,
    rows: usize,
    padded: usize,
    cols: usize,
    stride: usize,
}

impl Rows {
    /// `taps` matrices of `rows` rows (padded to 32) of `cols` elements `stride` apart.
    fn new(taps: usize, rows: usize, cols: usize, stride: usize) -> Self {
        Rows {
            taps,
            rows,
            padded: round_up(rows, 32),
            cols,
            stride,
        }
    }

    /// Row `r` of every tap in turn: the rows of one `r` read the same few lines of `src` (one
    /// output channel's weights in the forward matrices, one input channel's in the input
    /// gradient's), which stay in L1 from the first tap to the last. Tap by tap, as until
    /// 2026-12-24, every tap swept all the weights, which after the optimiser's update come
    /// from memory: 256 -> 256 took 0.39 ms (forward) and 0.40 ms (input gradient) that way,
    /// 0.20 and 0.25 ms this way, 384 -> 128 0.26 and 0.32 against 0.16 and 0.17 (a throwaway
    /// timing, the two alternating over copies of the weights larger than the L3).
    fn gather(&self, src: &[f32], start: impl Fn(usize, usize) -> usize + Sync) -> Vec<u16> {
        let mut out = vec![0u16; self.taps * self.padded * self.cols];
        if self.cols == 0 {
            return out;
        }
        let last = |first: usize| first + (self.cols - 1) * self.stride;
        let wide = wide_gather(self.stride);
        let fill = |r0: usize, mut taps: Vec<&mut [u16]>| {
            for (i, r) in (r0..(r0 + TASK_ROWS).min(self.rows)).enumerate() {
                for (t, tap) in taps.iter_mut().enumerate() {
                    let dst = &mut tap[i * self.cols..(i + 1) * self.cols];
                    let first = start(t, r);
                    assert!(last(first) < src.len(), "internal: tap rows past the weights");
                    if wide {
                        // SAFETY: the CPU has AVX-512F (just checked); the row's elements lie
                        // inside `src` (asserted above).
                        unsafe { gather_row(src, first, self.stride, dst) }
                    } else {
                        copy_row(src, first, self.stride, dst);
                    }
                }
            }
        };
        // Task `j` holds rows `j * TASK_ROWS ..` of every tap (the zero rows past `rows` left).
        let mut tasks: Vec<Vec<&mut [u16]>> = (0..self.rows.div_ceil(TASK_ROWS)).map(|_| Vec::with_capacity(self.taps)).collect();
        for tap in out.chunks_mut(self.padded * self.cols) {
            for (task, rows) in tasks.iter_mut().zip(tap[..self.rows * self.cols].chunks_mut(TASK_ROWS * self.cols)) {
                task.push(rows);
            }
        }
        let tasks = tasks.into_iter().enumerate().map(|(j, taps)| (j * TASK_ROWS, taps));
        if src.len() >= PARALLEL_WEIGHTS {
            tasks.collect::<Vec<_>>().into_par_iter().for_each(|(r0, taps)| fill(r0, taps));
        } else {
            tasks.for_each(|(r0, taps)| fill(r0, taps));
        }
        out
    }
}

/// Rows of every tap per task: 8 tasks for 128 output channels, 24 for the 384 input channels
/// of the paper width's widest decoder (kernels under `PARALLEL_WEIGHTS` weights, 64 -> 64 among
/// them, run their tasks on one thread).
const TASK_ROWS: usize = 16;

/// Whether [`gather_row`] can run: AVX-512F, and lane offsets up to 15 strides in 32 bits.
fn wide_gather(stride: usize) -> bool {
    std::arch::is_x86_feature_detected!("avx512f") && 15 * stride <= i32::MAX as usize
}

/// `dst[j] = bf16(src[first + j * stride])`, one element at a time.
fn copy_row(src: &[f32], first: usize, stride: usize, dst: &mut [u16]) {
    for (j, d) in dst.iter_mut().enumerate() {
        *d = (bf16_high(src[first + j * stride]) >> 16) as u16;
    }
}

/// [`copy_row`] with one AVX-512 gather and rounding per 16 elements (the tail one at a time).
///
/// # Safety
/// The CPU must have AVX-512F, `15 * stride` must fit an `i32`, and `first + (dst.len() - 1) *
/// stride` must lie inside `src`.
#[target_feature(enable = "avx512f")]
unsafe fn gather_row(src: &[f32], first: usize, stride: usize, dst: &mut [u16]) {
    use std::arch::x86_64::*;
    let index = super::lane_offsets(stride);
    let whole = dst.len() / 16 * 16;
    for (c, out) in dst[..whole].chunks_exact_mut(16).enumerate() {
        let from = src.as_ptr().add(first + 16 * c * stride) as *const i32;
        let b = _mm512_i32gather_epi32::<4>(index, from);
        let high = _mm512_srli_epi32::<16>(rounded(_mm512_castsi512_ps(b)));
        _mm256_storeu_si256(out.as_mut_ptr() as *mut __m256i, _mm512_cvtepi32_epi16(high));
    }
    copy_row(src, first + whole * stride, stride, &mut dst[whole..]);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::conv;

    /// Weights with every kind of value the rounding treats apart: ties to even either way,
    /// values that round up into the next exponent, infinities, NaNs, denormals, zeros.
    fn weights(n: usize) -> Vec<f32> {
        let special = [
            f32::from_bits(0x3F80_8000), // a tie, rounds down to even
            f32::from_bits(0x3F81_8000), // a tie, rounds up to even
            f32::from_bits(0x3FFF_FFFF), // rounds up into the next exponent
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            f32::from_bits(0x7F80_0001), // a signalling NaN
            f32::from_bits(0x0000_0001), // the smallest denormal
            -0.0,
        ];
        let mut rng = crate::rng::Rng::new(11);
        (0..n)
            .map(|i| {
                if i % 7 == 0 {
                    special[i / 7 % special.len()]
                } else {
                    rng.range(-3.0, 3.0)
                }
            })
            .collect()
    }

    /// One 8 x 8 image through `cin -> cout` with this kernel, stride and padding.
    fn shape(cin: usize, cout: usize, kernel: usize, stride: usize, pad: usize) -> ConvShape {
        ConvShape {
            batch: 1,
            cin,
            cout,
            h: 8,
            w: 8,
            kernel,
            stride,
            pad,
        }
    }

    fn bf16(x: f32) -> u16 {
        (bf16_high(x) >> 16) as u16
    }

    /// Both layouts, element by element from their definitions, for shapes whose rows are whole
    /// blocks of 16, have a tail, are shorter than 16 and are padded; and the input gradient's
    /// matrices are the forward ones of `conv::flipped_transposed`.
    #[test]
    fn tap_matrices_follow_their_definitions() {
        // (100, 75, 3) has enough weights to run in parallel, and rows past whole tasks.
        for (cin, cout, kernel) in [(64, 64, 3), (35, 40, 3), (7, 33, 3), (96, 25, 1), (32, 12, 5), (100, 75, 3)] {
            let s = shape(cin, cout, kernel, 1, kernel / 2);
            let kk = kernel * kernel;
            let w = weights(s.weight_len());
            let (coutp, cinp) = (round_up(cout, 32), round_up(cin, 32));
            let fwd = forward(&w, &s);
            assert_eq!(fwd.len(), kk * coutp * cin);
            for t in 0..kk {
                for co in 0..coutp {
                    for ci in 0..cin {
                        let want = if co < cout { bf16(w[(co * cin + ci) * kk + t]) } else { 0 };
                        assert_eq!(fwd[(t * coutp + co) * cin + ci], want, "forward {s:?} tap {t} [{co},{ci}]");
                    }
                }
            }
            let (flipped, shape) = conv::flipped_transposed(&w, &s);
            assert_eq!(input_gradient(&w, &s), forward(&flipped, &shape), "input gradient {s:?}");
            assert_eq!(input_gradient(&w, &s).len(), kk * cinp * cout);
        }
    }

    /// The down-sampling's matrix, element by element, for a padded and a whole row count.
    #[test]
    fn the_down_sampling_matrix_holds_each_tap_over_the_outputs() {
        for (cin, cout) in [(6, 32), (64, 128)] {
            let s = shape(cin, cout, 2, 2, 0);
            let w = weights(s.weight_len());
            let m = down_input_gradient(&w, &s);
            let padded = round_up(4 * cin, 32);
            assert_eq!(m.len(), padded * cout);
            for r in 0..padded {
                for co in 0..cout {
                    let (ci, t) = (r / 4, r % 4);
                    let want = if ci < cin { bf16(w[(co * cin + ci) * 4 + t]) } else { 0 };
                    assert_eq!(m[r * cout + co], want, "{cin} -> {cout}: [{r},{co}]");
                }
            }
        }
    }

    /// The gathered rows equal the element-wise ones, bit for bit (the path of CPUs without
    /// AVX-512F), over the special values and both strides.
    #[test]
    fn gathered_rows_match_the_copy() {
        if !wide_gather(9) {
            eprintln!("no AVX-512F here: the gather is not run (the copy is)");
            return;
        }
        let src = weights(40_000);
        for (first, stride, cols) in [(0, 9, 64), (4, 9, 37), (5, 640, 40), (1, 1, 31)] {
            let (mut want, mut got) = (vec![1u16; cols], vec![1u16; cols]);
            copy_row(&src, first, stride, &mut want);
            // SAFETY: AVX-512F is present (checked); the last element read lies inside `src`.
            unsafe { gather_row(&src, first, stride, &mut got) };
            assert_eq!(got, want, "first {first}, stride {stride}, {cols} columns");
        }
    }
}
