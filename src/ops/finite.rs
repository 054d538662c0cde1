//! Whether a slice of floats is all finite: the check a training step makes on every gradient
//! before Adam takes it (`train::step`), on the gradients' data in place.
//!
//! Burn's form of the check, `g.abs().sum()` per parameter, is two single-threaded passes, an
//! output tensor and a reduction for each of the hundred-odd parameters: 0.3 ms of a 14 ms cpu
//! Ours-C4 step, all on one core (docs/benchmarks.md). Here it is one pass of integer maxima over
//! the values' exponent bits, which the compiler vectorises, reading the data where it lies. (It
//! checks the values: a gradient of finite values whose absolute sum would overflow, near
//! `f32::MAX`, passes here and failed Burn's form.)

/// The bits of an f32's exponent: all set exactly for infinities and NaNs.
const EXPONENT: u32 = 0x7f80_0000;

/// Floats per block between the early exits (so a NaN in the first block of a large gradient
/// is found without reading the rest, and the loop inside a block has no branch).
const BLOCK: usize = 1024;

/// Whether no value of `x` is a NaN or an infinity.
pub fn all_finite(x: &[f32]) -> bool {
    super::wide::avx2(
        #[inline(always)]
        || {
            x.chunks(BLOCK).all(|block| {
                // A value is non-finite when its exponent bits are all set; `max` of the masked
                // exponents reaches EXPONENT only then.
                block.iter().fold(0u32, |m, v| m.max(v.to_bits() & EXPONENT)) != EXPONENT
            })
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_every_non_finite_value_at_any_place() {
        let specials = [f32::NAN, -f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::from_bits(0x7fc0_0001)];
        for len in [0, 1, 7, 16, BLOCK - 1, BLOCK, BLOCK + 1, 3 * BLOCK + 5] {
            // Large, small, subnormal and signed finite values all pass.
            let x: Vec<f32> = (0..len)
                .map(|i| match i % 4 {
                    0 => f32::MAX,
                    1 => -f32::MIN_POSITIVE / 8.0,
                    2 => -0.0,
                    _ => i as f32 * 1e-3,
                })
                .collect();
            assert!(all_finite(&x), "len {len}");
            for at in [0, len / 2, len.saturating_sub(1)] {
                for &s in &specials {
                    if len == 0 {
                        continue;
                    }
                    let mut y = x.clone();
                    y[at] = s;
                    assert_eq!(all_finite(&y), y.iter().all(|v| v.is_finite()), "len {len}, {s} at {at}");
                    assert!(!all_finite(&y), "len {len}, {s} at {at}");
                }
            }
        }
    }
}
