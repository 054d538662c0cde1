//! The variance penalty of supplemental 2.2:
//! `R = 1/(|I| C K) * sum_p sum_c sum_k (m_k[p,c] - mean_k m_k[p,c])^2`, with `m_k` leaf k's
//! effective mask (the product of the masks on its path from the root). When K is not a power
//! of two, the deepest leaves' masks are multiplied by 2 first, so that masks of equal depth
//! are pushed to the same value; the mean is taken over the scaled masks.

use super::tree::Topology;
use burn::prelude::*;

/// `masks[k]`: leaf k's effective mask `[B, 3, H, W]`, in heap order of the leaves.
pub fn variance_penalty(masks: &[Tensor<4>], topology: &Topology) -> Tensor<1> {
    assert_eq!(masks.len(), topology.k);
    let scaled: Vec<Tensor<4>> = topology
        .leaves()
        .zip(masks)
        .map(|(leaf, m)| {
            let s = topology.penalty_scale(leaf);
            if s == 1.0 {
                m.clone()
            } else {
                m.clone().mul_scalar(s)
            }
        })
        .collect();
    let stacked = Tensor::stack::<5>(scaled, 0); // [K, B, 3, H, W]
    let mean = stacked.clone().mean_dim(0); // [1, B, 3, H, W]
    (stacked - mean).powi_scalar(2).mean()
}
