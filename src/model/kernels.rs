//! Kernel-predicting reconstruction (KPAL, Vogels et al. 2018): per-pixel softmax-normalised
//! kernels applied to *linear* radiance, at several scales, combined coarse to fine with a
//! per-pixel weight alpha: `out = fine - alpha * up(down(fine)) + alpha * up(coarse_out)`.

use super::blocks::up2;
use burn::prelude::*;
use burn::tensor::module::avg_pool2d;
use burn::tensor::ops::{AvgPoolOptions, PadMode};

/// 2x2 average down-sampling. `[B, C, H, W] -> [B, C, H/2, W/2]`
/// On flex (even sizes) the project's pass (`ops::scales`), elsewhere Burn's `avg_pool2d`.
pub fn down_avg(x: Tensor<4>) -> Tensor<4> {
    crate::ops::try_down2(&x).unwrap_or_else(|| down_avg_composed(x))
}

/// [`down_avg`] as Burn's `avg_pool2d` (any backend).
pub fn down_avg_composed(x: Tensor<4>) -> Tensor<4> {
    avg_pool2d(x, AvgPoolOptions::new([2, 2]).with_stride([2, 2]))
}

/// Apply per-pixel kernels: `out[b,c,y,x] = sum_t w[b,t,y,x] * img[b,c,y+dy(t),x+dx(t)]` with
/// tap `t = (dy + r) * k + (dx + r)`, `r = k / 2`, edges replicated.
/// `img: [B, C, H, W]`, `weights: [B, k*k, H, W]` -> `[B, C, H, W]`
/// On flex this runs the project's kernel (`ops::kpa`); elsewhere [`apply_kernels_composed`].
pub fn apply_kernels(img: Tensor<4>, weights: Tensor<4>, k: usize) -> Tensor<4> {
    if k > 1 {
        if let Some(out) = crate::ops::try_apply_kernels(&img, &weights, k) {
            return out;
        }
    }
    apply_kernels_composed(img, weights, k)
}

/// [`apply_kernels`] as k*k shifted slices, products and sums of Burn tensors (any backend).
pub fn apply_kernels_composed(img: Tensor<4>, weights: Tensor<4>, k: usize) -> Tensor<4> {
    let [b, c, h, w] = img.dims();
    let r = k / 2;
    if k == 1 {
        return img * weights;
    }
    let padded = img.pad((r, r, r, r), PadMode::Edge); // [B, C, H+2r, W+2r]
    let mut out: Option<Tensor<4>> = None;
    for dy in 0..k {
        for dx in 0..k {
            let t = dy * k + dx;
            let shifted = padded.clone().slice([0..b, 0..c, dy..dy + h, dx..dx + w]);
            let term = shifted * weights.clone().narrow(1, t, 1);
            out = Some(match out {
                Some(o) => o + term,
                None => term,
            });
        }
    }
    out.expect("k >= 1")
}

/// Combine per-scale filtered images coarse to fine. `filtered[s]` is `[B, C, H/2^s, W/2^s]`,
/// `alphas[s]` (for s < S-1) is `[B, 1, H/2^s, W/2^s]` in \[0,1\]. Returns the finest result.
/// On flex each step is one op (`ops::scales`, the same values), elsewhere [`combine_step`].
pub fn combine_scales(filtered: Vec<Tensor<4>>, alphas: Vec<Tensor<4>>) -> Tensor<4> {
    let mut iter = filtered.into_iter().rev();
    let mut out = iter.next().expect("at least one scale");
    for (fine, alpha) in iter.zip(alphas.into_iter().rev()) {
        out = crate::ops::try_combine_scales(&fine, &alpha, &out).unwrap_or_else(|| combine_step(fine, alpha, out));
    }
    out
}

/// One coarse-to-fine step of [`combine_scales`] as Burn's ops (any backend): `fine -
/// alpha up2(down(fine)) + alpha up2(coarse)`.
pub fn combine_step(fine: Tensor<4>, alpha: Tensor<4>, coarse: Tensor<4>) -> Tensor<4> {
    let low = up2(down_avg_composed(fine.clone()));
    fine - alpha.clone() * low + alpha * up2(coarse)
}
