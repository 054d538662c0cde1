//! One 3x3 convolution, forward + backward, at the shapes the networks use: burn's `Conv2d`
//! (burn-flex: tiled im2col + gemm forward; burn's default backward: a transposed conv for x and
//! a conv with an HxW "kernel" for the weights) against decompdn's `conv3x3_gemm` (shifted views +
//! one batched gemm; its backward is two large gemms). Prints times and agreement.
//!
//! `cargo run --release --example conv_bench [-- --backend cpu|tch|wgpu]`
use burn::nn::conv::Conv2dConfig;
use burn::nn::PaddingConfig2d;
use burn::prelude::*;
use std::time::Instant;

/// A 3x3, stride-1, padding-1 convolution computed as one batched gemm over shifted views:
/// `y[n] = W' . [x[n] shifted by each of the 9 offsets]`, with `W'` the weight as
/// `[Cout, 9*Cin]`. Same result as `Conv2d` with [`conv3`]'s settings; its backward is two
/// large gemms (dW = dY . cols^T, dcols = W'^T . dY) instead of burn's default conv backward.
/// `weight`: `[Cout, Cin, 3, 3]`, `bias`: `[Cout]`.
fn conv3x3_gemm(x: Tensor<4>, weight: Tensor<4>, bias: Option<Tensor<1>>) -> Tensor<4> {
    let [n, ci, h, w] = x.dims();
    let co = weight.dims()[0];
    let xp = x.pad((1, 1, 1, 1), burn::tensor::ops::PadMode::Constant(0.0));
    let mut cols = Vec::with_capacity(9);
    for dy in 0..3 {
        for dx in 0..3 {
            cols.push(xp.clone().slice([0..n, 0..ci, dy..dy + h, dx..dx + w]).reshape([n, ci, h * w]));
        }
    }
    let cols = Tensor::cat(cols, 1); // [n, 9*ci, h*w], rows ordered (dy, dx, ci)
    let wm = weight.permute([0, 2, 3, 1]).reshape([1, co, 9 * ci]);
    let y = wm.matmul(cols).reshape([n, co, h, w]);
    match bias {
        Some(b) => y + b.reshape([1, co, 1, 1]),
        None => y,
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let dev = decompdn::backend::cpu().autodiff();
    let shapes = [
        // (batch, cin, cout, size): cpu config U-Net levels, then the paper's.
        (8, 12, 12, 32),
        (8, 24, 24, 16),
        (8, 48, 48, 8),
        (4, 64, 64, 128),
        (4, 128, 128, 64),
        (4, 256, 256, 32),
    ];
    println!("| B x Cin -> Cout x size | GFLOP | burn Conv2d f+b (s) | gemm f+b (s) | speed-up | max |diff| out / dW / dx |");
    println!("|---|---|---|---|---|---|");
    for (b, ci, co, s) in shapes {
        let conv = Conv2dConfig::new([ci, co], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init(&dev);
        let x: Tensor<4> = Tensor::random([b, ci, s, s], burn::tensor::Distribution::Normal(0.0, 1.0), &dev).require_grad();
        let gflop = 2.0 * (b * co * s * s * ci * 9) as f64 / 1e9;
        let iters = if gflop > 5.0 { 3 } else { 10 };
        let run = |fast: bool| {
            let mut t = Vec::new();
            let mut last = None;
            for _ in 0..iters + 1 {
                let t0 = Instant::now();
                let y = if fast {
                    conv3x3_gemm(x.clone(), conv.weight.val(), conv.bias.as_ref().map(|b| b.val()))
                } else {
                    conv.forward(x.clone())
                };
                let loss = (y.clone() * y.clone()).sum();
                let g = loss.backward();
                let dw = conv.weight.val().grad(&g).unwrap();
                let dx = x.grad(&g).unwrap();
                let _ = dx.clone().sum().into_scalar::<f32>();
                t.push(t0.elapsed().as_secs_f64());
                last = Some((y.inner(), dw, dx));
            }
            t.remove(0);
            (median(t), last.unwrap())
        };
        let (t_ref, (y0, w0, x0)) = run(false);
        let (t_new, (y1, w1, x1)) = run(true);
        let d = |a: Tensor<4>, b: Tensor<4>| (a.clone() - b).abs().max().into_scalar::<f32>() / a.abs().max().into_scalar::<f32>();
        println!(
            "| {b} x {ci} -> {co} x {s}² | {:.2} | {t_ref:.4} ({:.1} GFLOP/s) | {t_new:.4} ({:.1} GFLOP/s) | {:.2}x | {:.1e} / {:.1e} / {:.1e} |",
            gflop,
            3.0 * gflop / t_ref,
            3.0 * gflop / t_new,
            t_ref / t_new,
            d(y0, y1),
            d(w0, w1),
            d(x0, x1)
        );
    }
    Ok(())
}
