//! Register-only throughput of one core's AVX-512 units: `VDPBF16PS` (AVX512-BF16, 2 bf16
//! products per lane) against `VFMADD` f32, eight independent accumulators each, no loads. It
//! decides whether an AVX512-BF16 path can beat the f32 kernels on a CPU without AMX (on this
//! Xeon it cannot: docs/benchmarks.md). `cargo run --release --example bf16_peak`.

#[cfg(target_arch = "x86_64")]
mod peak {
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx512bf16,avx512f")]
    pub unsafe fn dpbf16(n: usize) -> f32 {
        let mut acc = [_mm512_setzero_ps(); 8];
        let a: __m512bh = std::mem::transmute(_mm512_set1_epi32(0x3F80_3F80));
        let b: __m512bh = std::mem::transmute(_mm512_set1_epi32(0x3C00_3C00));
        for _ in 0..n {
            for v in acc.iter_mut() {
                *v = _mm512_dpbf16_ps(*v, a, b);
            }
        }
        acc.iter().map(|&v| _mm512_reduce_add_ps(v)).sum()
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn fma(n: usize) -> f32 {
        let mut acc = [_mm512_setzero_ps(); 8];
        let (a, b) = (_mm512_set1_ps(1.0), _mm512_set1_ps(1e-7));
        for _ in 0..n {
            for v in acc.iter_mut() {
                *v = _mm512_fmadd_ps(a, b, *v);
            }
        }
        acc.iter().map(|&v| _mm512_reduce_add_ps(v)).sum()
    }
}

fn main() {
    #[cfg(target_arch = "x86_64")]
    {
        if !is_x86_feature_detected!("avx512f") {
            println!("no AVX-512 on this CPU: nothing to measure");
            return;
        }
        let n = 50_000_000;
        let gflops = |flop_per_iter: usize, f: &dyn Fn() -> f32| {
            let t = std::time::Instant::now();
            std::hint::black_box(f());
            (n * flop_per_iter) as f64 / t.elapsed().as_secs_f64() / 1e9
        };
        for round in 1..=3 {
            // SAFETY: each runs only where its features were detected.
            let f32_rate = gflops(8 * 16 * 2, &|| unsafe { peak::fma(n) });
            let bf16_rate = is_x86_feature_detected!("avx512bf16").then(|| gflops(8 * 16 * 4, &|| unsafe { peak::dpbf16(n) }));
            match bf16_rate {
                Some(b) => println!("round {round}: VDPBF16PS {b:.0} GFLOP/s, f32 VFMADD {f32_rate:.0} GFLOP/s (one core)"),
                None => println!("round {round}: no AVX512-BF16; f32 VFMADD {f32_rate:.0} GFLOP/s (one core)"),
            }
        }
    }
}
