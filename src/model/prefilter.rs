//! The learned feature prefilter (`model.feature_prefilter`; not in the paper): at low sample
//! counts albedo and normal are noisy too (motion blur, depth of field, fine geometry), and a
//! denoiser that reads them as rendered has to learn how far to distrust them. OIDN ships the
//! same structure: a network that cleans the auxiliary buffers first, and a denoiser that reads
//! its output (docs/generalisation.md, "Feature noise").
//!
//! The prefilter is a KPAL network of its own: a U-Net on the log colour and the noisy
//! features predicts per-pixel softmax kernels (at one to three scales), and the kernels filter
//! the albedo and normal stack. Its output is a combination of the noisy features around each
//! pixel whose weights sum to 1 (a weighted mean at `kernel_scales = 1`; the scale combination
//! `fine - alpha * up(down(fine)) + alpha * up(coarse)` can give a tap a negative weight, so
//! the output is not clamped to the features' ranges), so constant features pass unchanged
//! and it cannot invent an edge the render did not have. It is trained with the model, towards
//! the reference's features (the L1 loss `train.prefilter_loss_weight` weighs) as well as
//! through the image loss. Depth is passed on as rendered.

use super::kpal::KpalDenoiser;
use super::PixelBatch;
use crate::config::PrefilterConfig;
use burn::prelude::*;

/// Channels the prefilter filters: albedo 3 + normal 3.
pub const FILTERED: usize = 6;

/// The centre tap's logit bias of a new prefilter's kernels: with 5 x 5 kernels and logits
/// otherwise near 0 the centre gets e^6 / (e^6 + 24), about 94% of the weight.
pub const START_CENTRE: f32 = 6.0;

/// The alpha logit bias of a new prefilter: sigmoid(-6), 0.25%, of the coarser scales.
pub const START_ALPHA: f32 = -6.0;

#[derive(Module, Debug)]
pub struct FeaturePrefilter {
    kpn: KpalDenoiser,
}

impl FeaturePrefilter {
    /// A new prefilter that starts near the identity ([`START_CENTRE`], [`START_ALPHA`]): a
    /// prefilter added to a trained model first hands it nearly the features it was trained on.
    pub fn new(cfg: &PrefilterConfig, device: &Device) -> FeaturePrefilter {
        Self::starting_at(cfg, START_CENTRE, START_ALPHA, device)
    }

    /// A new prefilter whose kernels' centre tap and alphas start at these logit biases
    /// (`KpalDenoiser::near_identity`; 0 and 0: random kernels, half-blended scales).
    pub fn starting_at(cfg: &PrefilterConfig, centre: f32, alpha: f32, device: &Device) -> FeaturePrefilter {
        // Its U-Net reads the colour and the 7 feature channels (albedo, normal, depth).
        let kpn = KpalDenoiser::new(7, cfg.width, cfg.kernel_size, cfg.kernel_scales, device);
        FeaturePrefilter {
            kpn: kpn.near_identity(centre, alpha),
        }
    }

    /// The prefiltered albedo and normal of a batch (already through the model's input
    /// transform), `[B, 6, H, W]`: albedo in channels 0..3, normal in 3..6.
    pub fn forward(&self, b: &PixelBatch) -> Tensor<4> {
        let net_in = Tensor::cat(
            vec![
                crate::data::transform::log_color(b.color.clone()),
                b.albedo.clone(),
                b.normal.clone(),
                b.depth.clone(),
            ],
            1,
        );
        let stack = Tensor::cat(vec![b.albedo.clone(), b.normal.clone()], 1);
        self.kpn.filter(net_in, stack).output
    }

    /// `b` with its albedo and normal replaced by `filtered` (what [`FeaturePrefilter::forward`]
    /// returned for it).
    pub fn apply(b: &PixelBatch, filtered: &Tensor<4>) -> PixelBatch {
        PixelBatch {
            albedo: filtered.clone().narrow(1, 0, 3),
            normal: filtered.clone().narrow(1, 3, 3),
            ..b.clone()
        }
    }
}

/// The reference albedo and normal of target frames as one `[B, 6, P, P]` tensor (the
/// prefilter's training target); None when a frame lacks either buffer.
pub fn reference_features(targets: &[crate::io::frame::Frame], device: &Device) -> Option<Tensor<4>> {
    use crate::io::channels::Buffer;
    let (w, h) = (targets[0].width, targets[0].height);
    let mut data = Vec::with_capacity(targets.len() * FILTERED * w * h);
    for f in targets {
        data.extend_from_slice(f.get(Buffer::Albedo)?);
        data.extend_from_slice(f.get(Buffer::Normal)?);
    }
    Some(Tensor::from_data(TensorData::new(data, [targets.len(), FILTERED, h, w]), device))
}

/// How far a frame's albedo and normal are from a reference's, as rendered and as
/// prefiltered: mean absolute errors, `[rendered, prefiltered]` for each (training's
/// validation line, `examples/prefilter_error.rs`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FeatureError {
    pub albedo: [f64; 2],
    pub normal: [f64; 2],
}

impl FeatureError {
    /// The errors of `rendered`'s features and of `prefiltered` (`[6, H, W]`, as
    /// [`FeaturePrefilter::forward`] orders it) against `reference`; None when either frame
    /// lacks albedo or normal.
    pub fn of(rendered: &crate::io::frame::Frame, prefiltered: &[f32], reference: &crate::io::frame::Frame) -> Option<FeatureError> {
        use crate::io::channels::Buffer;
        let mae = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs() as f64).sum::<f64>() / a.len().max(1) as f64;
        let half = prefiltered.len() / 2;
        let pair = |b: Buffer, mine: &[f32]| -> Option<[f64; 2]> {
            let want = reference.get(b)?;
            Some([mae(rendered.get(b)?, want), mae(mine, want)])
        };
        Some(FeatureError {
            albedo: pair(Buffer::Albedo, &prefiltered[..half])?,
            normal: pair(Buffer::Normal, &prefiltered[half..])?,
        })
    }

    /// The mean of several frames' errors (None for none).
    pub fn mean(all: &[FeatureError]) -> Option<FeatureError> {
        if all.is_empty() {
            return None;
        }
        let k = all.len() as f64;
        let avg = |f: fn(&FeatureError) -> [f64; 2]| {
            let s = all.iter().map(f).fold([0.0, 0.0], |a, e| [a[0] + e[0], a[1] + e[1]]);
            [s[0] / k, s[1] / k]
        };
        Some(FeatureError {
            albedo: avg(|e| e.albedo),
            normal: avg(|e| e.normal),
        })
    }

    /// "albedo 0.0283 -> 0.0184, normal 0.0177 -> 0.0094"
    pub fn summary(&self) -> String {
        format!(
            "albedo {:.4} -> {:.4}, normal {:.4} -> {:.4}",
            self.albedo[0], self.albedo[1], self.normal[0], self.normal[1]
        )
    }
}
