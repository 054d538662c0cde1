//! Validation: the mean SMAPE of a model on whole validation images (and, for a model with a
//! feature prefilter, how far its features are from the references').

use crate::data::inputs::Render;
use crate::io::frame::Frame;
use crate::metrics;
use crate::model::prefilter::FeatureError;
use crate::model::Denoiser;
use anyhow::Result;
use burn::prelude::*;

/// What one validation measured.
pub struct Validation {
    /// Mean SMAPE of the model's output.
    pub smape: f64,
    /// Mean SMAPE of the noisy inputs.
    pub noisy_smape: f64,
    /// A feature prefilter's errors against the references' features (None without a
    /// prefilter, or when the references have no albedo and normal).
    pub features: Option<FeatureError>,
}

/// The model on whole validation images.
pub fn validate(model: &Denoiser, val: &[(&Render, &Frame)], device: &Device) -> Result<Validation> {
    let (mut s, mut n) = (0.0, 0.0);
    let mut features = Vec::new();
    for (noisy, reference) in val {
        let out = crate::infer::denoise_frame(model, noisy, device, None)?;
        s += metrics::smape(&out.image, reference.color());
        n += metrics::smape(noisy.frame.color(), reference.color());
        if let Some(p) = &out.prefiltered {
            features.extend(FeatureError::of(&noisy.frame, p, reference));
        }
    }
    let k = val.len().max(1) as f64;
    Ok(Validation {
        smape: s / k,
        noisy_smape: n / k,
        features: FeatureError::mean(&features),
    })
}
