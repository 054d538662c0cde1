//! Per-pixel kernel application (KPAL's reconstruction step) on plain `f32` slices:
//! `out[b,c,y,x] = sum_t w[b,t,y,x] * img[b,c,clamp(y+dy-r),clamp(x+dx-r)]`, tap
//! `t = dy*k + dx`, `r = k/2`, edges replicated; and its two gradients.
//!
//! Written out as composed tensor ops (`model::kernels::apply_kernels` on other backends) this is
//! k*k shifted slices, products and sums, each a full-size tensor with its own backward node.
//! Here every output row accumulates its k*k taps while the row stays in L1.

use super::SharedMut;
use rayon::prelude::*;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KpaShape {
    pub batch: usize,
    pub channels: usize,
    pub h: usize,
    pub w: usize,
    /// Kernel side (odd).
    pub k: usize,
}

impl KpaShape {
    pub fn image_len(&self) -> usize {
        self.batch * self.channels * self.h * self.w
    }
    pub fn weights_len(&self) -> usize {
        self.batch * self.k * self.k * self.h * self.w
    }
}

/// For a horizontal shift `d`, the columns `[lo, hi)` whose `x + d` lies inside the row;
/// columns left of `lo` read column 0, columns from `hi` on read column `w - 1`.
fn interior(w: usize, d: isize) -> (usize, usize) {
    let lo = ((-d).max(0) as usize).min(w);
    let hi = ((w as isize - d).clamp(0, w as isize) as usize).max(lo);
    (lo, hi)
}

/// The source row of output row `y` for tap row `dy`.
fn src_row(y: usize, dy: usize, r: usize, h: usize) -> usize {
    (y + dy).saturating_sub(r).min(h - 1)
}

/// `acc[x] += a[x] * src[clamp(x + d)]` over one row.
#[inline(always)]
fn shifted_fma(acc: &mut [f32], a: &[f32], src: &[f32], d: isize) {
    let w = acc.len();
    let (lo, hi) = interior(w, d);
    for x in 0..lo {
        acc[x] += a[x] * src[0];
    }
    let s0 = (lo as isize + d) as usize;
    if hi > lo {
        for ((o, &a), &v) in acc[lo..hi].iter_mut().zip(&a[lo..hi]).zip(&src[s0..s0 + hi - lo]) {
            *o += a * v;
        }
    }
    for x in hi..w {
        acc[x] += a[x] * src[w - 1];
    }
}

/// Output rows per task of [`gather_rows`].
const GATHER_ROWS: usize = 4;

/// The skeleton of the passes that build each output row from taps: for every image and block
/// of [`GATHER_ROWS`] output rows (in parallel), output row `y`, tap `(dy, dx)` and channel,
/// calls `f(out_row, plane, tap, y, dy, dx)`, where `plane` is that channel's plane of `planes`
/// and `tap` the image's `h x w` weight plane for the tap. The channels are innermost, so each
/// weight row is read once for all of them (3 at a time for the radiance, 6 for the blended
/// reconstruction's stack) while it is in L1; with the planes outermost, every channel read
/// the weights again from memory. Each output pixel still sums its taps in the same order.
fn gather_rows(
    planes: &[f32],
    weights: &[f32],
    s: &KpaShape,
    f: impl Fn(&mut [f32], &[f32], &[f32], usize, usize, usize) + Sync,
) -> Vec<f32> {
    let (hw, kk) = (s.h * s.w, s.k * s.k);
    let mut out = vec![0.0f32; s.image_len()];
    let blocks = s.h.div_ceil(GATHER_ROWS);
    let dst = SharedMut(out.as_mut_ptr());
    (0..s.batch * blocks).into_par_iter().for_each(|task| {
        let dst = dst;
        let (b, y0) = (task / blocks, (task % blocks) * GATHER_ROWS);
        let wb = &weights[b * kk * hw..][..kk * hw];
        super::wide::avx2(
            #[inline(always)]
            || {
                for y in y0..(y0 + GATHER_ROWS).min(s.h) {
                    for dy in 0..s.k {
                        for dx in 0..s.k {
                            let tap = &wb[(dy * s.k + dx) * hw..][..hw];
                            for c in 0..s.channels {
                                let bc = b * s.channels + c;
                                // SAFETY: task (b, y0) writes only rows [y0, y0 + GATHER_ROWS)
                                // of image b's planes.
                                let acc = unsafe { std::slice::from_raw_parts_mut(dst.0.add(bc * hw + y * s.w), s.w) };
                                f(acc, &planes[bc * hw..][..hw], tap, y, dy, dx);
                            }
                        }
                    }
                }
            },
        )
    });
    out
}

