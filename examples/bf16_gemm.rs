//! The bf16 block-product matmul (src/ops/tiles/matmul.rs, on the AMX tile units or AVX512-BF16,
//! whichever `tiles::unit` picks) against the f32 gemm the convolution uses, on the im2col
//! shapes of a 3x3 convolution (M = output channels, K = input channels x 9, N = pixels).
//! `cargo run --release --example bf16_gemm`; a benchmark, not a test (timings vary with load).

#[path = "shared/timing.rs"]
mod timing;

fn main() {
    #[cfg(target_arch = "x86_64")]
    {
        use decompdn::ops::tiles;
        let Some(unit) = tiles::unit().filter(|u| u.is_hardware()) else {
            println!("no AMX-BF16 or AVX512-BF16 on this CPU (or the emulation is asked for): nothing to measure");
            return;
        };
        println!("bf16 products on {}", unit.describe());
        let threads = rayon::current_num_threads();
        for (label, m, k, n) in [
            ("paper width 64, 128x128", 64, 576, 16384),
            ("paper width 256 (bottleneck), 32x32", 256, 2304, 1024),
            ("cpu width 12, 128x128", 12, 108, 16384),
        ] {
            let mut rng = decompdn::rng::Rng::new(1);
            let a: Vec<f32> = (0..m * k).map(|_| rng.range(-1.0, 1.0)).collect();
            let b: Vec<f32> = (0..k * n).map(|_| rng.range(-1.0, 1.0)).collect();
            let flops = 2.0 * (m * k * n) as f64;
            let time = timing::median_of_7;
            let t_amx = time(&mut || {
                std::hint::black_box(tiles::matmul(&a, &b, m, k, n));
            });
            let packed = tiles::pack(&a, &b, m, k, n);
            let t_pack = time(&mut || {
                std::hint::black_box(tiles::pack(&a, &b, m, k, n));
            });
            let t_tiles = time(&mut || {
                std::hint::black_box(tiles::matmul_packed(&packed));
            });
            // The f32 gemm as the convolution calls it: single-threaded calls, one per column
            // chunk, in parallel on rayon's pool.
            let mut c = vec![0f32; m * n];
            let chunk = n.div_ceil(threads);
            let t_f32 = time(&mut || {
                use rayon::prelude::*;
                let cp = c.as_mut_ptr() as usize;
                (0..threads).into_par_iter().for_each(|t| {
                    let (j0, j1) = (t * chunk, ((t + 1) * chunk).min(n));
                    if j0 >= j1 {
                        return;
                    }
                    // SAFETY: each task writes its own columns j0..j1 of C; A and B are read only.
                    unsafe {
                        gemm::gemm(
                            m,
                            j1 - j0,
                            k,
                            (cp as *mut f32).add(j0),
                            1,
                            n as isize,
                            false,
                            a.as_ptr(),
                            1,
                            k as isize,
                            b.as_ptr().add(j0),
                            1,
                            n as isize,
                            0.0,
                            1.0,
                            false,
                            false,
                            false,
                            gemm::Parallelism::None,
                        );
                    }
                });
                std::hint::black_box(&c);
            });
            println!(
                "{label} (M {m}, K {k}, N {n}): bf16 {:.2} ms ({:.0} GFLOP/s; packing {:.2} ms, tiles {:.2} ms = {:.0} GFLOP/s), f32 gemm {:.2} ms ({:.0} GFLOP/s): {:.1}x",
                t_amx * 1e3, flops / t_amx / 1e9, t_pack * 1e3, t_tiles * 1e3, flops / t_tiles / 1e9, t_f32 * 1e3, flops / t_f32 / 1e9, t_f32 / t_amx
            );
        }
    }
}
