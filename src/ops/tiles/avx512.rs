//! The block products on AVX512-BF16 (`VDPBF16PS`), for CPUs that have the instruction but no
//! tile units (AMD Zen 4 and later). It reads the tiles' packed memory unchanged: a row of a `B`
//! tile (16 columns of VNNI pairs, 64 bytes) is one register, and `VDPBF16PS` multiplies it
//! lane by lane with one `A` pair broadcast to every lane, adding both products to the 16 f32
//! accumulators of a row of `C`. A 32 x 32 block is computed in groups of 8 rows: 16
//! accumulators (8 rows by 2 halves of 16 columns), the 2 registers of a `B` row and the group's
//! 8 `A` pairs; each group re-reads the steps' `B` from cache, prefetching each next step's
//! rows as it goes ([`prefetch_row`]).
//!
//! The pairs reach the products in one of two [`Broadcast`] forms, the same sums in the same
//! order: as the products' own memory operand ([`group_products`]: faster on the Zen 4 EPYC),
//! or broadcast once into a register that both halves' products read
//! ([`group_products_from_registers`]: 12-18% faster paper-width steps on the Zen 5 EPYC).
//! [`Broadcast::chosen`] picks one by the CPU's family (docs/benchmarks.md has the measurements).

use std::arch::x86_64::*;

/// Rows of `C` a group keeps in registers.
const GROUP: usize = 8;

/// How a group's `A` pairs are broadcast to the lanes of its products.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Broadcast {
    /// As the products' own memory operand (`{1to16}`), each pair read twice ([`group_products`]).
    /// On the Zen 4 EPYC 1-11% faster than [`Broadcast::Register`] on every pass: the broadcast
    /// instructions took slots from the products.
    Operand,
    /// One `VBROADCASTSS` per pair into a register, read by the products of both halves
    /// ([`group_products_from_registers`]). On the Zen 5 EPYC 9-37% faster than
    /// [`Broadcast::Operand`] on every pass, whose products with a memory operand reached 79%
    /// of the register-only peak even on data in L1.
    Register,
}

impl Broadcast {
    /// The form for this CPU, decided once: `DECOMPDN_BF16_BROADCAST=operand|register` where the
    /// environment sets it (to compare the two on one machine), else [`Broadcast::Operand`] on
    /// AMD family 19h (Zen 4, where it was measured faster) and [`Broadcast::Register`] on every
    /// other CPU: measured faster on AMD family 1Ah (Zen 5), and not measured on the others
    /// (an Intel CPU with AVX512-BF16 runs the tile units where it has them).
    pub(super) fn chosen() -> Broadcast {
        static FORM: std::sync::OnceLock<Broadcast> = std::sync::OnceLock::new();
        *FORM.get_or_init(|| {
            let by_cpu = if amd_family() == Some(0x19) {
                Broadcast::Operand
            } else {
                Broadcast::Register
            };
            match std::env::var("DECOMPDN_BF16_BROADCAST").as_deref() {
                Err(_) | Ok("") => by_cpu,
                Ok("operand") => Broadcast::Operand,
                Ok("register") => Broadcast::Register,
                Ok(other) => {
                    eprintln!(
                        "note: DECOMPDN_BF16_BROADCAST={other:?} is not \"operand\" or \"register\"; using {by_cpu:?} (this CPU's form)"
                    );
                    by_cpu
                }
            }
        })
    }
}

/// The CPU's family (CPUID leaf 1, the extended family added) where it is an AMD one.
pub(super) fn amd_family() -> Option<u32> {
    let (vendor, leaf1) = (__cpuid(0), __cpuid(1));
    let amd = (vendor.ebx, vendor.edx, vendor.ecx) == (0x6874_7541, 0x6974_6E65, 0x444D_4163);
    let base = (leaf1.eax >> 8) & 0xF;
    let family = if base == 0xF { base + ((leaf1.eax >> 20) & 0xFF) } else { base };
    amd.then_some(family)
}

/// [`super::block_sum`]'s contract for `rows` (32, or 16 for [`super::block16`]) rows of `C` by
/// 32 columns, the ReLU applied to the sums in registers and the stores streaming, or of bf16
/// pairs of rows, as `store` says, the pairs broadcast in the form `form` ([`super::block_sum`] and [`super::block16`] pass
/// [`Broadcast::chosen`]; the tests pass each form).
///
/// # Safety
/// The CPU must have AVX-512F and AVX512-BF16 ([`super::unit`] chose this unit), and the memory
/// described must lie inside its buffers, as for [`super::block_sum`].
pub(super) unsafe fn block_sum(
    form: Broadcast,
    rows: usize,
    steps: usize,
    step: impl Fn(usize) -> (*const u16, *const u16),
    a_layout: (usize, usize),
    sb: usize,
    out: (*mut f32, usize),
    init: Option<(*const f32, usize)>,
    store: super::Store,
) {
    match form {
        Broadcast::Operand => sums::<true>(rows, steps, step, a_layout, sb, out, init, store),
        Broadcast::Register => sums::<false>(rows, steps, step, a_layout, sb, out, init, store),
    }
}