pub fn forward(img: &[f32], weights: &[f32], s: &KpaShape) -> Vec<f32> {
    assert_eq!(
        (img.len(), weights.len()),
        (s.image_len(), s.weights_len()),
        "kernel buffers do not match {s:?}"
    );
    let r = s.k / 2;
    gather_rows(
        img,
        weights,
        s,
        #[inline(always)]
        |acc, plane, tap, y, dy, dx| {
            let src = &plane[src_row(y, dy, r, s.h) * s.w..][..s.w];
            shifted_fma(acc, &tap[y * s.w..][..s.w], src, dx as isize - r as isize);
        },
    )
}

/// The gradient of the weights: `dw[b,t,y,x] = sum_c g[b,c,y,x] * img[b,c,shifted]`.
pub fn backward_weights(img: &[f32], g: &[f32], s: &KpaShape) -> Vec<f32> {
    assert_eq!(
        (img.len(), g.len()),
        (s.image_len(), s.image_len()),
        "kernel buffers do not match {s:?}"
    );
    let (hw, kk, r) = (s.h * s.w, s.k * s.k, s.k / 2);
    let mut dw = vec![0.0f32; s.weights_len()];
    dw.par_chunks_mut(hw).enumerate().for_each(|(bt, plane_dw)| {
        let (b, t) = (bt / kk, bt % kk);
        let (dy, dx) = (t / s.k, t % s.k);
        for c in 0..s.channels {
            let bc = b * s.channels + c;
            let (plane, gp) = (&img[bc * hw..(bc + 1) * hw], &g[bc * hw..(bc + 1) * hw]);
            for y in 0..s.h {
                let src = &plane[src_row(y, dy, r, s.h) * s.w..][..s.w];
                shifted_fma(
                    &mut plane_dw[y * s.w..(y + 1) * s.w],
                    &gp[y * s.w..(y + 1) * s.w],
                    src,
                    dx as isize - r as isize,
                );
            }
        }
    });
    dw
}

/// The gradient of the image: every output pixel's `g * w` goes back to the pixel its tap read
/// (edge pixels collect the replicated border's share).
pub fn backward_image(weights: &[f32], g: &[f32], s: &KpaShape) -> Vec<f32> {
    assert_eq!(
        (weights.len(), g.len()),
        (s.weights_len(), s.image_len()),
        "kernel buffers do not match {s:?}"
    );
    let (hw, kk, r) = (s.h * s.w, s.k * s.k, s.k / 2);
    let mut dimg = vec![0.0f32; s.image_len()];
    dimg.par_chunks_mut(hw).enumerate().for_each(|(bc, plane_d)| {
        let b = bc / s.channels;
        let gp = &g[bc * hw..(bc + 1) * hw];
        let wb = &weights[b * kk * hw..(b + 1) * kk * hw];
        let mut prod = vec![0.0f32; s.w];
        for y in 0..s.h {
            let grow = &gp[y * s.w..(y + 1) * s.w];
            for dy in 0..s.k {
                let dst = &mut plane_d[src_row(y, dy, r, s.h) * s.w..][..s.w];
                for dx in 0..s.k {
                    let wrow = &wb[(dy * s.k + dx) * hw + y * s.w..][..s.w];
                    for ((p, &a), &b) in prod.iter_mut().zip(grow).zip(wrow) {
                        *p = a * b;
                    }
                    let d = dx as isize - r as isize;
                    let (lo, hi) = interior(s.w, d);
                    dst[0] += prod[..lo].iter().sum::<f32>();
                    if hi > lo {
                        let s0 = (lo as isize + d) as usize;
                        for (o, &p) in dst[s0..s0 + hi - lo].iter_mut().zip(&prod[lo..hi]) {
                            *o += p;
                        }
                    }
                    dst[s.w - 1] += prod[hi..].iter().sum::<f32>();
                }
            }
        }
    });
    dimg
}

