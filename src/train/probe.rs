//! Does a model use the auxiliary buffers? The output's response to edits of each one:
//! albedo scaled by 0.3 in the left half of the frame, normals negated in the left half, depth
//! set to zero. A model whose feature path died (README, "Why learned masks trailed")
//! responds to none of them. Used by the guard test and `examples/aux_response`.

use crate::data::inputs::Render;
use crate::io::channels::Buffer;
use crate::model::Denoiser;
use anyhow::Result;
use burn::prelude::*;

/// Largest absolute change of the denoised colour under each edit, in the order
/// `[("albedo", d), ("normal", d), ("depth", d)]`.
pub fn aux_response(model: &Denoiser, render: &Render, device: &Device) -> Result<Vec<(&'static str, f32)>> {
    let base = crate::infer::denoise_frame(model, render, device, None)?.image;
    let w = render.frame.width;
    let hw = w * render.frame.height;
    let edit = |b: Buffer, f: &dyn Fn(usize, f32) -> f32| -> Render {
        let mut r = render.clone();
        if let Some(plane) = r.frame.buffers.get_mut(&b) {
            for (i, v) in plane.iter_mut().enumerate() {
                *v = f(i % hw % w, *v);
            }
        }
        r
    };
    let mut out = Vec::new();
    for (name, b, f) in [
        (
            "albedo",
            Buffer::Albedo,
            &(|x: usize, v: f32| if x < w / 2 { v * 0.3 } else { v }) as &dyn Fn(usize, f32) -> f32,
        ),
        ("normal", Buffer::Normal, &|x: usize, v: f32| if x < w / 2 { -v } else { v }),
        ("depth", Buffer::Depth, &|_x: usize, _v: f32| 0.0),
    ] {
        let edited = crate::infer::denoise_frame(model, &edit(b, f), device, None)?.image;
        let d = base.iter().zip(&edited).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        out.push((name, d));
    }
    Ok(out)
}
