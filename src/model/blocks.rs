//! Building blocks shared by every network: 3x3 convolution, residual block, 3-scale U-Net
//! (supplemental 2.1: 64/128/256 channels, 2x2 stride-2 conv down, nearest up, concatenating
//! skips, ReLU, 3x3 convs).

use crate::ops::{conv_chain, up2_cat, ConvForward};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::PaddingConfig2d;
use burn::prelude::*;
use burn::tensor::activation::relu;

/// 3x3 convolution with padding 1 (size preserving).
pub fn conv3(cin: usize, cout: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([cin, cout], [3, 3])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .init(device)
}

/// 1x1 convolution (the mask, kernel and alpha heads).
pub fn conv1(cin: usize, cout: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([cin, cout], [1, 1]).init(device)
}

/// 2x2 stride-2 convolution (the U-Net's down-sampling).
pub fn down2(cin: usize, cout: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([cin, cout], [2, 2]).with_stride([2, 2]).init(device)
}

pub use crate::ops::up2;

/// The U-Net has 3 scales: inputs must have sides that are multiples of 4.
pub const SIZE_MULTIPLE: usize = 4;

/// Residual block (He et al. 2016): `relu(x + conv(relu(conv(x))))`, channels preserved.
#[derive(Module, Debug)]
pub struct ResBlock {
    a: Conv2d,
    b: Conv2d,
}

impl ResBlock {
    pub fn new(channels: usize, device: &Device) -> Self {
        ResBlock {
            a: conv3(channels, channels, device),
            b: conv3(channels, channels, device),
        }
    }

    /// `[B, C, H, W] -> [B, C, H, W]`
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.forward_onto(x.clone(), x)
    }

    /// The residual of `x` added onto `base` instead of `x`: `relu(base + conv(relu(conv(x))))`.
    pub fn forward_onto(&self, x: Tensor<4>, base: Tensor<4>) -> Tensor<4> {
        let y = conv_chain(&self.a, &self.b, x, false);
        relu(base + y)
    }
}

/// Two 3x3 conv + ReLU layers.
#[derive(Module, Debug)]
pub struct DoubleConv {
    a: Conv2d,
    b: Conv2d,
}

impl DoubleConv {
    pub fn new(cin: usize, cout: usize, device: &Device) -> Self {
        DoubleConv {
            a: conv3(cin, cout, device),
            b: conv3(cout, cout, device),
        }
    }
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        conv_chain(&self.a, &self.b, x, true)
    }
}

/// The decoder outputs of a 3-scale U-Net, finest first.
pub struct UNetOut {
    /// `[B, w, H, W]`
    pub full: Tensor<4>,
    /// `[B, 2w, H/2, W/2]`
    pub half: Tensor<4>,
    /// `[B, 4w, H/4, W/4]` (the bottleneck)
    pub quarter: Tensor<4>,
}

/// 3-scale U-Net with widths w, 2w, 4w. H and W must be multiples of 4.
#[derive(Module, Debug)]
pub struct UNet {
    enc0: DoubleConv,
    down0: Conv2d,
    enc1: DoubleConv,
    down1: Conv2d,
    bottleneck: DoubleConv,
    dec1: DoubleConv,
    dec0: DoubleConv,
}

impl UNet {
    pub fn new(cin: usize, w: usize, device: &Device) -> Self {
        UNet {
            enc0: DoubleConv::new(cin, w, device),
            down0: down2(w, 2 * w, device),
            enc1: DoubleConv::new(2 * w, 2 * w, device),
            down1: down2(2 * w, 4 * w, device),
            bottleneck: DoubleConv::new(4 * w, 4 * w, device),
            dec1: DoubleConv::new(4 * w + 2 * w, 2 * w, device),
            dec0: DoubleConv::new(2 * w + w, w, device),
        }
    }

    /// `[B, cin, H, W] -> UNetOut`
    pub fn forward(&self, x: Tensor<4>) -> UNetOut {
        let e0 = self.enc0.forward(x); // [B, w, H, W]
        let e1 = self.enc1.forward(self.down0.forward_fast_relu(e0.clone())); // [B, 2w, H/2, W/2]
        let quarter = self.bottleneck.forward(self.down1.forward_fast_relu(e1.clone())); // [B, 4w, H/4, W/4]
        let half = self.dec1.forward(up2_cat(quarter.clone(), e1)); // [B, 2w, H/2, W/2]
        let full = self.dec0.forward(up2_cat(half.clone(), e0)); // [B, w, H, W]
        UNetOut { full, half, quarter }
    }
}

/// Feature encoder (supplemental 2.1): a 3x3 conv lifting (log colour, albedo, normal, depth) to
/// `width` channels, then 2 residual blocks. `[B, 10, H, W] -> [B, width, H, W]`
#[derive(Module, Debug)]
pub struct FeatureEncoder {
    lift: Conv2d,
    res: Vec<ResBlock>,
}

/// Channels of the encoder input: log1p colour 3 + albedo 3 + normal 3 + depth 1.
pub const ENCODER_INPUT: usize = 10;

impl FeatureEncoder {
    pub fn new(width: usize, device: &Device) -> Self {
        FeatureEncoder {
            lift: conv3(ENCODER_INPUT, width, device),
            res: (0..2).map(|_| ResBlock::new(width, device)).collect(),
        }
    }
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut f = self.lift.forward_fast_relu(x);
        for r in &self.res {
            f = r.forward(f);
        }
        f
    }
}