/// [`block_sum`] with the pairs broadcast as the products' operand (`OPERAND`), else into
/// registers.
///
/// # Safety
/// As [`block_sum`].
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn sums<const OPERAND: bool>(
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
        // The last group's products also prefetch the 32 columns after the block's (see
        // [`prefetch_row`]).
        let last = g + GROUP == rows;
        for s in 0..steps {
            let (a, b) = step(s);
            let b_next = (s + 1 < steps).then(|| step(s + 1).1);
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
                if let Some(next) = b_next {
                    prefetch_row(next.add(r * b_row));
                }
                if last {
                    prefetch_row(b.wrapping_add(r * b_row + 64));
                }
                if OPERAND {
                    group_products(&mut acc, halves, &a_rows, 4 * r);
                } else {
                    group_products_from_registers(&mut acc, halves, &a_rows, 4 * r);
                }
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
        if store.pairs {
            // Rows g + j and g + j + 1 as the pairs of plane (g + j) / 2 (a group starts on an
            // even row).
            for j in (0..GROUP).step_by(2) {
                let dst = (c as *mut u32).add((g + j) / 2 * ldc) as *mut __m512i;
                for h in 0..2 {
                    let (lo, hi) = (rounded(relu(acc[j][h])), rounded(relu(acc[j + 1][h])));
                    _mm512_storeu_si512(dst.add(h), _mm512_or_si512(hi, _mm512_srli_epi32::<16>(lo)));
                }
            }
            continue;
        }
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

/// Asks for the 128 bytes from `p` (a row of 32 columns of `B`, two or three cache lines as `p`
/// is aligned) in L1, for [`sums`]: each group's products prefetch the next step's `B` rows, and
/// the block's last group also the 32 columns after the block's in each row of its steps (the
/// next block's `B` where the caller walks a row of pixels block by block, as the direct passes
/// do; elsewhere a few loads for nothing). A prefetch never faults, so `p` may lie past the
/// buffer; the address is formed with `wrapping_add` for that reason.
///
/// On the Zen 5 EPYC these prefetches took the paper-width U-Net's bf16 forward at 256 px from
/// 754-801 to 815-843 GFLOP/s and an Ours-C4 inference from 11.75-12.71 to 11.08-11.94 s/MP
/// (docs/benchmarks.md); not measured on the Zen 4. Why the hardware prefetchers miss these
/// lines was not found out (that VM has no hardware counters); perhaps the streams: a step's 16
/// `B` rows lie whole planes apart, and the tap offsets move them by a row or a pixel.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn prefetch_row(p: *const u16) {
    let p = p as *const i8;
    _mm_prefetch::<_MM_HINT_T0>(p);
    _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(64));
    _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(127));
}

/// [`super::store_pairs`] with AVX-512: 16 lanes of a row pair at a time.
///
/// # Safety
/// The CPU must have AVX-512F, and `dst` hold 16 rows of 32 pairs, `ldp` apart.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn store_pairs(c: &[f32; 1024], (dst, ldp): (*mut u32, usize), relu: bool) {
    let clip = |v: __m512| if relu { _mm512_max_ps(v, _mm512_setzero_ps()) } else { v };
    for j in 0..16 {
        for h in 0..2 {
            let lo = rounded(clip(_mm512_loadu_ps(c.as_ptr().add(2 * j * 32 + 16 * h))));
            let hi = rounded(clip(_mm512_loadu_ps(c.as_ptr().add((2 * j + 1) * 32 + 16 * h))));
            _mm512_storeu_si512(
                dst.add(j * ldp + 16 * h) as *mut __m512i,
                _mm512_or_si512(hi, _mm512_srli_epi32::<16>(lo)),
            );
        }
    }
}

/// [`bf16_high`](super::bf16_high) on 16 lanes: each float rounded to bf16 (nearest even) in
/// the upper half of its lane, the lower half zero; a NaN made quiet; subnormals kept (not
/// `VCVTNE2PS2BF16`, which flushes them).
///
/// # Safety
/// The CPU must have AVX-512F.
#[inline]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn rounded(x: __m512) -> __m512i {
    let b = _mm512_castps_si512(x);
    let odd = _mm512_and_si512(_mm512_srli_epi32::<16>(b), _mm512_set1_epi32(1));
    let up = _mm512_add_epi32(b, _mm512_add_epi32(_mm512_set1_epi32(0x7FFF), odd));
    let high = _mm512_set1_epi32(0xFFFF_0000u32 as i32);
    // |x| above infinity's bits: a NaN (both sides non-negative, so the signed compare holds).
    let nan = _mm512_cmpgt_epi32_mask(_mm512_and_si512(b, _mm512_set1_epi32(0x7FFF_FFFF)), _mm512_set1_epi32(0x7F80_0000));
    let quiet = _mm512_or_si512(b, _mm512_set1_epi32(0x0040_0000));
    _mm512_and_si512(_mm512_mask_mov_epi32(up, nan, quiet), high)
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

