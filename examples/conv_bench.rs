//! One convolution at the shapes the networks use, on burn-flex: Burn's own `Conv2d::forward`
//! (flex's convolution; Burn's default backward) against the project's kernels
//! (`decompdn::ops`, im2col tiles + gemm, reached through `ConvForward::forward_fast`).
//! Forward alone and forward + backward; GFLOP/s count 2*Cout*Cin*k*k per output pixel (3x that
//! for forward + backward). Prints the agreement of the two outputs too.
//!
//! `cargo run --release --example conv_bench`
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::PaddingConfig2d;
use burn::prelude::*;
use decompdn::ops::ConvForward;
use std::time::Instant;

/// Median seconds of `f`: one warm-up run, then at least 3 timed runs and more until 2 s are timed.
fn time(mut f: impl FnMut()) -> f64 {
    f();
    let mut t = Vec::new();
    while t.len() < 3 || (t.len() < 50 && t.iter().sum::<f64>() < 2.0) {
        let s = Instant::now();
        f();
        t.push(s.elapsed().as_secs_f64());
    }
    t.sort_by(|a, b| a.partial_cmp(b).unwrap());
    t[t.len() / 2]
}

fn conv(cin: usize, cout: usize, k: usize, stride: usize, dev: &Device) -> Conv2d {
    let pad = if stride == 1 { k / 2 } else { 0 };
    Conv2dConfig::new([cin, cout], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
        .init(dev)
}

fn main() {
    decompdn::keep_freed_memory();
    // From a thread of rayon's pool, as the commands run (`decompdn::pool::run_on_pool`).
    decompdn::pool::run_on_pool(passes);
}

fn passes() {
    let cases: [(&str, usize, usize, usize, usize, usize, usize); 10] = [
        ("cpu level 0", 8, 12, 12, 32, 3, 1),
        ("cpu level 1", 8, 24, 24, 16, 3, 1),
        ("cpu level 2", 8, 48, 48, 8, 3, 1),
        ("cpu inference", 1, 12, 12, 256, 3, 1),
        ("paper level 0", 4, 64, 64, 128, 3, 1),
        ("paper level 1", 4, 128, 128, 64, 3, 1),
        ("paper level 2", 4, 256, 256, 32, 3, 1),
        ("paper lift 10->64", 4, 10, 64, 128, 3, 1),
        ("paper down 2x2/2", 4, 64, 128, 128, 2, 2),
        ("paper kernel head 1x1", 4, 64, 25, 128, 1, 1),
    ];
    println!(
        "{:<22} {:>24} | {:>10} {:>10} {:>6} | {:>10} {:>10} {:>6} | {:>7} | {:>8}",
        "case", "B x Cin -> Cout x px, k", "burn fwd", "ours fwd", "x", "burn f+b", "ours f+b", "x", "GFLOP/s", "rel diff"
    );
    for (name, b, cin, cout, px, k, stride) in cases {
        let dev = Device::flex();
        let ad = dev.clone().autodiff();
        let out_px = (px - k + 2 * if stride == 1 { k / 2 } else { 0 }) / stride + 1;
        let flop = 2.0 * (b * cout * out_px * out_px * cin * k * k) as f64;
        let c = conv(cin, cout, k, stride, &dev);
        let x = Tensor::<4>::random([b, cin, px, px], burn::tensor::Distribution::Uniform(-1.0, 1.0), &dev);
        let diff = {
            let (a, r) = (c.forward(x.clone()), c.forward_fast(x.clone()));
            let scale = a.clone().abs().max().into_scalar::<f32>();
            (a - r).abs().max().into_scalar::<f32>() / scale
        };
        let sync = |y: Tensor<4>| std::hint::black_box(y.slice([0..1, 0..1, 0..1, 0..1]).into_scalar::<f32>());
        let burn_fwd = time(|| {
            sync(c.forward(x.clone()));
        });
        let ours_fwd = time(|| {
            sync(c.forward_fast(x.clone()));
        });
        let ca = conv(cin, cout, k, stride, &ad);
        let xa = Tensor::<4>::random([b, cin, px, px], burn::tensor::Distribution::Uniform(-1.0, 1.0), &ad).require_grad();
        let burn_fb = time(|| {
            let g = ca.forward(xa.clone()).sum().backward();
            std::hint::black_box(xa.grad(&g));
        });
        let ours_fb = time(|| {
            let g = ca.forward_fast(xa.clone()).sum().backward();
            std::hint::black_box(xa.grad(&g));
        });
        println!(
            "{:<22} {:>24} | {:>9.4}s {:>9.4}s {:>5.2}x | {:>9.4}s {:>9.4}s {:>5.2}x | {:>7.1} | {:>8.1e}",
            name,
            format!("{b} x {cin} -> {cout} x {px}, {k}x{k}/{stride}"),
            burn_fwd,
            ours_fwd,
            burn_fwd / ours_fwd,
            burn_fb,
            ours_fb,
            burn_fb / ours_fb,
            flop / ours_fwd / 1e9,
            diff
        );
    }
}
