//! The tile units' arithmetic in scalar Rust: what [`super::block_sum`] computes on the AMX
//! hardware, done element by element from the same packed memory. It reads `A` and `B` through
//! the same pointers, strides and offsets as `TILELOADD`, and sums as `TDPBF16PS` does (the two
//! products of a pair, exact in f32, added together, then onto the accumulator), so a kernel
//! that packs its operands wrongly computes the same wrong answer here as on the units. It
//! differs from the hardware only where that flushes denormal inputs and outputs to zero and in
//! the rounding of the pair's sum, far below the kernels' tested tolerances.
//!
//! Speed is not its purpose: about 1 GFLOP/s, against the units' 3 TFLOP/s.

use super::from_bf16;

/// `rows` (32, or 16 for [`super::block16`]) rows of `C` by 32 columns: [`super::block_sum`]'s
/// contract, for the rows it is given.
///
/// # Safety
/// As [`super::block_sum`] (no [`super::Tiles`] is needed).
#[inline(never)]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn block_sum(
    rows: usize,
    steps: usize,
    step: &dyn Fn(usize) -> (*const u16, *const u16),
    (sa, a_half): (usize, usize),
    sb: usize,
    (c, ldc): (*mut f32, usize),
    init: Option<(*const f32, usize)>,
) {
    debug_assert!(rows == 16 || rows == 32);
    let mut acc = [[0f32; 32]; 32];
    if let Some((c0, ld0)) = init {
        for (m, row) in acc.iter_mut().enumerate().take(rows) {
            for (n, v) in row.iter_mut().enumerate() {
                *v = *c0.add(m * ld0 + n);
            }
        }
    }
    // Strides in bytes, as the tile loads take them; the operands are bf16 (2 bytes).
    let (a_row, b_row) = (sa / 2, sb / 2);
    for s in 0..steps {
        let (a, b) = step(s);
        for (m, row) in acc.iter_mut().enumerate().take(rows) {
            let a_m = if m < 16 {
                a.add(m * a_row)
            } else {
                a.add(a_half + (m - 16) * a_row)
            };
            // Tile row r of B holds the pairs (k = 2r, 2r + 1) for the 32 columns: column n at
            // elements 2n and 2n + 1 (the second tile, columns 16-31, starts 32 elements on).
            for r in 0..16 {
                let (a0, a1) = (from_bf16(*a_m.add(2 * r)), from_bf16(*a_m.add(2 * r + 1)));
                let b_r = b.add(r * b_row);
                for (n, v) in row.iter_mut().enumerate() {
                    let (b0, b1) = (from_bf16(*b_r.add(2 * n)), from_bf16(*b_r.add(2 * n + 1)));
                    *v += a0 * b0 + a1 * b1;
                }
            }
        }
    }
    for (m, row) in acc.iter().enumerate().take(rows) {
        std::ptr::copy_nonoverlapping(row.as_ptr(), c.add(m * ldc), 32);
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::super::{pair, to_bf16};
    use super::*;

    /// Operands for two steps of a 32 x 32 block in the layouts [`block_sum`] reads, with
    /// padded strides (A rows 40 elements apart, its second half 1000 elements on; B rows 48
    /// pairs, 96 elements, apart), from random `a: 32 x 64` and `b: 64 x 32` (bf16 values).
    pub(in super::super) fn operands() -> (Vec<f32>, Vec<f32>, Vec<u16>, Vec<u16>) {
        let mut rng = crate::rng::Rng::new(5);
        let mut value = || from_bf16(to_bf16(rng.range(-1.0, 1.0)));
        let a: Vec<f32> = (0..32 * 64).map(|_| value()).collect();
        let b: Vec<f32> = (0..64 * 32).map(|_| value()).collect();
        // A_s: rows m < 16 at m * 40, rows m >= 16 at 1000 + (m - 16) * 40 (32 elements each),
        // step s at s * 2000.
        let mut pa = vec![0u16; 2 * 2000];
        for m in 0..32 {
            let base = if m < 16 { m * 40 } else { 1000 + (m - 16) * 40 };
            for k in 0..64 {
                pa[(k / 32) * 2000 + base + k % 32] = to_bf16(a[m * 64 + k]);
            }
        }
        // B_s: 16 rows of 32 pairs, rows 48 u32 (96 elements) apart, step s 1600 elements on.
        let mut pb = vec![0u16; 2 * 1600];
        for s in 0..2 {
            for r in 0..16 {
                for n in 0..32 {
                    let (k0, k1) = (s * 32 + 2 * r, s * 32 + 2 * r + 1);
                    let p = pair(b[k0 * 32 + n], b[k1 * 32 + n]);
                    let at = s * 1600 + r * 96 + 2 * n;
                    pb[at] = p as u16;
                    pb[at + 1] = (p >> 16) as u16;
                }
            }
        }
        (a, b, pa, pb)
    }

    /// The emulation against a naive product of the same bf16 values, from zero and from an
    /// initial block, for 32 and 16 rows, with strides that are not the rows' lengths.
    #[test]
    fn block_sum_is_the_matrix_product() {
        let (a, b, pa, pb) = operands();
        let step = |s: usize| -> (*const u16, *const u16) {
            // SAFETY: both offsets lie inside the buffers built by `operands`.
            unsafe { (pa.as_ptr().add(s * 2000), pb.as_ptr().add(s * 1600)) }
        };
        let c0: Vec<f32> = (0..32 * 33).map(|i| (i % 7) as f32 - 3.0).collect();
        for rows in [32, 16] {
            for init in [false, true] {
                let mut c = vec![f32::NAN; 32 * 33];
                let init_block = init.then_some((c0.as_ptr(), 33));
                // SAFETY: `step` stays inside `pa`/`pb`; `c` and `c0` hold 32 rows of 33 floats.
                unsafe { block_sum(rows, 2, &step, (80, 1000), 192, (c.as_mut_ptr(), 33), init_block) };
                for m in 0..rows {
                    for n in 0..32 {
                        let want: f64 = (0..64).map(|k| a[m * 64 + k] as f64 * b[k * 32 + n] as f64).sum::<f64>()
                            + if init { c0[m * 33 + n] as f64 } else { 0.0 };
                        let got = c[m * 33 + n] as f64;
                        assert!(
                            (got - want).abs() <= 1e-5 * (1.0 + want.abs()),
                            "rows {rows} init {init} [{m},{n}]: {got} vs {want}"
                        );
                    }
                    assert!(c[m * 33 + 32].is_nan(), "wrote past the block's 32 columns");
                }
                assert!(c[rows * 33..].iter().all(|v| v.is_nan()), "wrote past the block's {rows} rows");
            }
        }
    }

    /// Where the CPU has the units: the emulation equals the hardware's `TDPBF16PS` on the same
    /// operands, within the f32 rounding of a 64-term sum.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn block_sum_matches_the_hardware() {
        if !super::super::hardware() {
            eprintln!("no AMX-BF16 here: the emulation is checked against naive loops only");
            return;
        }
        let (_, _, pa, pb) = operands();
        let step = |s: usize| -> (*const u16, *const u16) {
            // SAFETY: as in `block_sum_is_the_matrix_product`.
            unsafe { (pa.as_ptr().add(s * 2000), pb.as_ptr().add(s * 1600)) }
        };
        let (mut emulated, mut hardware) = (vec![0f32; 32 * 32], vec![0f32; 32 * 32]);
        // SAFETY: the units exist (checked) and are configured for this thread around the call.
        unsafe {
            block_sum(32, 2, &step, (80, 1000), 192, (emulated.as_mut_ptr(), 32), None);
            super::super::amx::configure();
            super::super::amx::block_sum(2, step, (80, 1000), 192, (hardware.as_mut_ptr(), 32), None);
            super::super::amx::release();
        }
        for (i, (e, h)) in emulated.iter().zip(&hardware).enumerate() {
            assert!((e - h).abs() <= 1e-5 * (1.0 + h.abs()), "[{i}]: emulated {e}, hardware {h}");
        }
    }
}
