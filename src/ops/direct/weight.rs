//! The f32 weight gradient of a 3x3, stride-1, size-preserving convolution, straight from the
//! input and output-gradient rows (no im2col), on CPUs with AVX-512F.
//!
//! A task copies both operands' rows of a piece of the batch (a band of one image's rows, or
//! whole small images) onto one bordered layout: rows of `w + 2` floats, the input with its zero
//! border (the band's row `r` holding input row `y0 - 1 + r` from column 1 on, zeros around), the
//! output gradient from the corner (row `r` holding output row `y0 + r`, columns `w` and `w + 1`
//! zero). Position `q` of the gradient and its tap `(ky, kx)` of the input then sit
//! `ky (w + 2) + kx` apart, so each tap's gradient is a dot product of every gradient row with
//! every input row shifted by that offset: `dW[co][ci][ky][kx] = sum over q of dy[co][q]
//! x[ci][q + ky (w + 2) + kx]` (the zero columns of the gradient drop the products that wrap
//! around a row, for finite inputs: an infinite or NaN input at a row's first or last column
//! makes those taps' gradients NaN, where the exact sum leaves them out). A kernel keeps 4
//! output x 4 input channels of one tap in 16 AVX-512 accumulators over the piece's positions,
//! then adds their lanes ([`lane_sums`]).
//!
//! Each task sums one chunk of input channels over one group of pieces; the groups' sums are
//! added in their order, so the bits are the same on any number of threads. The order differs
//! from im2col's gemm, so the two agree to rounding (tested against the naive loops and it).

use crate::ops::conv::{self, ConvShape};

/// Output channels of a block.
const CO: usize = 4;
/// Input channels of a block. (4 x 6 and 6 x 4, 24 accumulators, measured the same as 4 x 4 and
/// pad the 16, 32 and 64 channels of the shipped `kpal-c`'s layers.)
const CI: usize = 4;
/// Positions (floats of one channel) a piece aims at: a block's 8 channel rows then stay in
/// the L1 across the nine taps (2048 measured slower, 512 too: more lane sums).
const TARGET: usize = 1024;
/// Fewest positions a piece aims at where the channels are many.
const MIN_TARGET: usize = 256;
/// Most input channels of a chunk.
const CHUNK: usize = 64;
/// Floats of one task's copy it aims at (1.5 MiB; 768 KiB cut 256 -> 256 at 32 px into pieces
/// of half an image, 7% slower).
const COPY_FLOATS: usize = 393_216;
/// Fewest tasks: chunks times groups of pieces, enough for both cores.
const MIN_TASKS: usize = 4;

/// Whether [`backward_weight`] runs `s`: a 3x3 kernel, stride 1, padding 1, and AVX-512F.
/// Measured against [`conv::backward_weight_im2col`] (`examples/conv_passes`, medians, the two
/// in turn, 2026-12-24 on a Zen 5): faster at every shape of a cpu-width step and of a
/// paper-width KPAL-C step but one, even there (docs/benchmarks.md).
pub(in crate::ops) fn applies(s: &ConvShape) -> bool {
    s.kernel == 3 && s.stride == 1 && s.pad == 1 && std::arch::is_x86_feature_detected!("avx512f")
}

/// One image's rows `[y0, y1)`.
#[derive(Clone, Copy, Debug)]
struct Band {
    b: usize,
    y0: usize,
    y1: usize,
}

/// The bands one task copies at once, each with where its rows start in a channel of the copy.
#[derive(Clone, Debug)]
struct Piece {
    bands: Vec<(Band, usize)>,
    /// Floats of one channel of the copy.
    stride: usize,
}

impl Piece {
    /// Floats of a band's place in the copy: its input rows and the one above and below, two
    /// more (the gradient's last zero columns read there), to a cache line.
    fn place(band: &Band, row: usize) -> usize {
        ((band.y1 - band.y0 + 2) * row + 2).next_multiple_of(16)
    }

    fn new(bands: Vec<Band>, row: usize) -> Self {
        let mut at = 0;
        let bands = bands
            .into_iter()
            .map(|band| {
                let start = at;
                at += Piece::place(&band, row);
                (band, start)
            })
            .collect();
        Piece { bands, stride: at }
    }
}

/// How the gradient is split: chunks of input channels (whole blocks, at most [`CHUNK`] where
/// the layer has more), pieces of about `target` positions, and tasks of one chunk and one
/// group of consecutive pieces each.
struct Plan {
    ci_blocks: usize,
    chunks: usize,
    pieces: Vec<Piece>,
    groups: usize,
}

