//! The block products on AVX512-BF16 (`VDPBF16PS`), for CPUs that have the instruction but no
//! tile units (AMD Zen 4 and later). It reads the tiles' packed memory unchanged: a row of a `B`
//! tile (16 columns of VNNI pairs, 64 bytes) is one register, and `VDPBF16PS` multiplies it
//! lane by lane with one `A` pair broadcast to every lane, adding both products to the 16 f32
//! accumulators of a row of `C`. A 32 x 32 block is computed in groups of 8 rows: 16
//! accumulators (8 rows by 2 halves of 16 columns) and the 2 registers of a `B` row, the 8
//! `A` pairs broadcast by the products themselves ([`group_products`]); each group re-reads
//! the steps' `B` from cache.

use std::arch::x86_64::*;

/// Rows of `C` a group keeps in registers.
const GROUP: usize = 8;

/// [`super::block_sum`]'s contract for `rows` (32, or 16 for [`super::block16`]) rows of `C` by
/// 32 columns, the ReLU applied to the sums in registers and the stores streaming as `store`
/// says.
///
/// # Safety
/// The CPU must have AVX-512F and AVX512-BF16 ([`super::unit`] chose this unit), and the memory
/// described must lie inside its buffers, as for [`super::block_sum`].
#[target_feature(enable = "avx512f,avx512bf16")]
pub(super) unsafe fn block_sum(
    rows: usize,
    steps: usize,
    step: impl Fn(usize) -> (*const u16, *const u16),
    (sa, a_half): (usize, usize),
    sb: usize,
    (c, ldc): (*mut f32, usize),
    init: Option<(*const f32, usize)>,
    store: super::Store,
) {
    debug_assert!(rows == 16 || rows == 32);
    // Strides in bf16 elements (the tile loads take bytes).
    let (a_row, b_row) = (sa / 2, sb / 2);
    // Streaming stores need 64-byte aligned rows.
    let streaming = store.streaming && (c as usize) % 64 == 0 && ldc % 16 == 0;
    for g in (0..rows).step_by(GROUP) {
        let mut acc = [[_mm512_setzero_ps(); 2]; GROUP];
        if let Some((c0, ld0)) = init {
            for (j, row) in acc.iter_mut().enumerate() {
                let src = c0.add((g + j) * ld0);
                *row = [_mm512_loadu_ps(src), _mm512_loadu_ps(src.add(16))];
            }
        }
        for s in 0..steps {
            let (a, b) = step(s);
            // A group never straddles the two halves of A (rows 0-15, 16-31).
            let a_g = if g < 16 {
                a.add(g * a_row)
            } else {
                a.add(a_half + (g - 16) * a_row)
            };
            let a_rows: [*const u16; GROUP] = std::array::from_fn(|j| a_g.add(j * a_row));
            for r in 0..16 {
                let b_r = b.add(r * b_row) as *const f32;
                let halves = (_mm512_loadu_ps(b_r), _mm512_loadu_ps(b_r.add(16)));
                group_products(&mut acc, halves, &a_rows, 4 * r);
            }
        }
        // The ReLU at the store (a separate pass over `acc` measured 2.5x slower: the
        // accumulators were spilled). `max(x, 0)` gives 0 for a NaN, as `f32::max` on the
        // other units; without the ReLU a NaN is stored as it is.
        let relu = |v: __m512| {
            if store.relu {
                _mm512_max_ps(v, _mm512_setzero_ps())
            } else {
                v
            }
        };
        for (j, row) in acc.iter().enumerate() {
            let dst = c.add((g + j) * ldc);
            let (lo, hi) = (relu(row[0]), relu(row[1]));
            if streaming {
                _mm512_stream_ps(dst, lo);
                _mm512_stream_ps(dst.add(16), hi);
            } else {
                _mm512_storeu_ps(dst, lo);
                _mm512_storeu_ps(dst.add(16), hi);
            }
        }
    }
}

