//! KPAL's scale pyramid on plain `f32` slices (`model::kernels`): the 2x2 average
//! down-sampling of the radiance to the coarser scales, and the coarse-to-fine step that puts a
//! coarser scale's result into a finer one, `fine - alpha up2(down2(fine)) + alpha up2(coarse)`
//! (nearest up-sampling, `alpha` one channel broadcast over the colour's), with their gradients.
//!
//! Burn computes the step as seven ops (an average pooling, two interpolations, two products, a
//! difference and a sum), each a pass with an output of its own, and its backward as as many
//! again; with the pooling of the radiance that was 2-3% of a cpu-width training step and about
//! 2% of a shipped model's `denoise` (docs/benchmarks.md), mostly on one core. Here the step is
//! one pass over the fine scale, each block of 2x2 pixels averaged where it is used. The forward
//! results are Burn's bits: the same f32 operations in the same order (the block's four values
//! summed row by row from the top left, divided by 4; then the difference and the sum in the
//! composition's order; no fused multiply-adds), and so are the gradients: Burn's backward
//! passes' operations, their sums in the order Burn's reductions take (tested against Burn's),
//! but for the sign of a zero where Burn negates a sum's terms and this pass the sum.
//!
//! Layouts are NCHW: `fine` is `batch x channels x 2h x 2w`, `alpha` `batch x 1 x 2h x 2w`,
//! `coarse` `batch x channels x h x w`.

use super::chunks_written;
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// The shape of a down-sampling or of one coarse-to-fine step: the coarse scale's, `h x w`; the
/// fine one is `2h x 2w`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ScaleShape {
    pub batch: usize,
    pub channels: usize,
    pub h: usize,
    pub w: usize,
}

impl ScaleShape {
    fn coarse_plane(&self) -> usize {
        self.h * self.w
    }
    fn fine_plane(&self) -> usize {
        4 * self.h * self.w
    }
    pub fn coarse_len(&self) -> usize {
        self.batch * self.channels * self.coarse_plane()
    }
    pub fn fine_len(&self) -> usize {
        self.batch * self.channels * self.fine_plane()
    }
    pub fn alpha_len(&self) -> usize {
        self.batch * self.fine_plane()
    }
}

/// The average of the 2x2 block at `x` of the rows `top` and `bottom`, as Burn's pooling sums
/// it (from zero, row by row) and divides it.
#[inline(always)]
fn block_mean(top: &[f32], bottom: &[f32], x: usize) -> f32 {
    (((0.0 + top[2 * x]) + top[2 * x + 1]) + bottom[2 * x] + bottom[2 * x + 1]) / 4.0
}

/// 2x2 average down-sampling (Burn's `avg_pool2d` with a 2x2 kernel and stride): `fine` is
/// `batch x channels x 2h x 2w`; returns `batch x channels x h x w`.
pub fn down2(fine: &[f32], s: &ScaleShape) -> Vec<f32> {
    assert_eq!(fine.len(), s.fine_len(), "down2 input does not match {s:?}");
    let (w, fp) = (s.w, s.fine_plane());
    // SAFETY: each coarse plane's pixels are all written, a row at a time.
    unsafe {
        chunks_written(s.coarse_len(), s.coarse_plane(), |p, dst| {
            let src = &fine[p * fp..][..fp];
            super::wide::avx2(
                #[inline(always)]
                || {
                    for (row, rows) in dst.chunks_exact_mut(w).zip(src.chunks_exact(4 * w)) {
                        let (top, bottom) = rows.split_at(2 * w);
                        for (x, d) in row.iter_mut().enumerate() {
                            d.write(block_mean(top, bottom, x));
                        }
                    }
                },
            )
        })
    }
}