impl Plan {
    fn new(s: &ConvShape) -> Self {
        let ci_blocks = s.cin.div_ceil(CI);
        let by_size = s.cin.div_ceil(CHUNK);
        let widest = ci_blocks.div_ceil(by_size) * CI;
        let target = (COPY_FLOATS / (dy_rows(s) + widest)).clamp(MIN_TARGET, TARGET);
        let pieces = pieces(s, target);
        let chunks = by_size.max(MIN_TASKS.div_ceil(pieces.len())).min(ci_blocks);
        let groups = pieces.len().min(MIN_TASKS.div_ceil(chunks));
        Plan {
            ci_blocks,
            chunks,
            pieces,
            groups,
        }
    }

    /// Input channels `[c0, c1)` of chunk `c`.
    fn chunk(&self, s: &ConvShape, c: usize) -> (usize, usize) {
        let blocks = |c: usize| c * self.ci_blocks / self.chunks;
        (blocks(c) * CI, (blocks(c + 1) * CI).min(s.cin))
    }

    /// The pieces of group `g`.
    fn group(&self, g: usize) -> &[Piece] {
        let n = self.pieces.len();
        &self.pieces[g * n / self.groups..(g + 1) * n / self.groups]
    }
}

/// The batch in pieces of about `target` positions: bands of rows where an image has more
/// (as many bands as the image has targets, rounded, of equal rows), else groups of whole
/// images (as many as make the target, rounded).
fn pieces(s: &ConvShape, target: usize) -> Vec<Piece> {
    let row = s.w + 2;
    let image = s.h * row;
    let bands: Vec<Vec<Band>> = if image >= target {
        let rows = s.h.div_ceil((image + target / 2) / target);
        (0..s.batch)
            .flat_map(|b| {
                (0..s.h).step_by(rows).map(move |y0| {
                    vec![Band {
                        b,
                        y0,
                        y1: (y0 + rows).min(s.h),
                    }]
                })
            })
            .collect()
    } else {
        let per = ((target + image / 2) / image).clamp(1, s.batch);
        (0..s.batch)
            .step_by(per)
            .map(|b0| (b0..(b0 + per).min(s.batch)).map(|b| Band { b, y0: 0, y1: s.h }).collect())
            .collect()
    };
    bands.into_iter().map(|bands| Piece::new(bands, row)).collect()
}

/// The gradient of the weight, `cout x cin x 3 x 3`, as [`conv::backward_weight`] (whose
/// arguments these are), for a shape of [`applies`].
pub(in crate::ops) fn backward_weight(x: &[f32], dy: &[f32], s: &ConvShape) -> Vec<f32> {
    assert!(
        applies(s),
        "internal: a convolution the direct weight gradient does not cover: {s:?}"
    );
    assert_eq!(
        (x.len(), dy.len()),
        (s.input_len(), s.output_len()),
        "conv buffers do not match {s:?}"
    );
    let plan = Plan::new(s);
    let sums = conv::chunk_sums(plan.chunks, plan.groups, |c, g| {
        let chunk = plan.chunk(s, c);
        let mut acc = vec![0.0f32; s.cout.div_ceil(CO) * (chunk.1 - chunk.0).div_ceil(CI) * 9 * SUMS];
        conv::with_scratch(|scratch| {
            for piece in plan.group(g) {
                copy_piece(x, dy, s, piece, chunk, scratch);
                // SAFETY: AVX-512F (`applies`); the copy is as `copy_piece` leaves it.
                unsafe { piece_pass(s, piece, chunk, scratch, &mut acc) };
            }
        });
        acc
    });
    let mut dw = vec![0.0f32; s.weight_len()];
    for (c, sum) in sums.iter().enumerate() {
        scatter(sum, plan.chunk(s, c), s, &mut dw);
    }
    dw
}

/// A chunk's sums (blocks of output channels, blocks of the chunk's input channels, taps,
/// [`SUMS`]) into their places in `dw` (`cout x cin x 9`), the padding's dropped.
fn scatter(sum: &[f32], (c0, c1): (usize, usize), s: &ConvShape, dw: &mut [f32]) {
    let ci_blocks = (c1 - c0).div_ceil(CI);
    // Block by block in the order of `sum` (no division per weight): each block's SUMS for
    // each tap, to its channels that are not padding.
    for (k, taps) in sum.chunks_exact(9 * SUMS).enumerate() {
        let (co0, ci0) = (k / ci_blocks * CO, c0 + k % ci_blocks * CI);
        for c in 0..CO.min(s.cout.saturating_sub(co0)) {
            for j in 0..CI.min(c1.saturating_sub(ci0)) {
                let dst = &mut dw[((co0 + c) * s.cin + ci0 + j) * 9..][..9];
                for (t, d) in dst.iter_mut().enumerate() {
                    *d = taps[t * SUMS + c * CI + j];
                }
            }
        }
    }
}