/// `acc[x] += a[x + d] * b[x + d]` where `x + d` lies in the row (zero outside).
#[inline(always)]
fn shifted_product_add(acc: &mut [f32], a: &[f32], b: &[f32], d: isize) {
    let (lo, hi) = interior(acc.len(), d);
    if hi > lo {
        let s0 = (lo as isize + d) as usize;
        for ((o, &a), &b) in acc[lo..hi].iter_mut().zip(&a[s0..s0 + hi - lo]).zip(&b[s0..s0 + hi - lo]) {
            *o += a * b;
        }
    }
}

/// `acc[x] += a[x] * b[x + d]` where `x + d` lies in the row (zero outside).
#[inline(always)]
fn product_shifted_add(acc: &mut [f32], a: &[f32], b: &[f32], d: isize) {
    let (lo, hi) = interior(acc.len(), d);
    if hi > lo {
        let s0 = (lo as isize + d) as usize;
        for ((o, &a), &b) in acc[lo..hi].iter_mut().zip(&a[lo..hi]).zip(&b[s0..s0 + hi - lo]) {
            *o += a * b;
        }
    }
}

/// The original S-LD's splat filter: source pixel `q` adds `w[b,t,q] * img[b,c,q]` to pixel
/// `q + d(t)`, `d(t) = (dy - r, dx - r)`; nothing comes from outside the image. (As a gather:
/// `out[p] = sum_t w[t, p - d(t)] * img[p - d(t)]`.) Same shapes as [`forward`].
pub fn splat_forward(img: &[f32], weights: &[f32], s: &KpaShape) -> Vec<f32> {
    assert_eq!(
        (img.len(), weights.len()),
        (s.image_len(), s.weights_len()),
        "splat buffers do not match {s:?}"
    );
    let r = s.k as isize / 2;
    gather_rows(
        img,
        weights,
        s,
        #[inline(always)]
        |acc, plane, tap, y, dy, dx| {
            let sy = y as isize + r - dy as isize;
            if (0..s.h as isize).contains(&sy) {
                let sy = sy as usize;
                shifted_product_add(acc, &tap[sy * s.w..][..s.w], &plane[sy * s.w..][..s.w], r - dx as isize);
            }
        },
    )
}

/// The image gradient of [`splat_forward`]: `d img[c,q] = sum_t w[t,q] * g[c, q + d(t)]`.
pub fn splat_backward_image(weights: &[f32], g: &[f32], s: &KpaShape) -> Vec<f32> {
    assert_eq!(
        (weights.len(), g.len()),
        (s.weights_len(), s.image_len()),
        "splat buffers do not match {s:?}"
    );
    let r = s.k as isize / 2;
    gather_rows(
        g,
        weights,
        s,
        #[inline(always)]
        |acc, gp, tap, q, dy, dx| {
            let y = q as isize + dy as isize - r;
            if (0..s.h as isize).contains(&y) {
                product_shifted_add(acc, &tap[q * s.w..][..s.w], &gp[y as usize * s.w..][..s.w], dx as isize - r);
            }
        },
    )
}

/// The weight gradient of [`splat_forward`]: `dw[t,q] = sum_c img[c,q] * g[c, q + d(t)]`.
pub fn splat_backward_weights(img: &[f32], g: &[f32], s: &KpaShape) -> Vec<f32> {
    assert_eq!(
        (img.len(), g.len()),
        (s.image_len(), s.image_len()),
        "splat buffers do not match {s:?}"
    );
    let (hw, kk, r) = (s.h * s.w, s.k * s.k, s.k as isize / 2);
    let mut dw = vec![0.0f32; s.weights_len()];
    dw.par_chunks_mut(hw).enumerate().for_each(|(bt, plane_dw)| {
        let (b, t) = (bt / kk, bt % kk);
        let (dy, dx) = ((t / s.k) as isize, (t % s.k) as isize);
        for c in 0..s.channels {
            let bc = b * s.channels + c;
            let (plane, gp) = (&img[bc * hw..(bc + 1) * hw], &g[bc * hw..(bc + 1) * hw]);
            for q in 0..s.h {
                let y = q as isize + dy - r;
                if y < 0 || y >= s.h as isize {
                    continue;
                }
                let grow = &gp[y as usize * s.w..][..s.w];
                product_shifted_add(&mut plane_dw[q * s.w..(q + 1) * s.w], &plane[q * s.w..(q + 1) * s.w], grow, dx - r);
            }
        }
    });
    dw
}

