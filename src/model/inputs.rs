//! The inputs of the networks as tensors, built from renders (`data::inputs::Render`, already
//! through the input transform): a pixel batch for the pixel methods, per-sample tensors for
//! S-LD. A model builds its own inputs ([`Denoiser::inputs`]), so what it reads follows from its
//! config, and a missing buffer is an error instead of zeros.

use super::sld::SampleBatch;
use super::Denoiser;
use crate::config::UserDecomposition;
use crate::data::inputs::{required_buffers, user_pair, Render};
use crate::io::channels::Buffer;
use crate::io::frame::Frame;
use anyhow::{bail, Result};
use burn::prelude::*;

/// A batch of noisy pixel buffers (the network's inputs), all `[B, C, H, W]` on one device.
#[derive(Debug, Clone)]
pub struct PixelBatch {
    /// Linear noisy radiance `[B, 3, H, W]`.
    pub color: Tensor<4>,
    /// `[B, 3, H, W]` in [0, 1].
    pub albedo: Tensor<4>,
    /// `[B, 3, H, W]` in [-1, 1].
    pub normal: Tensor<4>,
    /// `[B, 1, H, W]`, normalised per image to [0, 1].
    pub depth: Tensor<4>,
    /// The user-defined components (KPAL-DS/DI): two `[B, 3, H, W]` that sum to `color`.
    pub components: Option<[Tensor<4>; 2]>,
    /// Each frame's exposure scale (`Render::exposure`) `[B, 1, 1, 1]`.
    pub exposure: Tensor<4>,
}

/// What a pixel model does to its batch before denoising it (`model.normalize_exposure`,
/// `model.firefly_clamp`; crate::data::transform explains both).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct InputTransform {
    pub normalize_exposure: bool,
    pub firefly_clamp: Option<f32>,
}

impl InputTransform {
    pub fn of(cfg: &crate::config::ModelConfig) -> InputTransform {
        InputTransform {
            normalize_exposure: cfg.normalize_exposure,
            firefly_clamp: cfg.firefly_clamp.map(|t| t as f32),
        }
    }
}

impl PixelBatch {
    /// The batch as the model denoises it under `t`: its radiance (colour and components)
    /// times the exposure scale, when normalised, then firefly-clamped. Returns the scale the
    /// model's output must be divided by (None: 1).
    pub fn transformed(&self, t: &InputTransform) -> (PixelBatch, Option<Tensor<4>>) {
        if *t == InputTransform::default() {
            return (self.clone(), None);
        }
        let scale = t.normalize_exposure.then(|| self.exposure.clone());
        let radiance = |c: &Tensor<4>| {
            let c = match &scale {
                Some(s) => c.clone() * s.clone(),
                None => c.clone(),
            };
            match t.firefly_clamp {
                Some(tau) => crate::data::transform::clamp_fireflies(c, tau),
                None => c,
            }
        };
        let b = PixelBatch {
            color: radiance(&self.color),
            components: self.components.as_ref().map(|[a, b]| [radiance(a), radiance(b)]),
            ..self.clone()
        };
        (b, scale)
    }
}

/// The inputs of a [`Denoiser`].
#[derive(Debug, Clone)]
pub enum Inputs {
    Pixel(PixelBatch),
    Sample(SampleBatch),
}

impl Denoiser {
    /// This model's inputs from renders of equal size: the buffers its method reads (the
    /// user-defined components of KPAL-DS/DI, the per-sample files of S-LD). An error names
    /// the buffer a render lacks.
    pub fn inputs(&self, renders: &[&Render], device: &Device) -> Result<Inputs> {
        let user = self.user_decomposition();
        for r in renders {
            for b in required_buffers(user) {
                if r.frame.get(b).is_none() {
                    bail!(
                        "the model reads the {} buffer ({}), which its input lacks; give it a render with that buffer",
                        b.name(),
                        b.channel_names().join(", ")
                    );
                }
            }
            if self.is_sample_based() {
                let Some(samples) = &r.samples else {
                    bail!("the model is sample-based (S-LD) and needs the per-sample file of its input");
                };
                for b in [Buffer::Color, Buffer::Albedo, Buffer::Normal, Buffer::Depth] {
                    if samples.iter().any(|f| f.get(b).is_none()) {
                        bail!(
                            "the model (S-LD) reads the {} buffer ({}) of every sample, which the per-sample file lacks; render it with that buffer",
                            b.name(),
                            b.channel_names().join(", ")
                        );
                    }
                }
            }
        }
        to_inputs(renders, user, self.is_sample_based(), device)
    }
}

