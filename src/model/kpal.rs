//! The shared KPAL denoising module (supplemental 2.1): a U-Net backbone on (log component
//! colour, component features) predicting softmax-normalised k x k kernels at up to 3 scales
//! and per-pixel blend weights alpha; the kernels filter the component's linear radiance.

use super::blocks::{conv1, UNet};
use super::kernels::{apply_kernels, combine_scales, down_avg};
use crate::ops::ConvForward;
use burn::nn::conv::Conv2d;
use burn::prelude::*;
use burn::tensor::activation::sigmoid;

#[derive(Module, Debug)]
pub struct KpalDenoiser {
    backbone: UNet,
    /// One 1x1 kernel head per scale, on the U-Net decoder output of that scale.
    kernel_heads: Vec<Conv2d>,
    /// One 1x1 alpha head per scale but the coarsest.
    alpha_heads: Vec<Conv2d>,
    /// `model.demodulation_blend`: a 1x1 head on the full-resolution decoder output whose
    /// sigmoid weighs, per pixel, the demodulated reconstruction against the plain one.
    blend_head: Option<Conv2d>,
    #[module(skip)]
    kernel_size: usize,
}

/// The intermediate results of one reconstruction, for tests and inspection.
pub struct KpalOut {
    /// `[B, C, H, W]`: C = 3 for the radiance
    pub output: Tensor<4>,
    /// Per scale: `[B, k*k, H/2^s, W/2^s]`, each pixel's taps summing to 1.
    pub kernels: Vec<Tensor<4>>,
    /// Per scale but the coarsest: `[B, 1, H/2^s, W/2^s]`.
    pub alphas: Vec<Tensor<4>>,
}

impl KpalDenoiser {
    /// `features`: channels of the component feature maps; `width`: U-Net base width.
    pub fn new(features: usize, width: usize, kernel_size: usize, scales: usize, device: &Device) -> Self {
        let ch = [width, 2 * width, 4 * width];
        KpalDenoiser {
            backbone: UNet::new(3 + features, width, device),
            kernel_heads: (0..scales).map(|s| conv1(ch[s], kernel_size * kernel_size, device)).collect(),
            alpha_heads: (0..scales.saturating_sub(1)).map(|s| conv1(ch[s], 1, device)).collect(),
            blend_head: None,
            kernel_size,
        }
    }

    /// The same network with a blend head ([`forward_demodulated`](Self::forward_demodulated)),
    /// new or replacing its own; its bias starts at 0 (an even blend).
    pub fn with_blend_head(self, device: &Device) -> Self {
        let width = self.kernel_heads[0].weight.dims()[1];
        let mut head = conv1(width, 1, device);
        head.bias = Some(burn::module::Param::from_tensor(Tensor::zeros([1], device)));
        KpalDenoiser {
            blend_head: Some(head),
            ..self
        }
    }

    /// Remove the blend head and return it (weights trained without one load into the rest,
    /// and [`put_blend_head`](Self::put_blend_head) puts it back).
    pub fn take_blend_head(&mut self) -> Option<Conv2d> {
        self.blend_head.take()
    }

    /// Set the blend head (none: without one).
    pub fn put_blend_head(&mut self, head: Option<Conv2d>) {
        self.blend_head = head;
    }

    /// For tests: the blend head (which must exist) set to give every pixel `sigmoid(logit)`.
    #[cfg(test)]
    pub fn constant_blend(mut self, logit: f32) -> Self {
        let head = self.blend_head.as_mut().expect("a blend head");
        let device = head.weight.val().device();
        head.weight = burn::module::Param::from_tensor(head.weight.val().zeros_like());
        head.bias = Some(burn::module::Param::from_tensor(Tensor::full([1], logit, &device)));
        self
    }