/// `exp(x)` for `x <= 0` (softmax arguments after the max is subtracted), branch-free so that the
/// compiler vectorises the loops that call it: libm's `expf` is a call per element, and it took
/// 4% of an Ours-C2 inference in `perf`. Cephes' single-precision scheme: `x = n ln2 + r` with
/// `|r| <= ln2 / 2` (n rounded by the 1.5 * 2^23 trick, ln2 split in two parts), a degree-6
/// polynomial for `exp(r)`, and `2^n` put into the exponent bits. Within 2 ulp of `exp` (unit test);
/// arguments below -87.3 give `exp(-87.3)` (about 1e-38) instead of a denormal or 0, which
/// changes no softmax: its largest tap is always `exp(0) = 1`.
#[inline(always)]
pub(crate) fn exp_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23
    let x = x.clamp(-87.3, 0.0);
    let rounded = x * LOG2E + ROUND;
    let n = rounded - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 0.166_666_65) * r + 0.5;
    let e = p * r * r + r + 1.0;
    // The integer n from the rounded value's bits (its unit in the last place is 1, so its bits
    // count n up from ROUND's): `n as i32`, a saturating conversion, compiled to four scalar
    // conversions with NaN and range checks per vector, 7% of a KPAL-C inference in `perf`.
    let n_int = (rounded.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    e * f32::from_bits(((n_int + 127) as u32) << 23)
}

/// Pixels per softmax task: a few rows of the planes, so each task's taps stay in L1/L2.
const SOFTMAX_CHUNK: usize = 1024;

/// Softmax over dim 1 of a `[batch, taps, hw]` buffer (the kernel heads' logits), computed per
/// pixel with the max subtracted. Burn's softmax on dim 1 of an NCHW tensor permutes to the
/// last dim and back, two strided copies of a 25-channel full-resolution tensor.
pub fn softmax_taps(x: &[f32], batch: usize, taps: usize, hw: usize) -> Vec<f32> {
    assert_eq!(x.len(), batch * taps * hw, "softmax buffer does not match [{batch}, {taps}, {hw}]");
    let mut y = vec![0.0f32; x.len()];
    let chunks = hw.div_ceil(SOFTMAX_CHUNK);
    let dst = SharedMut(y.as_mut_ptr());
    (0..batch * chunks).into_par_iter().for_each(|task| {
        let dst = dst;
        super::wide::avx2(
            #[inline(always)]
            || softmax_chunk(x, dst, taps, hw, task / chunks, (task % chunks) * SOFTMAX_CHUNK),
        )
    });
    y
}

/// [`softmax_taps`] on pixels `[p0, p0 + SOFTMAX_CHUNK)` of image `b`, written through `dst`.
#[inline(always)]
fn softmax_chunk(x: &[f32], dst: SharedMut, taps: usize, hw: usize, b: usize, p0: usize) {
    let n = SOFTMAX_CHUNK.min(hw - p0);
    let at = |t: usize| (b * taps + t) * hw + p0;
    let mut max = x[at(0)..at(0) + n].to_vec();
    for t in 1..taps {
        for (m, &v) in max.iter_mut().zip(&x[at(t)..at(t) + n]) {
            *m = m.max(v);
        }
    }
    let mut sum = vec![0.0f32; n];
    // SAFETY: task (b, p0) writes only pixels [p0, p0 + n) of every tap plane of image b.
    let out = |t: usize| unsafe { std::slice::from_raw_parts_mut(dst.0.add(at(t)), n) };
    for t in 0..taps {
        for (((o, &v), &m), s) in out(t).iter_mut().zip(&x[at(t)..at(t) + n]).zip(&max).zip(sum.iter_mut()) {
            *o = exp_nonpositive(v - m);
            *s += *o;
        }
    }
    for s in sum.iter_mut() {
        *s = 1.0 / *s;
    }
    for t in 0..taps {
        for (o, &r) in out(t).iter_mut().zip(&sum) {
            *o *= r;
        }
    }
}

/// The gradient of [`softmax_taps`] from its output `y`: `dx = y * (g - sum_t g*y)`.
pub fn softmax_taps_backward(y: &[f32], g: &[f32], batch: usize, taps: usize, hw: usize) -> Vec<f32> {
    assert_eq!(
        (y.len(), g.len()),
        (batch * taps * hw, batch * taps * hw),
        "softmax buffers do not match"
    );
    let mut dx = vec![0.0f32; y.len()];
    let chunks = hw.div_ceil(SOFTMAX_CHUNK);
    let dst = SharedMut(dx.as_mut_ptr());
    (0..batch * chunks).into_par_iter().for_each(|task| {
        let dst = dst;
        super::wide::avx2(
            #[inline(always)]
            || softmax_chunk_backward(y, g, dst, taps, hw, task / chunks, (task % chunks) * SOFTMAX_CHUNK),
        )
    });
    dx
}