/// Output-gradient channels of the copy, a whole number of blocks.
fn dy_rows(s: &ConvShape) -> usize {
    s.cout.next_multiple_of(CO)
}

/// Copies the piece's rows of every output-gradient channel and of input channels `[c0, c1)`
/// into `scratch` (the module's layout): [`dy_rows`] channels of `stride` floats, then the
/// input's, `c1 - c0` rounded up to a block. The channels past the real ones keep whatever an
/// earlier copy left (finite or not): their sums are dropped, and no lane of theirs reaches
/// another's sum.
fn copy_piece(x: &[f32], dy: &[f32], s: &ConvShape, piece: &Piece, (c0, c1): (usize, usize), scratch: &mut Vec<f32>) {
    let (row, hw, stride) = (s.w + 2, s.h * s.w, piece.stride);
    let xs = dy_rows(s) * stride;
    scratch.resize(xs + (c1 - c0).next_multiple_of(CI) * stride + 16, 0.0);
    for &(band, start) in &piece.bands {
        let n = band.y1 - band.y0;
        for co in 0..s.cout {
            let src = &dy[(band.b * s.cout + co) * hw..][..hw];
            let dst = &mut scratch[co * stride + start..][..n * row];
            for r in 0..n {
                let d = &mut dst[r * row..][..row];
                d[..s.w].copy_from_slice(&src[(band.y0 + r) * s.w..][..s.w]);
                d[s.w..].fill(0.0);
            }
        }
        let len = Piece::place(&band, row);
        for ci in c0..c1 {
            let src = &x[(band.b * s.cin + ci) * hw..][..hw];
            let dst = &mut scratch[xs + (ci - c0) * stride + start..][..len];
            for r in 0..n + 2 {
                let d = &mut dst[r * row..][..row];
                match (band.y0 + r).checked_sub(1).filter(|&iy| iy < s.h) {
                    Some(iy) => {
                        d[0] = 0.0;
                        d[1..1 + s.w].copy_from_slice(&src[iy * s.w..][..s.w]);
                        d[1 + s.w] = 0.0;
                    }
                    None => d.fill(0.0),
                }
            }
            dst[(n + 2) * row..].fill(0.0);
        }
    }
}

/// Floats of one block's sums at one tap: `CO x CI`, output channel major, one vector
/// ([`lane_sums`]).
const SUMS: usize = CO * CI;
const _: () = assert!(SUMS == 16, "lane_sums reduces 16 accumulators");

/// Every block of the copy and tap, added into `acc`: per block of output channels, block of the
/// chunk's input channels and tap, its [`SUMS`] sums ([`block`]).
///
/// # Safety
/// AVX-512F; `scratch` as [`copy_piece`] leaves it.
#[target_feature(enable = "avx512f")]
unsafe fn piece_pass(s: &ConvShape, piece: &Piece, (c0, c1): (usize, usize), scratch: &[f32], acc: &mut [f32]) {
    let (row, stride) = (s.w + 2, piece.stride);
    let xs = dy_rows(s) * stride;
    let (co_blocks, ci_blocks) = (s.cout.div_ceil(CO), (c1 - c0).div_ceil(CI));
    for cb in 0..ci_blocks {
        for ob in 0..co_blocks {
            let d = scratch.as_ptr().add(ob * CO * stride);
            let xb = scratch.as_ptr().add(xs + cb * CI * stride);
            for t in 0..9 {
                let sums = block(d, xb.add((t / 3) * row + t % 3), stride, &piece.bands, row);
                let at = &mut acc[((ob * ci_blocks + cb) * 9 + t) * SUMS..][..SUMS];
                at.iter_mut().zip(&sums).for_each(|(a, s)| *a += s);
            }
        }
    }
}