/// The gradient of [`down2`]'s input from its output's `g`: each coarse gradient over 4, at the
/// four pixels of its block.
pub fn down2_backward(g: &[f32], s: &ScaleShape) -> Vec<f32> {
    assert_eq!(g.len(), s.coarse_len(), "down2 gradient does not match {s:?}");
    let (w, cp) = (s.w, s.coarse_plane());
    // SAFETY: each fine plane's pixels are all written, two rows for each coarse row.
    unsafe {
        chunks_written(s.fine_len(), s.fine_plane(), |p, dst| {
            let src = &g[p * cp..][..cp];
            super::wide::avx2(
                #[inline(always)]
                || {
                    for (row, rows) in src.chunks_exact(w).zip(dst.chunks_exact_mut(4 * w)) {
                        for half in rows.chunks_exact_mut(2 * w) {
                            for (pair, &v) in half.chunks_exact_mut(2).zip(row) {
                                pair[0].write(v / 4.0);
                                pair[1].write(v / 4.0);
                            }
                        }
                    }
                },
            )
        })
    }
}

/// One coarse-to-fine step, `fine - alpha up2(down2(fine)) + alpha up2(coarse)`:
/// `batch x channels x 2h x 2w`.
pub fn combine(fine: &[f32], alpha: &[f32], coarse: &[f32], s: &ScaleShape) -> Vec<f32> {
    check_step(fine, alpha, coarse, s);
    let (w, fp, cp) = (s.w, s.fine_plane(), s.coarse_plane());
    // SAFETY: each fine plane's pixels are all written, two rows for each coarse row.
    unsafe {
        chunks_written(s.fine_len(), fp, |p, dst| {
            let b = p / s.channels;
            let (f, a, o) = (&fine[p * fp..][..fp], &alpha[b * fp..][..fp], &coarse[p * cp..][..cp]);
            let mut low = vec![0.0f32; w];
            super::wide::avx2(
                #[inline(always)]
                || {
                    for y in 0..s.h {
                        let rows = 4 * w * y..4 * w * (y + 1);
                        let (top, bottom) = f[rows.clone()].split_at(2 * w);
                        for (x, l) in low.iter_mut().enumerate() {
                            *l = block_mean(top, bottom, x);
                        }
                        let (out, a, o) = (&mut dst[rows.clone()], &a[rows], &o[w * y..][..w]);
                        for (half, f) in [top, bottom].into_iter().enumerate() {
                            let (out, a) = (&mut out[2 * w * half..][..2 * w], &a[2 * w * half..][..2 * w]);
                            for i in 0..2 * w {
                                out[i].write((f[i] - a[i] * low[i / 2]) + a[i] * o[i / 2]);
                            }
                        }
                    }
                },
            )
        })
    }
}

fn check_step(fine: &[f32], alpha: &[f32], coarse: &[f32], s: &ScaleShape) {
    // An empty shape would leave `alpha`'s gradient unwritten (no channel to sum).
    assert!(s.coarse_len() > 0, "internal: a coarse-to-fine step of an empty shape {s:?}");
    assert_eq!(
        (fine.len(), alpha.len(), coarse.len()),
        (s.fine_len(), s.alpha_len(), s.coarse_len()),
        "combine buffers do not match {s:?}"
    );
}

