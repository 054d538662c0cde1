//! bf16 matrix multiply on the CPU's AMX tile units (Intel Sapphire Rapids and later): the
//! kernel the bf16 mixed-precision mode of issue 19 builds on. `C = A B` with `A: M x K` and
//! `B: K x N` in f32, rounded to bf16 (round to nearest even) when packed, products summed in
//! f32 by `TDPBF16PS`; `C` in f32.
//!
//! The tile instructions are written with `asm!` (stable; `is_x86_feature_detected!("amx-bf16")`
//! and the AMX intrinsics are not): CPUID says whether the units exist, and on Linux the process
//! must ask the kernel for the tile data state once (`arch_prctl(ARCH_REQ_XCOMP_PERM,
//! XFEATURE_XTILEDATA)`) before any thread uses it. [`available`] does both and caches the
//! answer; without AMX [`matmul`] is never called (the callers keep their f32 path).
//!
//! Layout: `A` is packed into rows of 32 bf16 per tile row (16 rows a tile), `B` into the
//! "VNNI" pairs the instruction wants (row k/2 holds, for every column n, the bf16 pair
//! `B[k][n], B[k+1][n]`), one contiguous panel per 32 columns. M and N are padded to multiples of 32 and K to a multiple of 32 with
//! zeros; each 32 x 32 block of `C` is four accumulator tiles (tmm0-3) fed by two `A` tiles
//! (tmm4-5) and two `B` tiles (tmm6-7) per step of 32 along K. Measured on this machine's AMX
//! (a register-only loop of `TDPBF16PS`): about 3.1 TFLOP/s on one core, about 21-23x its
//! AVX-512 FP32 peak (docs/benchmarks.md).

use rayon::prelude::*;

/// f32 to bf16, round to nearest even (NaN stays NaN).
pub fn to_bf16(x: f32) -> u16 {
    (bf16_high(x) >> 16) as u16
}