/// The `CO x CI` dot products of output-gradient rows `d` with input rows `x` (both `stride`
/// apart) over the bands' positions (each band's rows of `row` floats from its start), output
/// channel major.
#[target_feature(enable = "avx512f")]
unsafe fn block(d: *const f32, x: *const f32, stride: usize, bands: &[(Band, usize)], row: usize) -> [f32; SUMS] {
    use std::arch::x86_64::*;
    let mut acc = [[_mm512_setzero_ps(); CI]; CO];
    for &(band, start) in bands {
        let len = (band.y1 - band.y0) * row;
        let (d, x) = (d.add(start), x.add(start));
        let mut q = 0;
        while q + 16 <= len {
            let dv: [__m512; CO] = std::array::from_fn(|c| _mm512_loadu_ps(d.add(c * stride + q)));
            for j in 0..CI {
                let xv = _mm512_loadu_ps(x.add(j * stride + q));
                for c in 0..CO {
                    acc[c][j] = _mm512_fmadd_ps(dv[c], xv, acc[c][j]);
                }
            }
            q += 16;
        }
        if q < len {
            let mask: __mmask16 = (1u16 << (len - q)) - 1;
            let dv: [__m512; CO] = std::array::from_fn(|c| _mm512_maskz_loadu_ps(mask, d.add(c * stride + q)));
            for j in 0..CI {
                let xv = _mm512_maskz_loadu_ps(mask, x.add(j * stride + q));
                for c in 0..CO {
                    acc[c][j] = _mm512_fmadd_ps(dv[c], xv, acc[c][j]);
                }
            }
        }
    }
    lane_sums(&acc)
}