/// Stack equally sized frames into a batch. Frames must have the buffers of `user` (checked by
/// [`Denoiser::inputs`]).
fn frames_to_batch(frames: &[&Frame], exposures: &[f32], user: UserDecomposition, device: &Device) -> Result<PixelBatch> {
    let Some(first) = frames.first() else {
        bail!("internal: empty batch")
    };
    let (w, h) = (first.width, first.height);
    let stack = |b: Buffer, f: &dyn Fn(&Frame) -> Result<Vec<f32>>| -> Result<Tensor<4>> {
        let mut data = Vec::with_capacity(frames.len() * b.channels() * w * h);
        for fr in frames {
            if (fr.width, fr.height) != (w, h) {
                bail!("internal: batch frames differ in size");
            }
            data.extend(f(fr)?);
        }
        Ok(Tensor::from_data(TensorData::new(data, [frames.len(), b.channels(), h, w]), device))
    };
    let plain = |b: Buffer| {
        move |fr: &Frame| -> Result<Vec<f32>> {
            match fr.get(b) {
                Some(v) => Ok(v.to_vec()),
                None => bail!("internal: a batch frame lacks the {} buffer", b.name()),
            }
        }
    };
    let components = match user_pair(user) {
        None => None,
        Some([a, b]) => Some([stack(a, &plain(a))?, stack(b, &plain(b))?]),
    };
    Ok(PixelBatch {
        color: stack(Buffer::Color, &plain(Buffer::Color))?,
        albedo: stack(Buffer::Albedo, &plain(Buffer::Albedo))?,
        normal: stack(Buffer::Normal, &plain(Buffer::Normal))?,
        // Already normalised over the whole frame when its Render was made (crate::data::transform).
        depth: stack(Buffer::Depth, &plain(Buffer::Depth))?,
        components,
        exposure: Tensor::from_data(TensorData::new(exposures.to_vec(), [frames.len(), 1, 1, 1]), device),
    })
}

/// The inputs of a model from renders of equal size, which have every buffer it reads (checked
/// by [`Denoiser::inputs`]).
fn to_inputs(renders: &[&Render], user: UserDecomposition, sample_based: bool, device: &Device) -> Result<Inputs> {
    if !sample_based {
        let frames: Vec<&Frame> = renders.iter().map(|r| &r.frame).collect();
        let exposures: Vec<f32> = renders.iter().map(|r| r.exposure).collect();
        return Ok(Inputs::Pixel(frames_to_batch(&frames, &exposures, user, device)?));
    }
    let Some(first) = renders.first() else {
        bail!("internal: empty batch")
    };
    let s = first.samples.as_ref().map(|v| v.len()).unwrap_or(0);
    let (w, h) = (first.frame.width, first.frame.height);
    let (mut rad, mut feat) = (Vec::new(), Vec::new());
    for r in renders {
        let Some(samples) = &r.samples else {
            bail!("internal: a sample-based model got a render without samples")
        };
        if samples.len() != s {
            bail!(
                "per-sample files of one batch have different sample counts ({} and {s}); train on one spp level (data.spp)",
                samples.len()
            );
        }
        for f in samples {
            rad.extend_from_slice(f.color());
            // Depth: normalised over all samples of the whole frame when the Render was made.
            for b in [Buffer::Albedo, Buffer::Normal, Buffer::Depth] {
                let Some(v) = f.get(b) else {
                    bail!("internal: a per-sample frame lacks the {} buffer", b.name())
                };
                feat.extend_from_slice(v);
            }
        }
    }
    let b = renders.len();
    Ok(Inputs::Sample(SampleBatch {
        radiance: Tensor::from_data(TensorData::new(rad, [b, s, 3, h, w]), device),
        features: Tensor::from_data(TensorData::new(feat, [b, s, 7, h, w]), device),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{MethodKind, ModelConfig, UserDecomposition};

    fn frame(without: Option<Buffer>) -> Frame {
        let mut f = Frame::new(4, 4);
        for b in Buffer::ALL {
            if Some(b) != without {
                f.buffers.insert(b, vec![0.5; b.channels() * 16]);
            }
        }
        f
    }

    fn model(method: MethodKind, components: usize, user: UserDecomposition) -> Denoiser {
        let cfg = ModelConfig {
            method,
            components,
            user_decomposition: user,
            width: 2,
            ..Default::default()
        };
        Denoiser::new(&cfg, &crate::backend::cpu()).unwrap()
    }

    #[test]
    fn a_missing_buffer_is_an_error_naming_it() {
        let dev = crate::backend::cpu();
        let kpal_ds = model(MethodKind::Kpal, 2, UserDecomposition::DiffuseSpecular);
        let e = kpal_ds
            .inputs(&[&Render::new(frame(Some(Buffer::Specular)), None)], &dev)
            .unwrap_err();
        assert!(e.to_string().contains(Buffer::Specular.name()), "{e}");
        assert!(kpal_ds.inputs(&[&Render::new(frame(None), None)], &dev).is_ok());
        let sld = model(MethodKind::Sld, 2, UserDecomposition::None);
        let e = sld.inputs(&[&Render::new(frame(None), None)], &dev).unwrap_err();
        assert!(e.to_string().contains("per-sample"), "{e}");
        let samples = vec![frame(None), frame(Some(Buffer::Normal))];
        let e = sld.inputs(&[&Render::new(frame(None), Some(samples))], &dev).unwrap_err();
        assert!(e.to_string().contains(Buffer::Normal.name()), "{e}");
        let samples = vec![frame(None), frame(None)];
        assert!(matches!(
            sld.inputs(&[&Render::new(frame(None), Some(samples))], &dev),
            Ok(Inputs::Sample(_))
        ));
    }
}