/// `acc[j] += A pair of row j * b` for the group's 8 rows: the pair at byte `offset` of
/// `rows[j]`, broadcast to every lane of both halves of the `B` row `b` (16 `VDPBF16PS`).
///
/// The broadcasts are the instruction's own memory operand (`{1to16}`), each pair read twice,
/// in inline assembly because the compiler emits a separate `VBROADCASTSS` per pair for the
/// intrinsics. On the Zen 4 EPYC that form was 1-11% faster on every pass (a paper level 0
/// forward 298 against 268 GFLOP/s, the two alternating call by call in one process:
/// docs/benchmarks.md), the broadcast instructions taking slots from the products.
///
/// # Safety
/// The CPU must have AVX-512F and AVX512-BF16 (the caller's target features), and each
/// `rows[j] + offset` must point at 4 readable bytes.
#[inline]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn group_products(acc: &mut [[__m512; 2]; GROUP], (lo, hi): (__m512, __m512), rows: &[*const u16; GROUP], offset: usize) {
    let [[c00, c01], [c10, c11], [c20, c21], [c30, c31], [c40, c41], [c50, c51], [c60, c61], [c70, c71]] = acc;
    // SAFETY: `VDPBF16PS` reads 4 bytes at each `rows[j] + offset` (the caller's contract) and
    // writes only the accumulators; it touches no flags and no stack.
    std::arch::asm!(
        "vdpbf16ps {c00}, {lo}, dword ptr [{p0} + {off}]{{1to16}}",
        "vdpbf16ps {c01}, {hi}, dword ptr [{p0} + {off}]{{1to16}}",
        "vdpbf16ps {c10}, {lo}, dword ptr [{p1} + {off}]{{1to16}}",
        "vdpbf16ps {c11}, {hi}, dword ptr [{p1} + {off}]{{1to16}}",
        "vdpbf16ps {c20}, {lo}, dword ptr [{p2} + {off}]{{1to16}}",
        "vdpbf16ps {c21}, {hi}, dword ptr [{p2} + {off}]{{1to16}}",
        "vdpbf16ps {c30}, {lo}, dword ptr [{p3} + {off}]{{1to16}}",
        "vdpbf16ps {c31}, {hi}, dword ptr [{p3} + {off}]{{1to16}}",
        "vdpbf16ps {c40}, {lo}, dword ptr [{p4} + {off}]{{1to16}}",
        "vdpbf16ps {c41}, {hi}, dword ptr [{p4} + {off}]{{1to16}}",
        "vdpbf16ps {c50}, {lo}, dword ptr [{p5} + {off}]{{1to16}}",
        "vdpbf16ps {c51}, {hi}, dword ptr [{p5} + {off}]{{1to16}}",
        "vdpbf16ps {c60}, {lo}, dword ptr [{p6} + {off}]{{1to16}}",
        "vdpbf16ps {c61}, {hi}, dword ptr [{p6} + {off}]{{1to16}}",
        "vdpbf16ps {c70}, {lo}, dword ptr [{p7} + {off}]{{1to16}}",
        "vdpbf16ps {c71}, {hi}, dword ptr [{p7} + {off}]{{1to16}}",
        c00 = inout(zmm_reg) *c00, c01 = inout(zmm_reg) *c01,
        c10 = inout(zmm_reg) *c10, c11 = inout(zmm_reg) *c11,
        c20 = inout(zmm_reg) *c20, c21 = inout(zmm_reg) *c21,
        c30 = inout(zmm_reg) *c30, c31 = inout(zmm_reg) *c31,
        c40 = inout(zmm_reg) *c40, c41 = inout(zmm_reg) *c41,
        c50 = inout(zmm_reg) *c50, c51 = inout(zmm_reg) *c51,
        c60 = inout(zmm_reg) *c60, c61 = inout(zmm_reg) *c61,
        c70 = inout(zmm_reg) *c70, c71 = inout(zmm_reg) *c71,
        lo = in(zmm_reg) lo, hi = in(zmm_reg) hi,
        p0 = in(reg) rows[0], p1 = in(reg) rows[1], p2 = in(reg) rows[2], p3 = in(reg) rows[3],
        p4 = in(reg) rows[4], p5 = in(reg) rows[5], p6 = in(reg) rows[6], p7 = in(reg) rows[7],
        off = in(reg) offset,
        options(nostack, pure, readonly, preserves_flags),
    );
}

#[cfg(test)]
mod tests {
    use super::super::emulated;
    use super::*;

    /// The emulation's test operands (two steps of a 32 x 32 block), or `None`, with a notice,
    /// where the CPU has no AVX512-BF16.
    fn hardware_operands() -> Option<(Vec<u16>, Vec<u16>)> {
        if !(is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bf16")) {
            eprintln!("no AVX512-BF16 here: the VDPBF16PS block products are not run");
            return None;
        }
        let (_, _, pa, pb) = emulated::tests::operands();
        Some((pa, pb))
    }

    /// `block_sum`'s steps over those operands.
    fn steps<'a>(pa: &'a [u16], pb: &'a [u16]) -> impl Fn(usize) -> (*const u16, *const u16) + Copy + 'a {
        // SAFETY: both offsets lie inside the buffers built by `operands`.
        move |s: usize| unsafe { (pa.as_ptr().add(s * 2000), pb.as_ptr().add(s * 1600)) }
    }

