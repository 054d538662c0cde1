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
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    ((b + 0x7FFF + ((b >> 16) & 1)) >> 16) as u16
}

/// bf16 to f32 (exact).
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// Whether this CPU has AMX-BF16 and the OS lets this process use the tiles (asked once).
pub fn available() -> bool {
    static OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OK.get_or_init(detect)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> bool {
    use std::arch::x86_64::{__cpuid, __cpuid_count};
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

fn round_up(x: usize, m: usize) -> usize {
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

/// One 32 x 32 block of `C` (row-major, leading dimension `ldc` floats) at `c`, from the packed
/// `A` rows at `a` (leading dimension `kp` bf16) and the packed `B` panel at `b` (rows of 64
/// bf16), over `kp` (a multiple of 32).
///
/// # Safety
/// The tiles must be configured by `tile_config` on this thread ([`matmul`] does it), and the
/// pointers must cover 32 rows of `A`, the `kp / 2` rows of the `B` panel and 32 rows of 32
/// floats of `C`.
unsafe fn block(a: *const u16, b: *const u16, c: *mut f32, kp: usize, ldc: usize) {
    use std::arch::asm;
    let (sa, sb, sc) = (kp * 2, 128usize, ldc * 4); // strides in bytes
    asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3");
    let mut k = 0;
    while k < kp {
        let a0 = a.add(k);
        let a1 = a.add(16 * kp + k);
        let b0 = b.add((k / 2) * 64);
        let b1 = b0.add(32); // 16 columns further: 16 pairs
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
            a1 = in(reg) a1,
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
        "tilestored [{c10} + {sc}*1], tmm2",
        "tilestored [{c11} + {sc}*1], tmm3",
        c00 = in(reg) c,
        c01 = in(reg) c.add(16),
        c10 = in(reg) c.add(16 * ldc),
        c11 = in(reg) c.add(16 * ldc + 16),
        sc = in(reg) sc,
        options(nostack),
    );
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
        let cfg = tile_config();
        let cptr = cptr;
        // SAFETY: the tiles are configured on this thread before use and released after; every
        // block reads inside the packed buffers and writes only its own 32 x 32 block of `cp`
        // (column panel jb is this task's alone).
        unsafe {
            std::arch::asm!("ldtilecfg [{0}]", in(reg) cfg.as_ptr(), options(nostack, readonly));
            for ib in 0..mp / 32 {
                block(
                    p.a.as_ptr().add(ib * 32 * kp),
                    p.b.as_ptr().add(jb * (kp / 2) * 64),
                    cptr.0.add(ib * 32 * np + jb * 32),
                    kp,
                    np,
                );
            }
            std::arch::asm!("tilerelease", options(nostack));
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
