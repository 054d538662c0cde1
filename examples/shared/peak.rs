//! Register-only throughput of the CPU's vector units, measured (`#[path]`-included by the
//! benchmarks: not an example of its own): independent accumulators, no loads, so that the
//! figure is the units' rate and not a formula's (an Intel Xeon has two 512-bit FMA units per
//! core, an AMD Zen 4 the width of one, at clocks that /proc/cpuinfo does not report). Sixteen
//! accumulators for `VDPBF16PS` (on the Zen 5 EPYC eight reached two thirds of sixteen's rate,
//! 383 against 575 GFLOP/s a core, and 24 no more than sixteen), eight for the FMA (its peak on
//! the CPUs measured: sixteen gave the same 288 GFLOP/s on the Zen 5). Until 2026-12-23 the
//! `VDPBF16PS` loop ran eight too, as in the earlier figures of docs/benchmarks.md.
// Each benchmark that includes this file uses part of it.
#![allow(dead_code)]

/// Independent `VDPBF16PS` accumulators of [`bf16_one_core`]'s loop.
const DPBF16_ACCUMULATORS: usize = 16;

#[cfg(target_arch = "x86_64")]
mod loops {
    use super::DPBF16_ACCUMULATORS;
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx512f")]
    pub unsafe fn fma512(n: usize) -> f32 {
        let mut acc = [_mm512_setzero_ps(); 8];
        let (a, b) = (_mm512_set1_ps(1.0), _mm512_set1_ps(1e-7));
        for _ in 0..n {
            for v in acc.iter_mut() {
                *v = _mm512_fmadd_ps(a, b, *v);
            }
        }
        acc.iter().map(|&v| _mm512_reduce_add_ps(v)).sum()
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn fma256(n: usize) -> f32 {
        let mut acc = [_mm256_setzero_ps(); 8];
        let (a, b) = (_mm256_set1_ps(1.0), _mm256_set1_ps(1e-7));
        for _ in 0..n {
            for v in acc.iter_mut() {
                *v = _mm256_fmadd_ps(a, b, *v);
            }
        }
        let mut lanes = [0f32; 8];
        acc.iter()
            .map(|&v| {
                _mm256_storeu_ps(lanes.as_mut_ptr(), v);
                lanes.iter().sum::<f32>()
            })
            .sum()
    }

    #[target_feature(enable = "avx512bf16,avx512f")]
    pub unsafe fn dpbf16(n: usize) -> f32 {
        let mut acc = [_mm512_setzero_ps(); DPBF16_ACCUMULATORS];
        let a: __m512bh = std::mem::transmute(_mm512_set1_epi32(0x3F80_3F80));
        let b: __m512bh = std::mem::transmute(_mm512_set1_epi32(0x3C00_3C00));
        for _ in 0..n {
            for v in acc.iter_mut() {
                *v = _mm512_dpbf16_ps(*v, a, b);
            }
        }
        acc.iter().map(|&v| _mm512_reduce_add_ps(v)).sum()
    }
}

/// GFLOP/s of `n` iterations of `f`, each `flop` floating-point operations.
fn rate(n: usize, flop: usize, f: impl Fn(usize) -> f32) -> f64 {
    let t = std::time::Instant::now();
    std::hint::black_box(f(n));
    (n * flop) as f64 / t.elapsed().as_secs_f64() / 1e9
}

/// One core's f32 FMA rate in GFLOP/s with the widest FMA it has (AVX-512, else AVX2), and the
/// width's name; `None` without either.
pub fn fp32_one_core(n: usize) -> Option<(f64, &'static str)> {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F was just detected.
            return Some((rate(n, 8 * 16 * 2, |n| unsafe { loops::fma512(n) }), "AVX-512"));
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            // SAFETY: AVX2 and FMA were just detected.
            return Some((rate(n, 8 * 8 * 2, |n| unsafe { loops::fma256(n) }), "AVX2"));
        }
    }
    let _ = n;
    None
}

/// One core's `VDPBF16PS` rate in GFLOP/s (4 per lane: two products, two sums); `None` without
/// AVX512-BF16.
pub fn bf16_one_core(n: usize) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bf16") {
        // SAFETY: both features were just detected.
        return Some(rate(n, DPBF16_ACCUMULATORS * 16 * 4, |n| unsafe { loops::dpbf16(n) }));
    }
    let _ = n;
    None
}

/// The f32 FMA peak of every thread of rayon's pool running the loop at once, in GFLOP/s (the
/// sum of their rates; the best of three tries of about 0.1 s, as a busy neighbour on a VM only
/// ever slows a try down), or `None` where [`fp32_one_core`] has no loop for this CPU.
pub fn fp32_all_cores() -> Option<f64> {
    (0..3)
        .map(|_| {
            rayon::broadcast(|_| fp32_one_core(40_000_000).map(|(r, _)| r))
                .into_iter()
                .sum::<Option<f64>>()
        })
        .try_fold(0f64, |best, r| r.map(|r| best.max(r)))
}