/// [`softmax_taps_backward`] on pixels `[p0, p0 + SOFTMAX_CHUNK)` of image `b`, written
/// through `dst`.
#[inline(always)]
fn softmax_chunk_backward(y: &[f32], g: &[f32], dst: SharedMut, taps: usize, hw: usize, b: usize, p0: usize) {
    let n = SOFTMAX_CHUNK.min(hw - p0);
    let at = |t: usize| (b * taps + t) * hw + p0;
    let mut dot = vec![0.0f32; n];
    for t in 0..taps {
        for ((d, &a), &b) in dot.iter_mut().zip(&y[at(t)..at(t) + n]).zip(&g[at(t)..at(t) + n]) {
            *d += a * b;
        }
    }
    for t in 0..taps {
        // SAFETY: as in softmax_taps, each task owns its pixels.
        let out = unsafe { std::slice::from_raw_parts_mut(dst.0.add(at(t)), n) };
        for (((o, &a), &b), &d) in out.iter_mut().zip(&y[at(t)..at(t) + n]).zip(&g[at(t)..at(t) + n]).zip(&dot) {
            *o = a * (b - d);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pseudo(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = crate::rng::Rng::new(seed);
        (0..n).map(|_| rng.f32() * 2.0 - 1.0).collect()
    }

    fn clamp(v: isize, n: usize) -> usize {
        v.clamp(0, n as isize - 1) as usize
    }

    /// The definition, pixel by pixel, forward and the gradients of `sum(out * g)`.
    fn naive(img: &[f32], wt: &[f32], g: &[f32], s: &KpaShape) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (hw, kk, r) = (s.h * s.w, s.k * s.k, (s.k / 2) as isize);
        let (mut out, mut dimg, mut dw) = (vec![0.0f64; img.len()], vec![0.0f64; img.len()], vec![0.0f64; wt.len()]);
        for b in 0..s.batch {
            for c in 0..s.channels {
                for y in 0..s.h {
                    for x in 0..s.w {
                        let o = (b * s.channels + c) * hw + y * s.w + x;
                        for t in 0..kk {
                            let (dy, dx) = ((t / s.k) as isize, (t % s.k) as isize);
                            let i = (b * s.channels + c) * hw + clamp(y as isize + dy - r, s.h) * s.w + clamp(x as isize + dx - r, s.w);
                            let wi = (b * kk + t) * hw + y * s.w + x;
                            out[o] += (wt[wi] * img[i]) as f64;
                            dimg[i] += (g[o] * wt[wi]) as f64;
                            dw[wi] += (g[o] * img[i]) as f64;
                        }
                    }
                }
            }
        }
        let f = |v: Vec<f64>| v.into_iter().map(|v| v as f32).collect();
        (f(out), f(dimg), f(dw))
    }

    /// The splat's definition, source pixel by source pixel, and the gradients of `sum(out * g)`.
    #[test]
    fn splat_matches_the_definition() {
        let shape = |batch, channels, h, w, k| KpaShape { batch, channels, h, w, k };
        for (i, s) in [shape(2, 3, 9, 11, 5), shape(1, 1, 6, 4, 9), shape(1, 2, 2, 3, 5)]
            .iter()
            .enumerate()
        {
            let (hw, kk, r) = (s.h * s.w, s.k * s.k, (s.k / 2) as isize);
            let seed = 40 + 10 * i as u64;
            let (img, wt, g) = (
                pseudo(s.image_len(), seed),
                pseudo(s.weights_len(), seed + 1),
                pseudo(s.image_len(), seed + 2),
            );
            let (mut out, mut dimg, mut dw) = (vec![0.0f64; img.len()], vec![0.0f64; img.len()], vec![0.0f64; wt.len()]);
            for b in 0..s.batch {
                for c in 0..s.channels {
                    for qy in 0..s.h as isize {
                        for qx in 0..s.w as isize {
                            for t in 0..kk {
                                let (py, px) = (qy + (t / s.k) as isize - r, qx + (t % s.k) as isize - r);
                                if py < 0 || px < 0 || py >= s.h as isize || px >= s.w as isize {
                                    continue;
                                }
                                let q = (b * s.channels + c) * hw + (qy as usize) * s.w + qx as usize;
                                let p = (b * s.channels + c) * hw + (py as usize) * s.w + px as usize;
                                let wi = (b * kk + t) * hw + (qy as usize) * s.w + qx as usize;
                                out[p] += (wt[wi] * img[q]) as f64;
                                dimg[q] += (wt[wi] * g[p]) as f64;
                                dw[wi] += (img[q] * g[p]) as f64;
                            }
                        }
                    }
                }
            }
            for (name, got, want) in [
                ("out", splat_forward(&img, &wt, s), out),
                ("dimg", splat_backward_image(&wt, &g, s), dimg),
                ("dw", splat_backward_weights(&img, &g, s), dw),
            ] {
                for (j, (a, b)) in got.iter().zip(&want).enumerate() {
                    assert!((*a as f64 - b).abs() < 1e-5, "{name}[{j}] = {a}, definition {b} for {s:?}");
                }
            }
        }
    }

    #[test]
    fn exp_nonpositive_is_within_2_ulp() {
        for i in 0..=200_000 {
            let x = -87.0 * i as f32 / 200_000.0;
            let want = (x as f64).exp();
            let got = exp_nonpositive(x) as f64;
            let ulp = (want as f32).next_up() as f64 - want as f32 as f64;
            assert!((got - want).abs() <= 2.0 * ulp, "exp({x}) = {got}, want {want}");
        }
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert!(exp_nonpositive(-1000.0) < 1e-37 && exp_nonpositive(-1000.0) >= 0.0);
    }

    #[test]
    fn softmax_matches_the_definition() {
        let (b, t, hw) = (2, 5, 2500); // more than one chunk per image
        let x: Vec<f32> = pseudo(b * t * hw, 7).iter().map(|v| v * 30.0).collect();
        let g = pseudo(b * t * hw, 8);
        let y = softmax_taps(&x, b, t, hw);
        let dx = softmax_taps_backward(&y, &g, b, t, hw);
        for bi in 0..b {
            for p in 0..hw {
                let idx = |ti: usize| (bi * t + ti) * hw + p;
                let m = (0..t).map(|ti| x[idx(ti)] as f64).fold(f64::MIN, f64::max);
                let z: f64 = (0..t).map(|ti| (x[idx(ti)] as f64 - m).exp()).sum();
                let want: Vec<f64> = (0..t).map(|ti| (x[idx(ti)] as f64 - m).exp() / z).collect();
                let dot: f64 = (0..t).map(|ti| want[ti] * g[idx(ti)] as f64).sum();
                for ti in 0..t {
                    assert!((y[idx(ti)] as f64 - want[ti]).abs() < 1e-6, "y at {bi},{ti},{p}");
                    let d = want[ti] * (g[idx(ti)] as f64 - dot);
                    assert!((dx[idx(ti)] as f64 - d).abs() < 1e-6, "dx at {bi},{ti},{p}");
                }
            }
        }
    }

    #[test]
    fn matches_the_definition() {
        let shape = |batch, channels, h, w, k| KpaShape { batch, channels, h, w, k };
        // The model's 5x5, a 3x3, and images narrower than the kernel (every tap clamps).
        for (i, s) in [
            shape(2, 3, 9, 11, 5),
            shape(1, 2, 6, 4, 3),
            shape(2, 1, 2, 3, 5),
            shape(1, 3, 1, 1, 3),
        ]
        .iter()
        .enumerate()
        {
            let seed = 10 * i as u64;
            let (img, wt, g) = (
                pseudo(s.image_len(), seed),
                pseudo(s.weights_len(), seed + 1),
                pseudo(s.image_len(), seed + 2),
            );
            let (out, dimg, dw) = naive(&img, &wt, &g, s);
            for (name, got, want) in [
                ("out", forward(&img, &wt, s), out),
                ("dimg", backward_image(&wt, &g, s), dimg),
                ("dw", backward_weights(&img, &g, s), dw),
            ] {
                for (j, (a, b)) in got.iter().zip(&want).enumerate() {
                    assert!((a - b).abs() < 1e-5, "{name}[{j}] = {a}, naive {b} for {s:?}");
                }
            }
        }
    }
}
