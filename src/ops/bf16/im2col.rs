//! The bf16 passes by im2col: the f32 passes' tiles and im2col (`conv`), each tile's patches
//! packed into the tiles' layouts in its L2-resident scratch. They serve every shape the direct
//! passes (`direct`) do not: input channels not a multiple of 32, strides.
//!
//! - forward, per tile: `C (cout x pixels) = W (cout x patch) * patches (patch x pixels)`, the
//!   weights packed once per call as `A` rows, the tile's f32 im2col packed into VNNI pairs of
//!   patch rows (`B`), `C` into a scratch from which bias and ReLU are applied on the way out;
//! - weight gradient, per tile and chunk of input channels: `dW^T (patch x cout) += patches
//!   (patch x pixels) * dy^T (pixels x cout)`, the patches as `A` rows (pixels along K), `dy`
//!   as VNNI pairs of neighbouring pixels.

use crate::ops::conv::{patches, patches_of, with_scratch, written_vec, ConvShape, Tile, WeightGradPlan};
use crate::ops::tiles::{bf16_high, block, block16, pair, round_up, Tiles};
use crate::ops::SharedMut;
use rayon::prelude::*;

/// One thread's packed operands and product, kept across calls like `conv`'s im2col scratch.
#[derive(Default)]
struct Buffers {
    /// `A` rows in bf16.
    a: Vec<u16>,
    /// `B` in VNNI pairs (one `u32` a pair, the even row of K in the lower half).
    b: Vec<u32>,
    /// `C` (padded) before it is written out.
    c: Vec<f32>,
}

thread_local! {
    static BUFFERS: std::cell::RefCell<Buffers> = std::cell::RefCell::new(Buffers::default());
}

fn with_buffers<R>(f: impl FnOnce(&mut Buffers) -> R) -> R {
    BUFFERS.with(|cell| match cell.try_borrow_mut() {
        Ok(mut b) => f(&mut b),
        Err(_) => f(&mut Buffers::default()),
    })
}

avx512_where_present! {
    /// `rows` rows of `n` floats at `src` (row stride `ld`) as `rp x np` bf16 rows, zeros past
    /// them.
    ///
    /// # Safety
    /// `src` covers the rows.
    unsafe fn pack_rows(src: *const f32, rows: (usize, usize, usize), padded: (usize, usize), dst: &mut Vec<u16>) => pack_rows_body
}

#[inline(always)]
unsafe fn pack_rows_body(src: *const f32, (rows, n, ld): (usize, usize, usize), (rp, np): (usize, usize), dst: &mut Vec<u16>) {
    dst.resize(rp * np, 0);
    for r in 0..rp {
        let out = &mut dst[r * np..][..np];
        if r >= rows {
            out.fill(0);
            continue;
        }
        let row = std::slice::from_raw_parts(src.add(r * ld), n);
        for (o, &v) in out.iter_mut().zip(row) {
            *o = (bf16_high(v) >> 16) as u16;
        }
        out[n..].fill(0);
    }
}

avx512_where_present! {
    /// `rows` rows of `n` floats at `src` (row stride `ld`) as `B` in VNNI panels: for each
    /// panel of 32 columns, `kp / 2` rows of 32 pairs (rows `2p`, `2p + 1`), zeros past `rows`
    /// and `n`.
    ///
    /// # Safety
    /// As [`pack_rows`].
    unsafe fn pack_pairs(src: *const f32, rows: (usize, usize, usize), padded: (usize, usize), dst: &mut Vec<u32>) => pack_pairs_body
}

#[inline(always)]
unsafe fn pack_pairs_body(src: *const f32, (rows, n, ld): (usize, usize, usize), (kp, np): (usize, usize), dst: &mut Vec<u32>) {
    let panel = kp / 2 * 32;
    dst.resize(np / 32 * panel, 0);
    for p in 0..kp / 2 {
        let (r0, r1) = (2 * p, 2 * p + 1);
        for q in 0..np / 32 {
            let out = &mut dst[q * panel + p * 32..][..32];
            let j0 = q * 32;
            let cols = n.saturating_sub(j0).min(32);
            if r0 >= rows {
                out.fill(0);
                continue;
            }
            let s0 = std::slice::from_raw_parts(src.add(r0 * ld + j0), cols);
            if r1 < rows {
                let s1 = std::slice::from_raw_parts(src.add(r1 * ld + j0), cols);
                for ((o, &lo), &hi) in out.iter_mut().zip(s0).zip(s1) {
                    *o = pair(lo, hi);
                }
            } else {
                for (o, &lo) in out.iter_mut().zip(s0) {
                    *o = bf16_high(lo) >> 16;
                }
            }
            out[cols..].fill(0);
        }
    }
}

/// `dy^T` as `B`: `cout` rows of `n` floats at `src` (channel stride `ld`) become `np / 2` rows
/// (pairs of pixels) by `cp` columns (channels) in panels of 32 columns.
///
/// # Safety
/// As [`pack_rows`].
unsafe fn pack_pairs_transposed(src: *const f32, (cout, n, ld): (usize, usize, usize), (np, cp): (usize, usize), dst: &mut Vec<u32>) {
    let panel = np / 2 * 32;
    dst.clear();
    dst.resize(cp / 32 * panel, 0);
    for co in 0..cout {
        let row = std::slice::from_raw_parts(src.add(co * ld), n);
        let base = (co / 32) * panel + co % 32;
        let pairs = row.chunks_exact(2);
        if let [last] = pairs.remainder() {
            dst[base + (n / 2) * 32] = bf16_high(*last) >> 16;
        }
        for (i, p) in pairs.enumerate() {
            dst[base + i * 32] = pair(p[0], p[1]);
        }
    }
}

