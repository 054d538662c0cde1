//! `C = A B` on the bf16 block products ([`super::block`]): `A: M x K` and `B: K x N` in f32, rounded
//! to bf16 when packed, products summed in f32. `A` is packed into rows of `K` padded to 32,
//! `B` into VNNI pairs, one contiguous panel per 32 columns; M and N are padded to multiples of
//! 32. A building block and a benchmark (`examples/bf16_gemm`); the convolutions pack their own
//! layouts (`super::super::bf16`).

use super::{block, round_up, to_bf16, Tiles};
use rayon::prelude::*;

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

/// `C = A B` (row-major, `A: m x k`, `B: k x n`, `C: m x n`) on the bf16 unit, inputs rounded to
/// bf16, sums in f32. Panics if the tiles are not [`super::available`] (callers check first).
pub fn matmul(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
    matmul_packed(&pack(a, b, m, k, n))
}

/// [`matmul`] on packed operands. Column panels of 32 run in parallel on rayon's pool.
pub fn matmul_packed(p: &Packed) -> Vec<f32> {
    assert!(super::available(), "internal: bf16 matmul called without a bf16 unit");
    let (mp, kp, np) = (p.mp, p.kp, p.np);
    // C padded to mp x np, computed in column panels of 32 (each task owns its columns).
    let mut cp = vec![0f32; mp * np];
    let cptr = crate::ops::SharedMut(cp.as_mut_ptr());
    (0..np / 32).into_par_iter().for_each(|jb| {
        let cptr = cptr;
        // SAFETY: the tiles are available (asserted); every block reads inside the packed buffers and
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
    use crate::ops::tiles::from_bf16;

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

    /// Against a naive loop on the same bf16-rounded inputs (in f64): only the f32 summation
    /// differs, within 1e-5 relative to the sum of |products|; against the f32 inputs within
    /// 1e-2 of it (bf16 keeps 8 bits of mantissa). Odd sizes exercise the padding.
    #[test]
    fn matmul_matches_naive_loops() {
        if !super::super::available() {
            eprintln!("DECOMPDN_NO_BF16 is set: the bf16 matmul is not run");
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