    /// The same network set to start near the identity: every kernel head's bias favours the
    /// centre tap by `centre` (logits), every alpha head's bias is `alpha` (a negative logit
    /// keeps the fine scale). The random weights stay, so the gradients are the usual ones.
    pub fn near_identity(mut self, centre: f32, alpha: f32) -> Self {
        let taps = self.kernel_size * self.kernel_size;
        let mut bias = vec![0f32; taps];
        bias[taps / 2] = centre;
        let set = |head: &mut Conv2d, values: &[f32]| {
            let device = head.weight.val().device();
            let t = Tensor::<1>::from_data(TensorData::new(values.to_vec(), [values.len()]), &device);
            head.bias = Some(burn::module::Param::from_tensor(t));
        };
        for head in &mut self.kernel_heads {
            set(head, &bias);
        }
        for head in &mut self.alpha_heads {
            set(head, &[alpha]);
        }
        self
    }

    pub fn scales(&self) -> usize {
        self.kernel_heads.len()
    }

    /// `color`: linear radiance `[B, 3, H, W]`; `features`: `[B, F, H, W]` -> denoised `[B, 3, H, W]`.
    pub fn forward(&self, color: Tensor<4>, features: Tensor<4>) -> KpalOut {
        let net_in = Tensor::cat(vec![crate::data::transform::log_color(color.clone()), features], 1);
        self.filter(net_in, color)
    }

    /// As [`forward`](Self::forward), but the kernels filter `color / divisor` and the output is
    /// multiplied by `divisor` (`[B, 3, H, W]`, positive; `model::demodulation`). The kernels
    /// are predicted from the same input as without. With a blend head the same kernels also
    /// filter `color` as it is, and the output is `plain + beta * (demodulated - plain)`, beta
    /// the head's sigmoid per pixel (`model::demodulation`).
    pub fn forward_demodulated(&self, color: Tensor<4>, features: Tensor<4>, divisor: Tensor<4>) -> KpalOut {
        let net_in = Tensor::cat(vec![crate::data::transform::log_color(color.clone()), features], 1);
        match &self.blend_head {
            None => {
                let mut out = self.filter(net_in, color / divisor.clone());
                out.output = out.output * divisor;
                out
            }
            Some(head) => {
                let stack = Tensor::cat(vec![color.clone(), color / divisor.clone()], 1);
                let (mut out, full) = self.filter_keeping_features(net_in, stack);
                let plain = out.output.clone().narrow(1, 0, 3);
                let demodulated = out.output.narrow(1, 3, 3) * divisor;
                let beta = sigmoid(head.forward_fast(full));
                out.output = plain.clone() + (demodulated - plain) * beta;
                out
            }
        }
    }

    /// The kernels and alphas predicted from `net_in` `[B, 3 + F, H, W]`, applied to `stack`
    /// `[B, C, H, W]` (any C: the radiance for the denoiser, the features for the prefilter).
    pub fn filter(&self, net_in: Tensor<4>, stack: Tensor<4>) -> KpalOut {
        self.filter_keeping_features(net_in, stack).0
    }

    /// [`filter`](Self::filter), and the U-Net's full-resolution decoder output it read.
    fn filter_keeping_features(&self, net_in: Tensor<4>, stack: Tensor<4>) -> (KpalOut, Tensor<4>) {
        let u = self.backbone.forward(net_in);
        let feats = [u.full, u.half, u.quarter];
        let mut radiance = stack;
        let mut filtered = Vec::new();
        let mut kernels = Vec::new();
        for (s, head) in self.kernel_heads.iter().enumerate() {
            if s > 0 {
                radiance = down_avg(radiance);
            }
            let w = crate::ops::softmax_dim1(head.forward_fast(feats[s].clone()));
            filtered.push(apply_kernels(radiance.clone(), w.clone(), self.kernel_size));
            kernels.push(w);
        }
        let alphas: Vec<Tensor<4>> = self
            .alpha_heads
            .iter()
            .enumerate()
            .map(|(s, h)| sigmoid(h.forward_fast(feats[s].clone())))
            .collect();
        let output = combine_scales(filtered, alphas.clone());
        let [full, _, _] = feats;
        (KpalOut { output, kernels, alphas }, full)
    }
}
