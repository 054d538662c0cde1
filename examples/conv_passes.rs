//! The three passes of the project's convolution (`decompdn::ops::conv`: forward, input
//! gradient, weight gradient) timed one by one at the shapes of a paper-width KPAL-C training
//! step (batch 1, 128 px). `scripts/torch_twin.py conv-passes` times PyTorch's at the same shapes.
//!
//! `--cpu`: the shapes of a cpu-width (12/24/48) Ours-C4 training step instead (batch 8, 32 px
//! patches: configs/cpu-long/ours-c4.toml).
//!
//! `cargo run --release --example conv_passes [--cpu] [N]` (N: only the N-th shape, for a profiler)
use decompdn::ops::conv::{self, ConvShape};
use std::time::Instant;

/// Median seconds of `f`: one warm-up run, then at least 5 timed runs and more until 1 s is timed.
fn time(mut f: impl FnMut()) -> f64 {
    f();
    let mut t = Vec::new();
    while t.len() < 5 || (t.len() < 200 && t.iter().sum::<f64>() < 1.0) {
        let s = Instant::now();
        f();
        t.push(s.elapsed().as_secs_f64());
    }
    t.sort_by(|a, b| a.partial_cmp(b).unwrap());
    t[t.len() / 2]
}

/// (batch, cin, cout, px, kernel, stride) of every convolution kind in a paper-width KPAL-C step.
pub const SHAPES: [(usize, usize, usize, usize, usize, usize); 10] = [
    (1, 10, 64, 128, 3, 1),
    (1, 64, 64, 128, 3, 1),
    (1, 67, 64, 128, 3, 1),
    (1, 64, 128, 128, 2, 2),
    (1, 128, 128, 64, 3, 1),
    (1, 128, 256, 64, 2, 2),
    (1, 256, 256, 32, 3, 1),
    (1, 384, 128, 64, 3, 1),
    (1, 192, 64, 128, 3, 1),
    (1, 64, 25, 128, 1, 1),
];

/// The same for a cpu-width step: the U-Net's layers at 12/24/48 channels (the feature encoder,
/// the decomposition modules and KPAL all have them), the encoder's lift from 10 channels and
/// the kernel head's 1x1.
pub const CPU_SHAPES: [(usize, usize, usize, usize, usize, usize); 11] = [
    (8, 10, 12, 32, 3, 1),
    (8, 12, 12, 32, 3, 1),
    (8, 12, 24, 32, 2, 2),
    (8, 24, 24, 16, 3, 1),
    (8, 24, 48, 16, 2, 2),
    (8, 48, 48, 8, 3, 1),
    (8, 72, 24, 16, 3, 1),
    (8, 36, 12, 32, 3, 1),
    (8, 12, 25, 32, 1, 1),
    (8, 24, 25, 16, 1, 1),
    (8, 48, 25, 8, 1, 1),
];

fn main() {
    decompdn::keep_freed_memory();
    // From a thread of rayon's pool, as the commands run (`decompdn::pool::run_on_pool`).
    decompdn::pool::run_on_pool(passes);
}

fn passes() {
    // `conv_passes N`: only shape N of SHAPES (for a profiler).
    let args: Vec<String> = std::env::args().skip(1).collect();
    let shapes: &[_] = if args.iter().any(|a| a == "--cpu") { &CPU_SHAPES } else { &SHAPES };
    let only: Option<usize> = args.iter().find_map(|v| v.parse().ok());
    println!(
        "{:<28} {:>9} {:>9} {:>9}",
        "B x Cin -> Cout x px, k/s", "forward", "d input", "d weight"
    );
    let mut total = [0.0; 3];
    for (i, &(batch, cin, cout, px, kernel, stride)) in shapes.iter().enumerate() {
        if only.is_some_and(|n| n != i) {
            continue;
        }
        let pad = if stride == 1 { kernel / 2 } else { 0 };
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
        let x: Vec<f32> = (0..s.input_len()).map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5).collect();
        let wt: Vec<f32> = (0..s.weight_len()).map(|i| ((i * 104729) % 1000) as f32 / 1000.0 - 0.5).collect();
        let bias = vec![0.1f32; cout];
        let dy: Vec<f32> = (0..s.output_len()).map(|i| ((i * 31) % 1000) as f32 / 1000.0 - 0.5).collect();
        let t = [
            time(|| {
                std::hint::black_box(conv::forward(&x, &wt, Some(&bias), true, &s));
            }),
            time(|| {
                std::hint::black_box(conv::backward_input(&dy, &wt, &s));
            }),
            time(|| {
                std::hint::black_box(conv::backward_weight(&x, &dy, &s));
            }),
        ];
        for (a, b) in total.iter_mut().zip(t) {
            *a += b;
        }
        println!(
            "{:<28} {:>8.2}ms {:>8.2}ms {:>8.2}ms",
            format!("{batch} x {cin} -> {cout} x {px}, {kernel}/{stride}"),
            t[0] * 1e3,
            t[1] * 1e3,
            t[2] * 1e3
        );
    }
    println!(
        "{:<28} {:>8.2}ms {:>8.2}ms {:>8.2}ms",
        "sum",
        total[0] * 1e3,
        total[1] * 1e3,
        total[2] * 1e3
    );
}
