//! From in-memory frames to typed tensor batches, and back.

use crate::channels::Buffer;
use crate::config::UserDecomposition;
use crate::frame::Frame;
use crate::model::PixelBatch;
use anyhow::{bail, Result};
use burn::prelude::*;
use std::path::Path;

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

/// Depth normalised per image to [0, 1] (its scale differs between scenes and renderers).
pub fn normalized_depth(depth: &[f32]) -> Vec<f32> {
    let max = depth.iter().copied().fold(0.0f32, f32::max);
    if max > 0.0 {
        depth.iter().map(|d| d / max).collect()
    } else {
        depth.to_vec()
    }
}

/// Stack equally sized frames into a batch. Frames must have the buffers of `user`.
pub fn frames_to_batch(
    frames: &[&Frame],
    user: UserDecomposition,
    device: &Device,
) -> Result<PixelBatch> {
    let Some(first) = frames.first() else {
        bail!("internal: empty batch")
    };
    let (w, h) = (first.width, first.height);
    let stack = |b: Buffer, f: &dyn Fn(&Frame) -> Vec<f32>| -> Result<Tensor<4>> {
        let mut data = Vec::with_capacity(frames.len() * b.channels() * w * h);
        for fr in frames {
            if (fr.width, fr.height) != (w, h) {
                bail!("internal: batch frames differ in size");
            }
            data.extend(f(fr));
        }
        Ok(Tensor::from_data(
            TensorData::new(data, [frames.len(), b.channels(), h, w]),
            device,
        ))
    };
    let plain = |b: Buffer| {
        move |fr: &Frame| {
            fr.get(b)
                .map(|v| v.to_vec())
                .unwrap_or_else(|| vec![0.0; b.channels() * fr.pixels()])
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
        depth: stack(Buffer::Depth, &|fr: &Frame| {
            normalized_depth(fr.get(Buffer::Depth).unwrap_or(&vec![0.0; fr.pixels()]))
        })?,
        components,
    })
}

/// A `[B, C, H, W]` tensor as a flat vector.
pub fn to_vec(t: Tensor<4>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32 tensor data")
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
                    p[ch * w2 * h2 + y * w2 + x] =
                        plane[ch * f.width * f.height + sy * f.width + sx];
                }
            }
        }
        out.buffers.insert(*b, p);
    }
    out
}
