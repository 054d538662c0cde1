//! The element-wise passes of the kernels at the CPU's vector width. The crate is compiled for
//! the baseline x86-64 (SSE2: 4 floats a vector), so that it runs on any x86-64 CPU; the loops of
//! the kernel application, the softmax over taps and its gradient, the skip join and its
//! gradient, and the convolution's ReLU run 8 floats a vector where the CPU has AVX2, through
//! [`avx2`]. Each pass does the same operations in the same order either way (no fused
//! multiply-add, no reordered sums), so both widths give the same bits (this module's test
//! compares them). `ops::bf16` dispatches its AVX-512 passes the same way, by hand.

/// Runs `f`, compiled with AVX2 enabled when this CPU has it (detected at run time; std caches
/// the answer), else as it is. `f` and what it calls must be `#[inline(always)]` for the wider
/// code to reach them: a function that is not inlined keeps its baseline code.
#[inline(always)]
pub(crate) fn avx2<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2")]
        unsafe fn wide<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        if std::arch::is_x86_feature_detected!("avx2") && !baseline_forced() {
            // SAFETY: this CPU has AVX2.
            return unsafe { wide(f) };
        }
    }
    f()
}

/// 0: not read yet; 1: the wide code where the CPU has it; 2: the baseline code only.
#[cfg(target_arch = "x86_64")]
static MODE: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(0);

/// `DECOMPDN_BASELINE_SIMD=1` in the environment (read once): every [`avx2`] pass runs its
/// baseline code, for timing the difference in one binary.
#[cfg(target_arch = "x86_64")]
fn baseline_forced() -> bool {
    use std::sync::atomic::Ordering::Relaxed;
    match MODE.load(Relaxed) {
        0 => {
            let forced = std::env::var_os("DECOMPDN_BASELINE_SIMD").is_some_and(|v| v == "1");
            // Only the first reader sets it, so a mode set meanwhile (`force_baseline`) stays.
            let _ = MODE.compare_exchange(0, if forced { 2 } else { 1 }, Relaxed, Relaxed);
            MODE.load(Relaxed) == 2
        }
        mode => mode == 2,
    }
}

/// For the tests that hold the two widths equal: the baseline code only (`true`) or the wide
/// code where the CPU has it. Both give the same bits, so other tests running meanwhile are
/// unaffected.
#[cfg(all(test, target_arch = "x86_64"))]
pub(crate) fn force_baseline(on: bool) {
    MODE.store(if on { 2 } else { 1 }, std::sync::atomic::Ordering::Relaxed);
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::super::conv::{self, ConvShape};
    use super::super::kpa::{self, KpaShape};
    use super::super::resample::{self, UpCatShape};
    use super::force_baseline;

    fn pseudo(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = crate::rng::Rng::new(seed);
        (0..n).map(|_| rng.f32() * 2.0 - 1.0).collect()
    }

    /// Every pass that runs through `avx2`, once on the baseline code and once on the wide code:
    /// the same bits. Rows of 37 and 19 pixels exercise the vector bodies and their tails; the
    /// softmax has logits far apart (exponents down to the clamp). Where the CPU has no AVX2 both
    /// runs take the baseline code, and the test says so.
    #[test]
    fn wide_passes_give_the_baseline_bits() {
        if !std::arch::is_x86_feature_detected!("avx2") {
            eprintln!("no AVX2 on this CPU: both runs take the baseline code");
        }
        let k = KpaShape {
            batch: 2,
            channels: 6,
            h: 10,
            w: 37,
            k: 7,
        };
        let (img, wt, g) = (pseudo(k.image_len(), 1), pseudo(k.weights_len(), 2), pseudo(k.image_len(), 3));
        let (taps, hw) = (k.k * k.k, k.h * k.w);
        let logits: Vec<f32> = wt.iter().map(|v| v * 60.0).collect();
        let tap_grad = pseudo(k.weights_len(), 10);
        let up = UpCatShape {
            batch: 2,
            coarse: 3,
            skip: 5,
            h: 5,
            w: 19,
        };
        let (coarse, skip) = (pseudo(2 * 3 * 5 * 19, 4), pseudo(2 * 5 * 10 * 38, 5));
        let up_grad = pseudo(up.output_len(), 6);
        let c = ConvShape {
            batch: 2,
            cin: 5,
            cout: 7,
            h: 9,
            w: 37,
            kernel: 3,
            stride: 1,
            pad: 1,
        };
        let (x, weight, bias) = (pseudo(c.input_len(), 7), pseudo(c.weight_len(), 8), pseudo(7, 9));
        let run = || {
            let (dc, ds) = resample::up2_cat_backward(&up_grad, &up);
            let soft = kpa::softmax_taps(&logits, k.batch, taps, hw);
            vec![
                ("kpa forward", kpa::forward(&img, &wt, &k)),
                ("splat forward", kpa::splat_forward(&img, &wt, &k)),
                ("splat image gradient", kpa::splat_backward_image(&wt, &g, &k)),
                ("softmax backward", kpa::softmax_taps_backward(&soft, &tap_grad, k.batch, taps, hw)),
                ("softmax", soft),
                ("up2_cat", resample::up2_cat(&coarse, &skip, &up)),
                ("up2_cat coarse gradient", dc),
                ("up2_cat skip gradient", ds),
                ("conv + relu", conv::forward(&x, &weight, Some(&bias), true, &c)),
            ]
        };
        force_baseline(true);
        let baseline = run();
        force_baseline(false);
        let wide = run();
        for ((name, a), (_, b)) in baseline.iter().zip(&wide) {
            assert_eq!(a.len(), b.len(), "{name}: lengths");
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                assert_eq!(x.to_bits(), y.to_bits(), "{name}[{i}]: baseline {x}, wide {y}");
            }
        }
    }
}
