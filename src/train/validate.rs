//! Validation: the mean SMAPE of a model on whole validation images.

use crate::data::inputs::Render;
use crate::io::frame::Frame;
use crate::metrics;
use crate::model::Denoiser;
use anyhow::Result;
use burn::prelude::*;

/// Mean SMAPE of the model on whole validation images, and of the noisy inputs.
pub fn validate(model: &Denoiser, val: &[(&Render, &Frame)], device: &Device) -> Result<(f64, f64)> {
    let (mut s, mut n) = (0.0, 0.0);
    for (noisy, reference) in val {
        let out = crate::infer::denoise_frame(model, noisy, device, None)?.image;
        s += metrics::smape(&out, reference.color());
        n += metrics::smape(noisy.frame.color(), reference.color());
    }
    let k = val.len().max(1) as f64;
    Ok((s / k, n / k))
}