/// The sum of each accumulator's 16 lanes, accumulator `CI c + j` in lane `CI c + j`: four
/// rounds that each add pairs of vectors after interleaving them, halving the vectors and
/// doubling the accumulators each holds (45 instructions for the 16 sums, a third of 16
/// separate reductions; kept out of line, where inlined the compiler spilled the accumulators
/// in [`block`]'s loop).
#[target_feature(enable = "avx512f")]
#[inline(never)]
fn lane_sums(acc: &[[std::arch::x86_64::__m512; CI]; CO]) -> [f32; SUMS] {
    use std::arch::x86_64::*;
    let v: [__m512; 16] = std::array::from_fn(|i| acc[i / CI][i % CI]);
    // Pairs (a, b): each 128-bit lane holds partial sums of (a, b, a, b).
    let p: [__m512; 8] = std::array::from_fn(|i| {
        let (a, b) = (v[2 * i], v[2 * i + 1]);
        _mm512_add_ps(_mm512_unpacklo_ps(a, b), _mm512_unpackhi_ps(a, b))
    });
    // Quads: each 128-bit lane holds (a, b, c, d).
    let q: [__m512; 4] = std::array::from_fn(|i| {
        let (l, h) = (p[2 * i], p[2 * i + 1]);
        _mm512_add_ps(_mm512_shuffle_ps::<0b01_00_01_00>(l, h), _mm512_shuffle_ps::<0b11_10_11_10>(l, h))
    });
    // Lanes [0, 1] and [2, 3] of the pair added: (abcd, abcd, efgh, efgh).
    let lanes = |l: __m512, h: __m512| {
        _mm512_add_ps(
            _mm512_shuffle_f32x4::<0b10_00_10_00>(l, h),
            _mm512_shuffle_f32x4::<0b11_01_11_01>(l, h),
        )
    };
    let e = [lanes(q[0], q[1]), lanes(q[2], q[3])];
    let mut sums = [0.0; SUMS];
    // SAFETY: `sums` holds the 16 floats stored.
    unsafe { _mm512_storeu_ps(sums.as_mut_ptr(), lanes(e[0], e[1])) };
    sums
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::conv::tests::{naive_backward, pseudo, shape3 as shape};

    fn abs(v: &[f32]) -> Vec<f32> {
        v.iter().map(|v| v.abs()).collect()
    }

    /// Against the naive loops (within 1e-5 of the sum of the terms' magnitudes at each weight)
    /// and the im2col pass (twice that): a cpu-width layer (a piece per image), small images
    /// several to a piece, bands of rows within an image, input and output channels that are
    /// not whole blocks, chunks of input channels (70 and 130), positions that end in a partial
    /// vector (rows of 6, 39, 11 and 3 floats), a one-pixel image, and the same bits on one
    /// thread as on two and three.
    #[test]
    fn matches_the_naive_loops_and_the_im2col_pass() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            eprintln!("no AVX-512F here: the direct weight gradient does not run (the im2col one does)");
            return;
        }
        let cases = [
            shape(8, 12, 12, 32, 32),
            shape(8, 48, 48, 8, 8),
            shape(1, 10, 64, 40, 37),
            shape(1, 70, 5, 30, 50),
            shape(3, 3, 7, 5, 4),
            shape(2, 130, 6, 9, 9),
            shape(1, 4, 4, 1, 1),
            shape(1, 2, 3, 100, 1),
            shape(5, 6, 9, 3, 20),
        ];
        for (i, s) in cases.into_iter().enumerate() {
            assert!(applies(&s), "{s:?}");
            let (x, dy, wt) = (
                pseudo(s.input_len(), 3 + i as u64),
                pseudo(s.output_len(), 50 + i as u64),
                vec![0.0; s.weight_len()],
            );
            let (_, want, _) = naive_backward(&x, &wt, &dy, &s);
            let (_, bound, _) = naive_backward(&abs(&x), &wt, &abs(&dy), &s);
            let got = backward_weight(&x, &dy, &s);
            let im2col = conv::backward_weight_im2col(&x, &dy, &s);
            assert_eq!(got.len(), s.weight_len());
            for (j, ((&g, &w), &o)) in got.iter().zip(&want).zip(&im2col).enumerate() {
                let tol = 1e-5 * bound[j];
                assert!((g - w).abs() <= tol, "{s:?} [{j}]: {g} against {w}");
                assert!((g - o).abs() <= 2.0 * tol, "{s:?} [{j}]: {g} against im2col {o}");
            }
            let bits = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                pool.install(|| backward_weight(&x, &dy, &s))
            };
            assert!(bits(1) == got && bits(3) == got, "{s:?}: other bits on another thread count");
        }
    }

    /// What a copy leaves in the scratch buffer past its channels does not reach the next
    /// call's sums: a call on an input and output gradient of NaN, then one whose blocks are
    /// partly padding (6 output channels of 8, 5 input channels of 8) at the same places of the
    /// buffer (the same rows, so the same channel stride), on the same thread.
    #[test]
    fn an_earlier_copy_does_not_leak_into_the_padding() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            return;
        }
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let big = shape(1, 8, 8, 20, 20);
        let (nan_x, nan_dy) = (vec![f32::NAN; big.input_len()], vec![f32::NAN; big.output_len()]);
        assert!(one.install(|| backward_weight(&nan_x, &nan_dy, &big)).iter().all(|v| v.is_nan()));
        let s = shape(1, 5, 6, 20, 20);
        assert_eq!(Plan::new(&s).pieces[0].stride, Plan::new(&big).pieces[0].stride);
        let (x, dy) = (pseudo(s.input_len(), 2), pseudo(s.output_len(), 3));
        let got = one.install(|| backward_weight(&x, &dy, &s));
        let (_, want, _) = naive_backward(&x, &vec![0.0; s.weight_len()], &dy, &s);
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() <= 1e-4, "{g} against {w}");
        }
    }

    /// The plan: every image row in exactly one band of one piece, the bands' places in the copy
    /// apart, the chunks whole blocks covering the input channels once, and tasks enough for
    /// both cores wherever there are blocks and pieces enough.
    #[test]
    fn the_plan_covers_every_row_and_channel_once() {
        for s in [
            shape(8, 12, 12, 32, 32),
            shape(8, 48, 48, 8, 8),
            shape(2, 12, 12, 32, 32),
            shape(1, 64, 64, 128, 128),
            shape(1, 384, 128, 64, 64),
            shape(1, 256, 256, 32, 32),
            shape(3, 10, 5, 7, 9),
            shape(1, 2, 2, 1, 1),
        ] {
            let plan = Plan::new(&s);
            let mut rows = vec![0; s.batch * s.h];
            for piece in (0..plan.groups).flat_map(|g| plan.group(g)) {
                let mut end = 0;
                for &(band, start) in &piece.bands {
                    assert!(start >= end, "{s:?}: bands overlap in the copy");
                    end = start + Piece::place(&band, s.w + 2);
                    (band.y0..band.y1).for_each(|y| rows[band.b * s.h + y] += 1);
                }
                assert!(end <= piece.stride, "{s:?}");
            }
            assert!(rows.iter().all(|&n| n == 1), "{s:?}: rows {rows:?}");
            let mut channels = vec![0; s.cin];
            for c in 0..plan.chunks {
                let (c0, c1) = plan.chunk(&s, c);
                assert!(
                    c0 % CI == 0 && c0 < c1 && c1 - c0 <= CHUNK.max(CI * plan.ci_blocks.div_ceil(plan.chunks)),
                    "{s:?}"
                );
                (c0..c1).for_each(|c| channels[c] += 1);
            }
            assert!(channels.iter().all(|&n| n == 1), "{s:?}: channels {channels:?}");
            let most = plan.ci_blocks.min(MIN_TASKS) * plan.pieces.len().min(MIN_TASKS);
            assert!(
                plan.chunks * plan.groups >= MIN_TASKS.min(most),
                "{s:?}: {} x {}",
                plan.chunks,
                plan.groups
            );
        }
    }
}
