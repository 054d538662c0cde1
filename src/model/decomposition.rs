//! The decomposition module h(c, f) (supplemental 2.1, eq. 1): a U-Net on (log colour, features)
//! -> 1x1 conv + sigmoid -> RGB mask m; children m*c and (1-m)*c (they sum exactly to c), each
//! with its own feature map from a child-specific residual block.
//!
//! Two choices the supplemental leaves open, made after measuring (README, "Why learned masks
//! trailed"): the mask head starts at zero (every mask starts uniform, 0.5, where the variance
//! penalty wants it), and the variance penalty sees the mask recomputed from the U-Net output
//! with its gradient stopped (`Split::penalty_mask`), so the penalty shapes the mask head only.
//! With the penalty's gradient reaching the U-Net, Adam drove the U-Net's ReLUs dead to make
//! the masks constant, which cut the feature encoder (and the albedo, normal and depth
//! buffers) off from the output.

use super::blocks::{ResBlock, UNet};
use crate::ops::ConvForward;
use burn::nn::conv::Conv2d;
use burn::prelude::*;
use burn::tensor::activation::sigmoid;

#[derive(Module, Debug)]
pub struct DecompositionModule {
    unet: UNet,
    mask_head: Conv2d,
    left: ResBlock,
    right: ResBlock,
    /// Children's residual blocks add onto the parent's features (`ModelConfig::feature_skip`).
    #[module(skip)]
    feature_skip: bool,
    /// Gain on the mask logits (`ModelConfig::mask_gain`).
    #[module(skip)]
    mask_gain: f32,
}

/// A component: its noisy colour and its feature map.
pub struct Component {
    /// Linear colour `[B, 3, H, W]`.
    pub color: Tensor<4>,
    /// `[B, w, H, W]`.
    pub features: Tensor<4>,
}

/// One split: the mask and both children.
pub struct Split {
    /// `[B, 3, H, W]` in (0, 1)
    pub mask: Tensor<4>,
    /// The same mask with the U-Net output detached: the variance penalty's input.
    pub penalty_mask: Tensor<4>,
    pub left: Component,
    pub right: Component,
}

impl DecompositionModule {
    /// `width`: U-Net base width = feature channels.
    pub fn new(width: usize, feature_skip: bool, mask_gain: f32, device: &Device) -> Self {
        DecompositionModule {
            unet: UNet::new(3 + width, width, device),
            mask_head: zero_conv1(width, 3, 0.0, device),
            left: ResBlock::new(width, device),
            right: ResBlock::new(width, device),
            feature_skip,
            mask_gain,
        }
    }

    /// `color [B, 3, H, W]` (linear), `features [B, w, H, W]` -> Split.
    pub fn forward(&self, color: Tensor<4>, features: Tensor<4>) -> Split {
        let base = self.feature_skip.then(|| features.clone());
        let u = self
            .unet
            .forward(Tensor::cat(vec![crate::data::transform::log_color(color.clone()), features], 1))
            .full; // [B, w, H, W]
        let logits = |u: Tensor<4>| {
            let l = self.mask_head.forward_fast(u);
            if self.mask_gain == 1.0 {
                l
            } else {
                l.mul_scalar(self.mask_gain)
            }
        };
        let mask = sigmoid(logits(u.clone()));
        let penalty_mask = sigmoid(logits(u.clone().detach()));
        let left_c = mask.clone() * color.clone();
        let right_c = color - left_c.clone();
        Split {
            mask,
            penalty_mask,
            left: Component {
                color: left_c,
                features: self.left.forward_onto(u.clone(), base.clone().unwrap_or_else(|| u.clone())),
            },
            right: Component {
                color: right_c,
                features: self.right.forward_onto(u.clone(), base.unwrap_or(u)),
            },
        }
    }

    /// The U-Net output (after its last ReLU) for health checks: `[B, w, H, W]`.
    pub fn unet_features(&self, color: Tensor<4>, features: Tensor<4>) -> Tensor<4> {
        self.unet
            .forward(Tensor::cat(vec![crate::data::transform::log_color(color), features], 1))
            .full
    }
}

#[cfg(test)]
impl DecompositionModule {
    /// Set the mask head to a constant logit (weights 0, bias `logit`): a hand-set mask.
    pub fn force_mask_logit(&mut self, logit: f32) {
        let device = self.mask_head.weight.device();
        let [_, cin, ..] = self.mask_head.weight.dims();
        self.mask_head = zero_conv1(cin, 3, logit as f64, &device);
    }

    pub fn unet_visit<V: burn::module::ModuleVisitor>(&self, v: &mut V) {
        burn::module::Module::visit(&self.unet, v);
    }

    pub fn mask_head_visit<V: burn::module::ModuleVisitor>(&self, v: &mut V) {
        burn::module::Module::visit(&self.mask_head, v);
    }
}

/// A trainable 1x1 convolution with zero weights and every bias `bias`.
fn zero_conv1(cin: usize, cout: usize, bias: f64, device: &Device) -> Conv2d {
    use burn::nn::conv::Conv2dConfig;
    use burn::nn::Initializer;
    let mut c = Conv2dConfig::new([cin, cout], [1, 1])
        .with_initializer(Initializer::Zeros)
        .init(device);
    c.bias = Some(Initializer::Constant { value: bias }.init([cout], device));
    c
}