/// [`group_products`] with each pair broadcast once into a register ([`Broadcast::Register`]):
/// the intrinsics, which rustc 1.95 compiles to one `VBROADCASTSS` and two register-only
/// `VDPBF16PS` per row, no spills (`objdump -d` of `sums::<false>`; a compiler that folded the
/// broadcast into the products would make this the other form, with the same sums).
///
/// # Safety
/// As [`group_products`].
#[inline]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn group_products_from_registers(
    acc: &mut [[__m512; 2]; GROUP],
    (lo, hi): (__m512, __m512),
    rows: &[*const u16; GROUP],
    offset: usize,
) {
    let (lo, hi): (__m512bh, __m512bh) = (std::mem::transmute(lo), std::mem::transmute(hi));
    for (row, &a) in acc.iter_mut().zip(rows) {
        // `offset` counts bytes; the pair is read as the f32 with the same bits.
        let pair: __m512bh = std::mem::transmute(_mm512_set1_ps((a.add(offset / 2) as *const f32).read_unaligned()));
        row[0] = _mm512_dpbf16_ps(row[0], lo, pair);
        row[1] = _mm512_dpbf16_ps(row[1], hi, pair);
    }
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
    /// place, for 32 and 16 rows, with and without the ReLU, in both broadcast forms: equal
    /// within the f32 rounding of a 64-term sum (after the ReLU, exactly 0 where the emulated
    /// sum is negative), and nothing written outside the block.
    #[test]
    fn block_sum_matches_the_emulation() {
        for form in [Broadcast::Operand, Broadcast::Register] {
            matches_the_emulation(form);
        }
    }

    fn matches_the_emulation(form: Broadcast) {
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
                    let store = super::super::Store {
                        relu,
                        ..super::super::Store::PLAIN
                    };
                    block_sum(form, rows, 2, step, (80, 1000), 192, (got.as_mut_ptr(), 33), init(&got), store);
                }
                for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                    let (m, n) = (i / 33, i % 33);
                    if m < rows && n < 32 {
                        let tol = 1e-5 * (1.0 + w.abs());
                        if w.is_nan() {
                            let kept = if relu { *g == 0.0 } else { g.is_nan() };
                            assert!(kept, "{form:?} rows {rows} {case} relu {relu} [{m},{n}]: {g} for a NaN");
                        } else if relu && *w < 0.0 {
                            assert!((0.0..=tol).contains(g), "{form:?} rows {rows} {case} relu [{m},{n}]: {g} for {w}");
                            clipped += 1;
                        } else {
                            assert!(
                                (g - w).abs() <= tol,
                                "{form:?} rows {rows} {case} relu {relu} [{m},{n}]: {g} vs {w}"
                            );
                        }
                    } else {
                        assert!(
                            g.to_bits() == w.to_bits(),
                            "{form:?} rows {rows} {case}: wrote outside the block at [{m},{n}]"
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
                    Broadcast::chosen(),
                    32,
                    2,
                    step,
                    (80, 1000),
                    192,
                    (c.as_mut_ptr(), ldc),
                    None,
                    super::super::Store {
                        relu,
                        streaming,
                        pairs: false,
                    },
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

    /// The two broadcast forms give the same bits: the same products summed in the same order,
    /// so that which form a CPU runs changes no result. From an initial block and from zero,
    /// 32 and 16 rows, with and without the ReLU.
    #[test]
    fn broadcast_forms_give_the_same_bits() {
        let Some((pa, pb)) = hardware_operands() else { return };
        let step = steps(&pa, &pb);
        let c0: Vec<f32> = (0..32 * 33).map(|i| ((i * 37) % 11) as f32 * 0.37 - 2.0).collect();
        for (rows, relu, from) in [(32, false, true), (32, true, false), (16, false, false), (16, true, true)] {
            let run = |form: Broadcast| -> Vec<u32> {
                let mut c = vec![f32::NAN; 32 * 33];
                let init = from.then_some((c0.as_ptr(), 33));
                let store = super::super::Store {
                    relu,
                    ..super::super::Store::PLAIN
                };
                // SAFETY: the CPU has the features (checked); `step` stays inside `pa`/`pb`; the
                // block holds 32 rows of 33 floats.
                unsafe { block_sum(form, rows, 2, step, (80, 1000), 192, (c.as_mut_ptr(), 33), init, store) };
                c.iter().map(|v| v.to_bits()).collect()
            };
            assert_eq!(
                run(Broadcast::Operand),
                run(Broadcast::Register),
                "rows {rows} relu {relu} init {from}"
            );
        }
    }
}