    /// Against the emulation (itself tested against naive loops) on the same packed operands,
    /// padded strides and split `A`, from zero, from an initial block and accumulating in
    /// place, for 32 and 16 rows, with and without the ReLU: equal within the f32 rounding of a
    /// 64-term sum (after the ReLU, exactly 0 where the emulated sum is negative), and nothing
    /// written outside the block.
    #[test]
    fn block_sum_matches_the_emulation() {
        let Some((pa, pb)) = hardware_operands() else { return };
        let step = steps(&pa, &pb);
        // One NaN in the initial block: kept without the ReLU, 0 after it (as `f32::max`).
        let c0: Vec<f32> = (0..32 * 33)
            .map(|i| if i == 40 { f32::NAN } else { (i % 7) as f32 - 3.0 })
            .collect();
        let mut clipped = 0;
        for (rows, relu) in [(32, false), (16, false), (32, true), (16, true)] {
            for case in ["zero", "init", "in place"] {
                let (mut want, mut got) = (vec![f32::NAN; 32 * 33], vec![f32::NAN; 32 * 33]);
                if case == "in place" {
                    want.copy_from_slice(&c0);
                    got.copy_from_slice(&c0);
                }
                let init = |c: &[f32]| match case {
                    "zero" => None,
                    "init" => Some((c0.as_ptr(), 33)),
                    _ => Some((c.as_ptr(), 33)),
                };
                // SAFETY: the CPU has the features (checked); `step` stays inside `pa`/`pb`; the
                // blocks hold 32 rows of 33 floats.
                unsafe {
                    emulated::block_sum(rows, 2, &step, (80, 1000), 192, (want.as_mut_ptr(), 33), init(&want));
                    let store = super::super::Store { relu, streaming: false };
                    block_sum(rows, 2, step, (80, 1000), 192, (got.as_mut_ptr(), 33), init(&got), store);
                }
                for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                    let (m, n) = (i / 33, i % 33);
                    if m < rows && n < 32 {
                        let tol = 1e-5 * (1.0 + w.abs());
                        if w.is_nan() {
                            let kept = if relu { *g == 0.0 } else { g.is_nan() };
                            assert!(kept, "rows {rows} {case} relu {relu} [{m},{n}]: {g} for a NaN");
                        } else if relu && *w < 0.0 {
                            assert!((0.0..=tol).contains(g), "rows {rows} {case} relu [{m},{n}]: {g} for {w}");
                            clipped += 1;
                        } else {
                            assert!((g - w).abs() <= tol, "rows {rows} {case} relu {relu} [{m},{n}]: {g} vs {w}");
                        }
                    } else {
                        assert!(
                            g.to_bits() == w.to_bits(),
                            "rows {rows} {case}: wrote outside the block at [{m},{n}]"
                        );
                    }
                }
            }
        }
        assert!(clipped > 100, "the operands give negative sums for the ReLU to clip ({clipped})");
    }

    /// Streaming stores write the same bits as plain ones, on 64-byte aligned rows, and nothing
    /// outside the block.
    #[test]
    fn streaming_stores_match_plain_ones() {
        let Some((pa, pb)) = hardware_operands() else { return };
        let step = steps(&pa, &pb);
        // Rows of 48 floats (192 bytes), from a 64-byte aligned start.
        let ldc = 48;
        let blocks = |relu: bool, streaming: bool| -> Vec<u32> {
            let mut buf = vec![f32::NAN; 32 * ldc + 16];
            let skip = buf.as_ptr().align_offset(64);
            let c = &mut buf[skip..skip + 32 * ldc];
            assert_eq!(c.as_ptr() as usize % 64, 0);
            // SAFETY: the CPU has the features (checked); `step` stays inside `pa`/`pb`; `c`
            // holds 32 rows of 48 floats.
            unsafe {
                block_sum(
                    32,
                    2,
                    step,
                    (80, 1000),
                    192,
                    (c.as_mut_ptr(), ldc),
                    None,
                    super::super::Store { relu, streaming },
                );
                if streaming {
                    super::super::fence();
                }
            }
            c.iter().map(|v| v.to_bits()).collect()
        };
        for relu in [false, true] {
            let (plain, streamed) = (blocks(relu, false), blocks(relu, true));
            assert_eq!(plain, streamed, "relu {relu}");
            let untouched = plain.chunks(ldc).all(|row| row[32..].iter().all(|&b| b == f32::NAN.to_bits()));
            assert!(untouched, "wrote outside the block");
        }
    }
}