/// `y = conv(x, weight) + bias`, then `max(y, 0)` with `relu`.
pub(super) fn forward(x: &[f32], weight: &[f32], bias: Option<&[f32]>, relu: bool, s: &ConvShape) -> Vec<f32> {
    let (ohw, kl, cout) = (s.out_h() * s.out_w(), s.patch_len(), s.cout);
    let (kp, mp) = (round_up(kl, 32), round_up(cout, 16));
    let mut wa = Vec::new();
    // SAFETY: the weight holds cout rows of kl.
    unsafe { pack_rows(weight.as_ptr(), (cout, kl, kl), (mp, kp), &mut wa) };
    let tile_pass = |dst: SharedMut, tile: Tile| {
        with_scratch(|col| {
            with_buffers(|buf| {
                let n = tile.n;
                let np = round_up(n, 32);
                let (src, stride) = patches(x, s, tile, col);
                buf.c.resize(mp * np, 0.0);
                // SAFETY: `src` holds kl rows of the tile's n pixels (row stride `stride`); each
                // block reads 32 (or 16) rows of `wa` and one panel of `buf.b`, and writes its own
                // block of `buf.c` (mp x np). The tile then writes only its pixels [p0, p0 + n)
                // of every output channel of image b, disjoint from every other tile's.
                unsafe {
                    pack_pairs(src, (kl, n, stride), (kp, np), &mut buf.b);
                    let tiles = Tiles::configure();
                    for q in 0..np / 32 {
                        let panel = buf.b.as_ptr().add(q * kp / 2 * 32) as *const u16;
                        let mut i = 0;
                        while i + 32 <= mp {
                            block(
                                &tiles,
                                wa.as_ptr().add(i * kp),
                                panel,
                                buf.c.as_mut_ptr().add(i * np + q * 32),
                                kp,
                                np,
                                false,
                            );
                            i += 32;
                        }
                        if i < mp {
                            block16(
                                &tiles,
                                wa.as_ptr().add(i * kp),
                                panel,
                                buf.c.as_mut_ptr().add(i * np + q * 32),
                                kp,
                                np,
                            );
                        }
                    }
                    drop(tiles);
                    let out_tile = dst.0.add(tile.b * cout * ohw + tile.p0);
                    for co in 0..cout {
                        let out = std::slice::from_raw_parts_mut(out_tile.add(co * ohw), n);
                        let add = bias.map_or(0.0, |bias| bias[co]);
                        let sums = &buf.c[co * np..][..n];
                        if relu {
                            out.iter_mut().zip(sums).for_each(|(o, &v)| *o = (v + add).max(0.0));
                        } else {
                            out.iter_mut().zip(sums).for_each(|(o, &v)| *o = v + add);
                        }
                    }
                }
            })
        })
    };
    // SAFETY: the tiles cover every output pixel of every image once, and each tile writes all
    // of its pixels of every output channel.
    unsafe {
        written_vec(s.output_len(), |dst| {
            s.tiles().into_par_iter().for_each(|tile| tile_pass(dst, tile))
        })
    }
}

/// The gradient of the weight: `cout x cin x k x k`.
pub(super) fn backward_weight(x: &[f32], dy: &[f32], s: &ConvShape) -> Vec<f32> {
    let (ohw, cout, kk) = (s.out_h() * s.out_w(), s.cout, s.kernel * s.kernel);
    let cp = round_up(cout, 32);
    let plan = WeightGradPlan::new(s);
    // acc (rp x cp, row-major) += patches (rp x np) * dy_tile^T (np x cp).
    let add_tile = |acc: &mut Vec<f32>, (c0, c1): (usize, usize), tile: Tile| {
        with_scratch(|col| {
            with_buffers(|buf| {
                let (n, rows) = (tile.n, (c1 - c0) * kk);
                let (np, rp) = (round_up(n, 32), round_up(rows, 32));
                let (src, stride) = patches_of(x, s, tile, (c0, c1), col);
                // SAFETY: `src` holds the chunk's rows of the tile's n pixels, dy_tile cout rows
                // of n (channel stride ohw); acc is rp x cp (`accumulate`'s length below); every
                // block reads 32 rows of `buf.a`, one panel of `buf.b`, and updates its own block.
                unsafe {
                    let dy_tile = dy.as_ptr().add(tile.b * cout * ohw + tile.p0);
                    pack_rows(src, (rows, n, stride), (rp, np), &mut buf.a);
                    pack_pairs_transposed(dy_tile, (cout, n, ohw), (np, cp), &mut buf.b);
                    let tiles = Tiles::configure();
                    for i in (0..rp).step_by(32) {
                        for q in 0..cp / 32 {
                            let panel = buf.b.as_ptr().add(q * np / 2 * 32) as *const u16;
                            block(
                                &tiles,
                                buf.a.as_ptr().add(i * np),
                                panel,
                                acc.as_mut_ptr().add(i * cp + q * 32),
                                np,
                                cp,
                                true,
                            );
                        }
                    }
                }
            })
        })
    };
    let blocks = plan.accumulate(|(c0, c1)| round_up((c1 - c0) * kk, 32) * cp, add_tile);
    plan.gather(s, &blocks, |sum, _, j, co| sum[j * cp + co])
}
