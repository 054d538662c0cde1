//! The bf16 convolution passes (src/ops/bf16) against the f32 ones (src/ops/conv) on the
//! paper-width U-Net's shapes, on plain slices: forward, input gradient, weight gradient, in
//! GFLOP/s (2 x Cout x Cin x k x k per output pixel each). Medians of 7 after a warm-up.
//! `cargo run --release --example bf16_conv`; a benchmark, not a test (timings vary with load).

#[path = "shared/timing.rs"]
mod timing;
use timing::median_of_7 as time;

fn main() {
    decompdn::keep_freed_memory();
    #[cfg(target_arch = "x86_64")]
    {
        use decompdn::ops::{bf16, conv, conv::ConvShape};
        let Some(unit) = decompdn::ops::tiles::unit().filter(|u| u.is_hardware()) else {
            println!("no AMX-BF16 or AVX512-BF16 on this CPU (or the emulation is asked for): nothing to measure");
            return;
        };
        println!("bf16 products on {}", unit.describe());
        println!(
            "{:<44} {:>22} {:>22} {:>22}",
            "shape (B x Cin -> Cout, px, k)", "forward f32 / bf16", "input grad f32 / bf16", "weight grad f32 / bf16"
        );
        // (label, batch, cin, cout, input px, kernel); kernel 2 is the U-Nets' 2x2 stride-2
        // down-sampling, every other kernel stride 1 with "same" padding.
        for (label, batch, cin, cout, px, kernel) in [
            ("paper level 0", 4, 64, 64, 128, 3),
            ("paper level 1", 4, 128, 128, 64, 3),
            ("paper level 2", 4, 256, 256, 32, 3),
            ("paper decoder 192 -> 64", 4, 192, 64, 128, 3),
            ("paper lift 10 -> 64", 4, 10, 64, 128, 3),
            ("paper head 1x1 64 -> 25", 4, 64, 25, 128, 1),
            ("paper head 1x1 64 -> 1", 4, 64, 1, 128, 1),
            ("S-LD head 1x1 64 -> 4", 8, 64, 4, 128, 1),
            ("S-LD per-sample 1x1 64 -> 64", 8, 64, 64, 128, 1),
            ("paper down 64 -> 128", 4, 64, 128, 128, 2),
            ("cpu level 0", 8, 12, 12, 32, 3),
            ("cpu level 2", 8, 48, 48, 8, 3),
            ("cpu decoder 72 -> 24", 8, 72, 24, 16, 3),
            ("cpu down 24 -> 48", 8, 24, 48, 16, 2),
            ("cpu head 1x1 48 -> 25", 8, 48, 25, 8, 1),
            ("cpu inference level 0", 1, 12, 12, 256, 3),
            ("cpu inference level 2", 1, 48, 48, 64, 3),
            ("cpu inference decoder 72 -> 24", 1, 72, 24, 128, 3),
            ("cpu inference down 24 -> 48", 1, 24, 48, 128, 2),
            ("cpu inference head 1x1 48 -> 25", 1, 48, 25, 64, 1),
        ] {
            let (stride, pad) = if kernel == 2 { (2, 0) } else { (1, kernel / 2) };
            let s = ConvShape {
                batch,
                cin,
                cout,
                h: px,
                w: px,
                kernel,
                stride,
                pad,
            };
            let mut rng = decompdn::rng::Rng::new(1);
            let mut v = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.range(-1.0, 1.0)).collect() };
            let (x, w, b, dy) = (v(s.input_len()), v(s.weight_len()), v(cout), v(s.output_len()));
            let gflop = 2.0 * (s.output_len() * s.patch_len()) as f64 / 1e9;
            let rate = |t: f64| gflop / t;
            let f = [
                time(&mut || drop(std::hint::black_box(conv::forward(&x, &w, Some(&b), true, &s)))),
                time(&mut || drop(std::hint::black_box(bf16::forward(&x, &w, Some(&b), true, &s)))),
                time(&mut || drop(std::hint::black_box(conv::backward_input(&dy, &w, &s)))),
                time(&mut || drop(std::hint::black_box(bf16::backward_input(&dy, &w, &s)))),
                time(&mut || drop(std::hint::black_box(conv::backward_weight(&x, &dy, &s)))),
                time(&mut || drop(std::hint::black_box(bf16::backward_weight(&x, &dy, &s)))),
            ];
            println!(
                "{:<44} {:>10.0} / {:>9.0} {:>10.0} / {:>9.0} {:>10.0} / {:>9.0}   GFLOP/s",
                format!("{label} ({batch}x{cin}->{cout}, {px}, {kernel})"),
                rate(f[0]),
                rate(f[1]),
                rate(f[2]),
                rate(f[3]),
                rate(f[4]),
                rate(f[5])
            );
        }
    }
}