/// The gradients of [`combine`]'s `fine`, `alpha` and `coarse` from its result's `g`:
/// with `ga = g alpha` at each fine pixel, `g - (the sum of ga over the pixel's block) / 4`,
/// `(the sum over channels of g up2(coarse)) - (the sum over channels of g up2(down2(fine)))`
/// and each block's sum of `ga`: the f32 operations of Burn's backward of the composition, in
/// its order, so its bits (tested in `ops`; a zero may differ in sign).
pub fn combine_backward(g: &[f32], fine: &[f32], alpha: &[f32], coarse: &[f32], s: &ScaleShape) -> [Vec<f32>; 3] {
    check_step(fine, alpha, coarse, s);
    assert_eq!(g.len(), s.fine_len(), "combine gradient does not match {s:?}");
    let (w, fp, cp) = (s.w, s.fine_plane(), s.coarse_plane());
    let mut d_fine: Vec<f32> = Vec::with_capacity(s.fine_len());
    let mut d_coarse: Vec<f32> = Vec::with_capacity(s.coarse_len());
    // Plane by plane: the fine and coarse gradients of one channel of one image.
    d_fine.spare_capacity_mut()[..s.fine_len()]
        .par_chunks_mut(fp)
        .zip(d_coarse.spare_capacity_mut()[..s.coarse_len()].par_chunks_mut(cp))
        .enumerate()
        .for_each(|(p, (df, dc))| {
            let b = p / s.channels;
            let (g, a) = (&g[p * fp..][..fp], &alpha[b * fp..][..fp]);
            super::wide::avx2(
                #[inline(always)]
                || block_gradients(g, a, w, df, dc),
            )
        });
    // SAFETY: `block_gradients` writes every element of both planes of every (image, channel).
    unsafe {
        d_fine.set_len(s.fine_len());
        d_coarse.set_len(s.coarse_len());
    }
    // SAFETY: each image's alpha plane is written whole, a pixel at a time, by its first channel
    // (`check_step` refused a shape without one).
    let d_alpha = unsafe {
        chunks_written(s.alpha_len(), fp, |b, da| {
            // Burn's two sums over the channels, `sum g up2(coarse)` and `sum g up2(down2(fine))`,
            // channel by channel, the first row by row into `da`, the second into `lows`.
            let mut lows = vec![0.0f32; 4 * w];
            let mut low = vec![0.0f32; w];
            super::wide::avx2(
                #[inline(always)]
                || {
                    for y in 0..s.h {
                        let rows = 4 * w * y..4 * w * (y + 1);
                        let da = &mut da[rows.clone()];
                        for c in 0..s.channels {
                            let p = b * s.channels + c;
                            let (g, f, o) = (
                                &g[p * fp..][rows.clone()],
                                &fine[p * fp..][rows.clone()],
                                &coarse[p * cp..][w * y..][..w],
                            );
                            let (top, bottom) = f.split_at(2 * w);
                            for (x, l) in low.iter_mut().enumerate() {
                                *l = block_mean(top, bottom, x);
                            }
                            for (i, ((d, sl), &g)) in da.iter_mut().zip(lows.iter_mut()).zip(g).enumerate() {
                                let x = (i % (2 * w)) / 2;
                                // The first channel writes, the others add; both sums start
                                // from zero as Burn's do (which turns a -0 product into +0).
                                if c == 0 {
                                    d.write(0.0 + g * o[x]);
                                    *sl = 0.0 + g * low[x];
                                } else {
                                    *d.assume_init_mut() += g * o[x];
                                    *sl += g * low[x];
                                }
                            }
                        }
                        for (d, &sl) in da.iter_mut().zip(&lows) {
                            *d.assume_init_mut() -= sl;
                        }
                    }
                },
            )
        })
    };
    [d_fine, d_alpha, d_coarse]
}

