//! The decomposition module h(c, f) (supplemental 2.1, eq. 1): a U-Net on (log colour, features)
//! -> 1x1 conv + sigmoid -> RGB mask m; children m*c and (1-m)*c (they sum exactly to c), each
//! with its own feature map from a child-specific residual block.

use super::blocks::{conv1, ResBlock, UNet};
use crate::flexops::ConvForward;
use burn::nn::conv::Conv2d;
use burn::prelude::*;
use burn::tensor::activation::sigmoid;

#[derive(Module, Debug)]
pub struct DecompositionModule {
    unet: UNet,
    mask_head: Conv2d,
    left: ResBlock,
    right: ResBlock,
}

/// One split: the mask and both children.
pub struct Split {
    /// `[B, 3, H, W]` in (0, 1)
    pub mask: Tensor<4>,
    pub left: (Tensor<4>, Tensor<4>),
    pub right: (Tensor<4>, Tensor<4>),
}

impl DecompositionModule {
    /// `width`: U-Net base width = feature channels.
    pub fn new(width: usize, device: &Device) -> Self {
        DecompositionModule {
            unet: UNet::new(3 + width, width, device),
            mask_head: conv1(width, 3, device),
            left: ResBlock::new(width, device),
            right: ResBlock::new(width, device),
        }
    }

    /// `color [B, 3, H, W]` (linear), `features [B, w, H, W]` -> Split.
    pub fn forward(&self, color: Tensor<4>, features: Tensor<4>) -> Split {
        let u = self.unet.forward(Tensor::cat(vec![color.clone().log1p(), features], 1)).full; // [B, w, H, W]
        let mask = sigmoid(self.mask_head.forward_fast(u.clone()));
        let left_c = mask.clone() * color.clone();
        let right_c = color - left_c.clone();
        Split {
            mask,
            left: (left_c, self.left.forward(u.clone())),
            right: (right_c, self.right.forward(u)),
        }
    }
}
