//! The training losses on tensors. SMAPE and relMSE share their epsilons with the metrics of
//! `crate::metrics` (tested equal to the metric: `decomposition_tests.rs`).

use burn::prelude::*;

/// SMAPE (epsilon 0.01) as a differentiable loss: mean of |d-r| / (|d|+|r|+0.01).
pub fn smape_loss(d: Tensor<4>, r: Tensor<4>) -> Tensor<1> {
    let num = (d.clone() - r.clone()).abs();
    let den = d.abs() + r.abs() + crate::metrics::SMAPE_EPS;
    (num / den).mean()
}

/// relMSE (epsilon 0.01) as a loss: mean of (d-r)^2 / (r^2 + 0.01).
pub fn relmse_loss(d: Tensor<4>, r: Tensor<4>) -> Tensor<1> {
    let den = r.clone().powi_scalar(2) + crate::metrics::RELMSE_EPS;
    ((d - r).powi_scalar(2) / den).mean()
}

pub fn l1_loss(d: Tensor<4>, r: Tensor<4>) -> Tensor<1> {
    (d - r).abs().mean()
}