/// One plane's `fine` and `coarse` gradients of [`combine_backward`], from the plane's `g` and
/// the image's `alpha` (`2h x 2w`, rows of `2w`).
#[inline(always)]
fn block_gradients(g: &[f32], a: &[f32], w: usize, df: &mut [MaybeUninit<f32>], dc: &mut [MaybeUninit<f32>]) {
    for (y, dc) in dc.chunks_exact_mut(w).enumerate() {
        let rows = 4 * w * y..4 * w * (y + 1);
        let (g, a, df) = (&g[rows.clone()], &a[rows.clone()], &mut df[rows]);
        for (x, dc) in dc.iter_mut().enumerate() {
            let at = [2 * x, 2 * x + 1, 2 * w + 2 * x, 2 * w + 2 * x + 1];
            let ga = at.map(|i| g[i] * a[i]);
            // Summed as Burn's nearest up-sampling gradient sums a block: from zero, in row order.
            let sum = (((0.0 + ga[0]) + ga[1]) + ga[2]) + ga[3];
            dc.write(sum);
            for i in at {
                df[i].write(g[i] - sum / 4.0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pseudo(n: usize, seed: u64) -> Vec<f32> {
        crate::ops::conv::tests::pseudo(n, seed)
    }

    /// Indices into the layouts, and the average of a block, in f64.
    struct Naive<'a> {
        s: ScaleShape,
        fine: &'a [f32],
    }

    impl Naive<'_> {
        fn fi(&self, b: usize, c: usize, y: usize, x: usize) -> usize {
            ((b * self.s.channels + c) * 2 * self.s.h + y) * 2 * self.s.w + x
        }
        fn ci(&self, b: usize, c: usize, y: usize, x: usize) -> usize {
            ((b * self.s.channels + c) * self.s.h + y) * self.s.w + x
        }
        fn ai(&self, b: usize, y: usize, x: usize) -> usize {
            (b * 2 * self.s.h + y) * 2 * self.s.w + x
        }
        fn low(&self, b: usize, c: usize, y: usize, x: usize) -> f64 {
            let (y0, x0) = (y / 2 * 2, x / 2 * 2);
            (0..4).map(|k| self.fine[self.fi(b, c, y0 + k / 2, x0 + k % 2)] as f64).sum::<f64>() / 4.0
        }
        /// Every (b, c, y, x) of the fine scale.
        fn fine_pixels(&self) -> impl Iterator<Item = (usize, usize, usize, usize)> + '_ {
            let s = self.s;
            (0..s.batch).flat_map(move |b| {
                (0..s.channels).flat_map(move |c| (0..2 * s.h).flat_map(move |y| (0..2 * s.w).map(move |x| (b, c, y, x))))
            })
        }
    }

    const SHAPES: [ScaleShape; 3] = [
        ScaleShape {
            batch: 2,
            channels: 3,
            h: 3,
            w: 5,
        },
        ScaleShape {
            batch: 1,
            channels: 6,
            h: 1,
            w: 1,
        },
        ScaleShape {
            batch: 3,
            channels: 1,
            h: 8,
            w: 17,
        },
    ];

    #[test]
    fn down2_and_its_gradient_match_the_definition() {
        for s in SHAPES {
            let fine = pseudo(s.fine_len(), 3);
            let n = Naive { s, fine: &fine };
            let down = down2(&fine, &s);
            let g = pseudo(s.coarse_len(), 4);
            let dx = down2_backward(&g, &s);
            for (b, c, y, x) in n.fine_pixels() {
                let j = n.ci(b, c, y / 2, x / 2);
                assert!((down[j] as f64 - n.low(b, c, y, x)).abs() <= 1e-6, "{s:?} {b},{c},{y},{x}");
                assert_eq!(dx[n.fi(b, c, y, x)], g[j] / 4.0, "{s:?} {b},{c},{y},{x}");
            }
        }
    }

    #[test]
    fn combine_and_its_gradients_match_the_definition() {
        for s in SHAPES {
            let (fine, alpha, coarse) = (pseudo(s.fine_len(), 5), pseudo(s.alpha_len(), 6), pseudo(s.coarse_len(), 7));
            let n = Naive { s, fine: &fine };
            let out = combine(&fine, &alpha, &coarse, &s);
            let g = pseudo(s.fine_len(), 8);
            let [df, da, dc] = combine_backward(&g, &fine, &alpha, &coarse, &s);
            let mut want_da = vec![0.0f64; s.alpha_len()];
            let mut want_dc = vec![0.0f64; s.coarse_len()];
            for (b, c, y, x) in n.fine_pixels() {
                let (i, j, k) = (n.fi(b, c, y, x), n.ci(b, c, y / 2, x / 2), n.ai(b, y, x));
                let (f, a, o, low) = (fine[i] as f64, alpha[k] as f64, coarse[j] as f64, n.low(b, c, y, x));
                assert!((out[i] as f64 - (f - a * low + a * o)).abs() <= 1e-6, "{s:?} {b},{c},{y},{x}");
                want_da[k] += g[i] as f64 * (o - low);
                want_dc[j] += g[i] as f64 * a;
                // d fine: g directly, less a quarter of the block's g alpha.
                let (y0, x0) = (y / 2 * 2, x / 2 * 2);
                let block: f64 = (0..4)
                    .map(|q| {
                        let (yy, xx) = (y0 + q / 2, x0 + q % 2);
                        g[n.fi(b, c, yy, xx)] as f64 * alpha[n.ai(b, yy, xx)] as f64
                    })
                    .sum();
                assert!(
                    (df[i] as f64 - (g[i] as f64 - block / 4.0)).abs() <= 1e-6,
                    "d fine {s:?} {b},{c},{y},{x}"
                );
            }
            for (got, want) in da.iter().zip(&want_da).chain(dc.iter().zip(&want_dc)) {
                assert!((*got as f64 - want).abs() <= 1e-5, "{s:?}: {got} against {want}");
            }
        }
    }
}