/// bf16 to f32 (exact).
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// Whether this CPU has AMX-BF16 and the OS lets this process use the tiles (asked once);
/// false where the environment sets `DECOMPDN_NO_AMX` (to run the fallback on such a CPU).
pub fn available() -> bool {
    static OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OK.get_or_init(detect)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> bool {
    use std::arch::x86_64::{__cpuid, __cpuid_count};
    // For trying the fallback on a machine that has the units.
    if std::env::var_os("DECOMPDN_NO_AMX").is_some() {
        return false;
    }
    let max_leaf = __cpuid(0).eax;
    if max_leaf < 7 {
        return false;
    }
    let edx = __cpuid_count(7, 0).edx;
    let (amx_bf16, amx_tile) = (edx & (1 << 22) != 0, edx & (1 << 24) != 0);
    if !(amx_bf16 && amx_tile) {
        return false;
    }
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: a syscall with plain integer arguments; it fails cleanly where unsupported.
    unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0 }
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> bool {
    false
}

pub(super) fn round_up(x: usize, m: usize) -> usize {
    x.div_ceil(m) * m
}

/// `A` (row-major `m x k`, leading dimension `lda`) as bf16 rows of `kp` (k padded to 32),
/// `mp` rows (m padded to 32).
fn pack_a(a: &[f32], m: usize, k: usize, lda: usize, mp: usize, kp: usize) -> Vec<u16> {
    let mut out = vec![0u16; mp * kp];
    for i in 0..m {
        for (o, &x) in out[i * kp..i * kp + k].iter_mut().zip(&a[i * lda..i * lda + k]) {
            *o = to_bf16(x);
        }
    }
    out
}

/// `B` (row-major `k x n`, leading dimension `ldb`) in VNNI pairs, panel by panel: for each
/// panel of 32 columns, `kp / 2` rows of 64 bf16, row `k/2` holding `(B[k][j], B[k+1][j])` for
/// the panel's 32 columns j (zeros past k and n). A tile of `B` is then 16 rows 128 bytes apart
/// inside one contiguous panel, not 16 rows a whole matrix row apart. Rows are packed in
/// parallel.
fn pack_b(b: &[f32], k: usize, n: usize, ldb: usize, kp: usize, np: usize) -> Vec<u16> {
    let panel = kp / 2 * 64;
    let mut out = vec![0u16; np / 32 * panel];
    let dst = SharedU16(out.as_mut_ptr());
    // One task per pair of rows of B (contiguous reads); it writes row r of every panel.
    (0..k.div_ceil(2)).into_par_iter().for_each(|r| {
        let dst = dst;
        for (half, kk) in [2 * r, 2 * r + 1].into_iter().enumerate() {
            if kk >= k {
                break;
            }
            for (j, &x) in b[kk * ldb..kk * ldb + n].iter().enumerate() {
                // SAFETY: (panel j / 32, row r, pair j % 32, half) is this task's alone, inside `out`.
                unsafe { *dst.0.add((j / 32) * panel + r * 64 + 2 * (j % 32) + half) = to_bf16(x) };
            }
        }
    });
    out
}

/// A raw pointer into the packed `B` that the packing tasks share; each writes its own rows.
#[derive(Clone, Copy)]
struct SharedU16(*mut u16);
// SAFETY: only a pointer; the tasks that share it write disjoint elements.
unsafe impl Send for SharedU16 {}
unsafe impl Sync for SharedU16 {}

/// The tile configuration: palette 1; tiles 0-7 all 16 rows of 64 bytes.
fn tile_config() -> [u8; 64] {
    let mut cfg = [0u8; 64];
    cfg[0] = 1;
    for t in 0..8 {
        cfg[16 + 2 * t] = 64;
        cfg[48 + t] = 16;
    }
    cfg
}

/// The tile units configured on this thread for [`block`] and [`block16`] while the value
/// lives; released (`TILERELEASE`) when it is dropped.
pub struct Tiles(());

impl Tiles {
    /// # Safety
    /// AMX must be [`available`]; no other `Tiles` may be alive on this thread.
    pub(super) unsafe fn configure() -> Tiles {
        let cfg = tile_config();
        std::arch::asm!("ldtilecfg [{0}]", in(reg) cfg.as_ptr(), options(nostack, readonly));
        Tiles(())
    }
}

impl Drop for Tiles {
    fn drop(&mut self) {
        // SAFETY: the tiles were configured by `configure` on this thread.
        unsafe { std::arch::asm!("tilerelease", options(nostack)) }
    }
}

/// One 32 x 32 block of `C` (row-major, leading dimension `ldc` floats) at `c`, from the packed
/// `A` rows at `a` (leading dimension `kp` bf16) and the packed `B` panel at `b` (rows of 64
/// bf16), over `kp` (a multiple of 32): `C = A B`, or `C += A B` with `accumulate`.
///
/// # Safety
/// A [`Tiles`] must be alive on this thread, and the pointers must cover 32 rows of `A`, the
/// `kp / 2` rows of the `B` panel and 32 rows of 32 floats of `C`.
pub(super) unsafe fn block(t: &Tiles, a: *const u16, b: *const u16, c: *mut f32, kp: usize, ldc: usize, accumulate: bool) {
    let step = |s: usize| (a.add(32 * s), b.add(16 * 64 * s));
    let init = accumulate.then_some((c as *const f32, ldc));
    block_sum(t, kp / 32, step, (kp * 2, 16 * kp), 128, (c, ldc), init);
}

/// One 32 x 32 block of `C` (at `c`, row-major, leading dimension `ldc` floats): `C = C0 + sum
/// over s < steps of A_s B_s`, where `step(s) = (a_s, b_s)` and `C0` is zero, or the 32 x 32
/// floats at `init = Some((c0, ld0))` (`C` itself to accumulate, a broadcast bias...). `A_s` is
/// 32 rows of 32 bf16, rows `sa` bytes apart, its rows 16-31 at `a_s + a_half` (elements);
/// `B_s` is 16 rows of VNNI pairs (32 columns), rows `sb` bytes apart, its columns 16-31 at
/// `b_s + 32`. The sum runs in four accumulator tiles (tmm0-3) fed by two `A` tiles (tmm4-5)
/// and two `B` tiles (tmm6-7).
///
/// # Safety
/// A [`Tiles`] must be alive on this thread, and every `A_s`, `B_s`, `C0` and `C` so described
/// must lie inside its buffer.
#[inline(always)]
pub(super) unsafe fn block_sum(
    _: &Tiles,
    steps: usize,
    step: impl Fn(usize) -> (*const u16, *const u16),
    (sa, a_half): (usize, usize),
    sb: usize,
    (c, ldc): (*mut f32, usize),
    init: Option<(*const f32, usize)>,
) {
    use std::arch::asm;
    let sc = ldc * 4; // bytes
    let (c00, c01, c10, c11) = (c, c.add(16), c.add(16 * ldc), c.add(16 * ldc + 16));
    if let Some((c0, ld0)) = init {
        asm!(
            "tileloadd tmm0, [{c00} + {sc}*1]",
            "tileloadd tmm1, [{c01} + {sc}*1]",
            "tileloadd tmm2, [{c10} + {sc}*1]",
            "tileloadd tmm3, [{c11} + {sc}*1]",
            c00 = in(reg) c0, c01 = in(reg) c0.add(16), c10 = in(reg) c0.add(16 * ld0), c11 = in(reg) c0.add(16 * ld0 + 16),
            sc = in(reg) ld0 * 4,
            options(nostack, readonly),
        );
    } else {
        asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3");
    }
    for s in 0..steps {
        let (a0, b0) = step(s);
        asm!(
            "tileloadd tmm4, [{a0} + {sa}*1]",
            "tileloadd tmm5, [{a1} + {sa}*1]",
            "tileloadd tmm6, [{b0} + {sb}*1]",
            "tileloadd tmm7, [{b1} + {sb}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            a0 = in(reg) a0,
            a1 = in(reg) a0.add(a_half),
            b0 = in(reg) b0,
            b1 = in(reg) b0.add(32), // 16 columns further: 16 pairs
            sa = in(reg) sa,
            sb = in(reg) sb,
            options(nostack, readonly),
        );
    }
    asm!(
        "tilestored [{c00} + {sc}*1], tmm0",
        "tilestored [{c01} + {sc}*1], tmm1",
        "tilestored [{c10} + {sc}*1], tmm2",
        "tilestored [{c11} + {sc}*1], tmm3",
        c00 = in(reg) c00,
        c01 = in(reg) c01,
        c10 = in(reg) c10,
        c11 = in(reg) c11,
        sc = in(reg) sc,
        options(nostack),
    );
}

/// [`block`] for a block of 16 rows (`C = A B` over 16 x 32): the last rows of an `A` whose
/// row count is a multiple of 16 but not of 32 (12 output channels pad to 16, not 32).
///
/// # Safety
/// As [`block`], with 16 rows of `A` and of `C`.
pub(super) unsafe fn block16(_: &Tiles, a: *const u16, b: *const u16, c: *mut f32, kp: usize, ldc: usize) {
    use std::arch::asm;
    let (sa, sb, sc) = (kp * 2, 128usize, ldc * 4);
    asm!("tilezero tmm0", "tilezero tmm1");
    let mut k = 0;
    while k < kp {
        let a0 = a.add(k);
        let b0 = b.add((k / 2) * 64);
        let b1 = b0.add(32);
        asm!(
            "tileloadd tmm4, [{a0} + {sa}*1]",
            "tileloadd tmm6, [{b0} + {sb}*1]",
            "tileloadd tmm7, [{b1} + {sb}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            a0 = in(reg) a0,
            b0 = in(reg) b0,
            b1 = in(reg) b1,
            sa = in(reg) sa,
            sb = in(reg) sb,
            options(nostack, readonly),
        );
        k += 32;
    }
    asm!(
        "tilestored [{c00} + {sc}*1], tmm0",
        "tilestored [{c01} + {sc}*1], tmm1",
        c00 = in(reg) c,
        c01 = in(reg) c.add(16),
        sc = in(reg) sc,
        options(nostack),
    );
}

/// The bits of `x` rounded to bf16 (nearest even), in the upper half of a `u32` (lower half
/// zero); NaN stays a quiet NaN. Written without branches so that loops over it vectorise.
#[inline(always)]
pub(super) fn bf16_high(x: f32) -> u32 {
    let b = x.to_bits();
    let rounded = b.wrapping_add(0x7FFF + ((b >> 16) & 1)) & 0xFFFF_0000;
    let nan = (b & 0x7FFF_FFFF) > 0x7F80_0000;
    if nan {
        (b | 0x0040_0000) & 0xFFFF_0000
    } else {
        rounded
    }
}

/// A VNNI pair: `lo` and `hi` rounded to bf16, `lo` in the lower half (the element of the even
/// row of `K`).
#[inline(always)]
pub(super) fn pair(lo: f32, hi: f32) -> u32 {
    bf16_high(hi) | (bf16_high(lo) >> 16)
}

/// `A` and `B` packed for [`matmul_packed`].
pub struct Packed {
    a: Vec<u16>,
    b: Vec<u16>,
    m: usize,
    n: usize,
    mp: usize,
    kp: usize,
    np: usize,
}

/// Round `A` (`m x k`) and `B` (`k x n`), row-major, to bf16 in the tiles' layouts.
pub fn pack(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Packed {
    assert!(a.len() >= m * k && b.len() >= k * n, "internal: matmul operands too short");
    let (mp, kp, np) = (round_up(m, 32), round_up(k.max(1), 32), round_up(n, 32));
    Packed {
        a: pack_a(a, m, k, k, mp, kp),
        b: pack_b(b, k, n, n, kp, np),
        m,
        n,
        mp,
        kp,
        np,
    }
}

/// `C = A B` (row-major, `A: m x k`, `B: k x n`, `C: m x n`) on the AMX units, inputs rounded to
/// bf16, sums in f32. Panics if AMX is not [`available`] (callers check first).
pub fn matmul(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
    matmul_packed(&pack(a, b, m, k, n))
}

/// [`matmul`] on packed operands. Column panels of 32 run in parallel on rayon's pool.
pub fn matmul_packed(p: &Packed) -> Vec<f32> {
    assert!(available(), "internal: AMX matmul called without AMX");
    let (mp, kp, np) = (p.mp, p.kp, p.np);
    // C padded to mp x np, computed in column panels of 32 (each task owns its columns).
    let mut cp = vec![0f32; mp * np];
    let cptr = super::SharedMut(cp.as_mut_ptr());
    (0..np / 32).into_par_iter().for_each(|jb| {
        let cptr = cptr;
        // SAFETY: AMX is available (asserted); every block reads inside the packed buffers and
        // writes only its own 32 x 32 block of `cp` (column panel jb is this task's alone).
        unsafe {
            let tiles = Tiles::configure();
            for ib in 0..mp / 32 {
                block(
                    &tiles,
                    p.a.as_ptr().add(ib * 32 * kp),
                    p.b.as_ptr().add(jb * (kp / 2) * 64),
                    cptr.0.add(ib * 32 * np + jb * 32),
                    kp,
                    np,
                    false,
                );
            }
        }
    });
    let (m, n) = (p.m, p.n);
    let mut c = vec![0f32; m * n];
    for i in 0..m {
        c[i * n..(i + 1) * n].copy_from_slice(&cp[i * np..i * np + n]);
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &[f32], b: &[f32], m: usize, k: usize, n: usize, round: bool) -> Vec<f64> {
        let r = |x: f32| if round { from_bf16(to_bf16(x)) as f64 } else { x as f64 };
        let mut c = vec![0f64; m * n];
        for i in 0..m {
            for kk in 0..k {
                let x = r(a[i * k + kk]);
                for j in 0..n {
                    c[i * n + j] += x * r(b[kk * n + j]);
                }
            }
        }
        c
    }

    #[test]
    fn bf16_rounding_is_to_nearest_even() {
        assert_eq!(to_bf16(1.0), 0x3F80);
        assert_eq!(from_bf16(to_bf16(-2.5)), -2.5);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to even (1.0).
        assert_eq!(to_bf16(1.0 + 2f32.powi(-8)), 0x3F80);
        // 1 + 3 * 2^-8 is halfway between 1 + 2^-7 and 1 + 2^-6: ties to even (1 + 2^-6).
        assert_eq!(from_bf16(to_bf16(1.0 + 3.0 * 2f32.powi(-8))), 1.0 + 2f32.powi(-6));
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
    }

    /// Against a naive loop on the same bf16-rounded inputs (in f64): only the f32 summation
    /// differs, within 1e-5 relative to the sum of |products|; against the f32 inputs within
    /// 1e-2 of it (bf16 keeps 8 bits of mantissa). Odd sizes exercise the padding.
    #[test]
    fn matmul_matches_naive_loops() {
        if !available() {
            eprintln!("no AMX-BF16 on this CPU: the AMX kernel is not run (its callers keep f32)");
            return;
        }
        let mut rng = crate::rng::Rng::new(7);
        for (m, k, n) in [(1, 1, 1), (12, 108, 200), (33, 65, 47), (64, 576, 96)] {
            let a: Vec<f32> = (0..m * k).map(|_| rng.range(-1.0, 1.0)).collect();
            let b: Vec<f32> = (0..k * n).map(|_| rng.range(-2.0, 2.0)).collect();
            let got = matmul(&a, &b, m, k, n);
            let exact = naive(&a, &b, m, k, n, true);
            let f32_ref = naive(&a, &b, m, k, n, false);
            let abs: Vec<f64> = {
                let aa: Vec<f32> = a.iter().map(|x| x.abs()).collect();
                let bb: Vec<f32> = b.iter().map(|x| x.abs()).collect();
                naive(&aa, &bb, m, k, n, false)
            };
            for i in 0..m * n {
                let scale = abs[i].max(1e-6);
                assert!(
                    (got[i] as f64 - exact[i]).abs() <= 1e-5 * scale,
                    "{m}x{k}x{n} [{i}]: {} vs {}",
                    got[i],
                    exact[i]
                );
                assert!(
                    (got[i] as f64 - f32_ref[i]).abs() <= 1e-2 * scale,
                    "{m}x{k}x{n} [{i}]: {} vs {}",
                    got[i],
                    f32_ref[i]
                );
            }
        }
    }
}
