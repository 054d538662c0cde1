//! Noisy renders as the networks take them, before they become tensors: the `Render` type
//! (a frame and its samples, put through the input transform), each method's buffers, padding,
//! crops, augmentation and the per-sample split. The tensors are built by `model::inputs`.

use crate::config::UserDecomposition;
use crate::io::channels::Buffer;
use crate::io::frame::Frame;
use anyhow::{bail, Result};
use std::path::Path;

/// The auxiliary feature buffers every method reads besides the radiance.
pub const FEATURES: [Buffer; 3] = [Buffer::Albedo, Buffer::Normal, Buffer::Depth];

/// The feature buffers a frame lacks.
pub fn absent_features(frame: &Frame) -> Vec<Buffer> {
    FEATURES.into_iter().filter(|b| frame.get(*b).is_none()).collect()
}

/// Give a frame zeros for each feature buffer it lacks (what a model trained with
/// `train.feature_dropout` saw for a dropped buffer); returns the buffers filled.
pub fn fill_absent_features(frame: &mut Frame) -> Vec<Buffer> {
    let hw = frame.pixels();
    let absent = absent_features(frame);
    for b in &absent {
        frame.buffers.insert(*b, vec![0.0; b.channels() * hw]);
    }
    absent
}

/// Which buffers a model reads, for clear errors before any work.
pub fn required_buffers(user: UserDecomposition) -> Vec<Buffer> {
    let mut v = vec![Buffer::Color, Buffer::Albedo, Buffer::Normal, Buffer::Depth];
    match user {
        UserDecomposition::None => {}
        UserDecomposition::DiffuseSpecular => v.extend([Buffer::Diffuse, Buffer::Specular]),
        UserDecomposition::DirectIndirect => v.extend([Buffer::Direct, Buffer::Indirect]),
    }
    v
}

pub fn user_pair(user: UserDecomposition) -> Option<[Buffer; 2]> {
    match user {
        UserDecomposition::None => None,
        UserDecomposition::DiffuseSpecular => Some([Buffer::Diffuse, Buffer::Specular]),
        UserDecomposition::DirectIndirect => Some([Buffer::Direct, Buffer::Indirect]),
    }
}

/// Check that a frame has every buffer the model needs; the error names the file and buffer.
pub fn check_buffers(frame: &Frame, user: UserDecomposition, source: &Path) -> Result<()> {
    for b in required_buffers(user) {
        frame.require(b, source)?;
    }
    Ok(())
}

/// Pad a frame by edge replication so both sides are multiples of `m`. Returns the frame.
pub fn pad_frame(f: &Frame, m: usize) -> Frame {
    let (w2, h2) = (f.width.div_ceil(m) * m, f.height.div_ceil(m) * m);
    if (w2, h2) == (f.width, f.height) {
        return f.clone();
    }
    let mut out = Frame::new(w2, h2);
    for (b, plane) in &f.buffers {
        let c = b.channels();
        let mut p = vec![0f32; c * w2 * h2];
        for ch in 0..c {
            for y in 0..h2 {
                let sy = y.min(f.height - 1);
                for x in 0..w2 {
                    let sx = x.min(f.width - 1);
                    p[ch * w2 * h2 + y * w2 + x] = plane[ch * f.width * f.height + sy * f.width + sx];
                }
            }
        }
        out.buffers.insert(*b, p);
    }
    out
}

/// A noisy render: its pixel buffers and, for sample-based methods, its samples (one frame per
/// sample index, each W x H).
#[derive(Debug, Clone)]
pub struct Render {
    pub frame: Frame,
    pub samples: Option<Vec<Frame>>,
    /// The exposure scale of the whole frame (crate::data::transform::exposure), kept by its
    /// crops, tiles and augmentations; models with `model.normalize_exposure` use it.
    pub exposure: f32,
    /// The pixels of the whole frame whose albedo 0 on a surface hit was read as white
    /// (`data::albedo_convention`), for the notices of `eval` and `denoise`.
    pub albedo_filled: usize,
}

impl Render {
    /// A render of a whole frame (and its samples), put through the input transform's albedo
    /// convention and depth normalisation (crate::data::transform): crops and tiles of it keep
    /// the whole frame's values.
    pub fn new(mut frame: Frame, mut samples: Option<Vec<Frame>>) -> Render {
        use crate::data::albedo_convention::fill_specular_albedo;
        let albedo_filled = fill_specular_albedo(&mut frame);
        if let Some(samples) = samples.as_mut() {
            samples.iter_mut().for_each(|f| {
                fill_specular_albedo(f);
            });
        }
        crate::data::transform::normalize_depth(&mut frame, samples.as_mut());
        let exposure = crate::data::transform::exposure(&frame);
        Render {
            frame,
            samples,
            exposure,
            albedo_filled,
        }
    }

    /// The same render with every radiance buffer (colour and the components, of the pixels
    /// and of the samples) multiplied by `k`, and its exposure recomputed: what the renderer
    /// would have written for a light `k` times as bright (`eval --exposure`).
    pub fn scaled_radiance(&self, k: f32) -> Render {
        let frame = self.frame.scaled_radiance(k);
        let exposure = crate::data::transform::exposure(&frame);
        Render {
            frame,
            samples: self.samples.as_ref().map(|s| s.iter().map(|f| f.scaled_radiance(k)).collect()),
            exposure,
            albedo_filled: self.albedo_filled,
        }
    }

    pub fn pixels_only(frame: Frame) -> Render {
        Render::new(frame, None)
    }

    /// Load a pixel file and, when `samples` is given, its per-sample file (width = W * S).
    pub fn load(path: &Path, samples: Option<&Path>, warnings: &mut Vec<String>) -> Result<Render> {
        let (frame, report) = Frame::load(path)?;
        warnings.extend(report.warnings(path));
        let samples = match samples {
            None => None,
            Some(sp) => {
                let (wide, report) = Frame::load(sp)?;
                warnings.extend(report.warnings(sp));
                if wide.height != frame.height || wide.width % frame.width != 0 || wide.width == 0 {
                    bail!(
                        "{}: a per-sample file must be (W*S)x{} for the {}x{} render {}; it is {}x{}",
                        sp.display(),
                        frame.height,
                        frame.width,
                        frame.height,
                        path.display(),
                        wide.width,
                        wide.height
                    );
                }
                Some(split_samples(&wide, wide.width / frame.width))
            }
        };
        Ok(Render::new(frame, samples))
    }

    pub fn crop(&self, x0: usize, y0: usize, w: usize, h: usize) -> Render {
        Render {
            frame: self.frame.crop(x0, y0, w, h),
            samples: self.samples.as_ref().map(|s| s.iter().map(|f| f.crop(x0, y0, w, h)).collect()),
            exposure: self.exposure,
            albedo_filled: self.albedo_filled,
        }
    }

    pub fn pad(&self, m: usize) -> Render {
        Render {
            frame: pad_frame(&self.frame, m),
            samples: self.samples.as_ref().map(|s| s.iter().map(|f| pad_frame(f, m)).collect()),
            exposure: self.exposure,
            albedo_filled: self.albedo_filled,
        }
    }

    pub fn augment(&self, t: usize) -> Render {
        use crate::io::frame::augment;
        Render {
            frame: augment(&self.frame, t),
            samples: self.samples.as_ref().map(|s| s.iter().map(|f| augment(f, t)).collect()),
            exposure: self.exposure,
            albedo_filled: self.albedo_filled,
        }
    }
}

/// Split a per-sample frame (width W*S, sample s of pixel x at column x*S + s) into S frames.
pub fn split_samples(wide: &Frame, s: usize) -> Vec<Frame> {
    let w = wide.width / s;
    let h = wide.height;
    (0..s)
        .map(|k| {
            let mut f = Frame::new(w, h);
            for (b, plane) in &wide.buffers {
                let c = b.channels();
                let mut p = vec![0f32; c * w * h];
                for ch in 0..c {
                    for y in 0..h {
                        for x in 0..w {
                            p[ch * w * h + y * w + x] = plane[ch * wide.width * h + y * wide.width + x * s + k];
                        }
                    }
                }
                f.buffers.insert(*b, p);
            }
            f
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `scaled_radiance` scales the colour and the components of the pixels and the samples,
    /// leaves albedo, normal and depth alone, and divides the exposure by the factor.
    #[test]
    fn scaled_radiance_scales_radiance_only() {
        let frame = |seed: u64| {
            let mut r = crate::rng::Rng::new(seed);
            let mut f = Frame::new(8, 8);
            for b in Buffer::ALL {
                f.buffers.insert(b, (0..b.channels() * 64).map(|_| 0.1 + r.f32()).collect());
            }
            f
        };
        let r = Render::new(frame(1), Some(vec![frame(2), frame(3)]));
        let s = r.scaled_radiance(4.0);
        let pairs = std::iter::once((&r.frame, &s.frame)).chain(r.samples.as_ref().unwrap().iter().zip(s.samples.as_ref().unwrap()));
        for (a, b) in pairs {
            for buf in Buffer::ALL {
                let k = if Buffer::RADIANCE.contains(&buf) { 4.0 } else { 1.0 };
                for (x, y) in a.get(buf).unwrap().iter().zip(b.get(buf).unwrap()) {
                    assert!((x * k - y).abs() <= 1e-6 * y.abs(), "{buf:?}: {x} x {k} against {y}");
                }
            }
        }
        assert!((r.exposure / s.exposure - 4.0).abs() < 1e-5, "{} {}", r.exposure, s.exposure);
        assert_eq!(r.crop(2, 2, 4, 4).exposure, r.exposure, "a crop keeps the whole frame's exposure");
    }
}
