//! Training-time health of a pixel model, written at every validation: the fraction of dead
//! units per module (`health.csv`, and the line printed with the validation SMAPE), and for
//! learned decompositions a PNG of the effective masks on the first validation image
//! (`masks/step-NNNNNNNN.png`: one column per leaf, the mask's RGB as grey-to-colour), to see
//! whether the masks are noisy, saturated or flipping as training goes on.

use crate::data::inputs::Render;
use crate::io::png::Rgb8;
use crate::model::Denoiser;
use anyhow::{Context, Result};
use burn::prelude::*;
use std::io::Write;
use std::path::Path;

/// Check the model on one validation render; append to `run/health.csv`, write the mask
/// strip, and return the summary ("dead units: encoder 0%, decomposer1 3%").
pub fn check(model: &Denoiser, render: &Render, device: &Device, run: &Path, step: usize) -> Result<Option<String>> {
    let Denoiser::Pixel(m) = model else {
        return Ok(None);
    };
    let padded = render.pad(crate::infer::SIZE_MULTIPLE);
    let crate::model::Inputs::Pixel(batch) = model.inputs(&[&padded], device)? else {
        return Ok(None);
    };
    let dead = m.dead_units(&batch);
    let path = run.join("health.csv");
    let new = !path.exists();
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))?;
    if new {
        writeln!(f, "step,module,dead_fraction")?;
    }
    for (name, frac) in &dead {
        writeln!(f, "{step},{name},{frac:.4}")?;
    }
    let out = crate::infer::denoise_frame(model, render, device, None)?;
    let masks: Vec<&Vec<f32>> = out.leaves.iter().filter_map(|l| l.mask.as_ref()).collect();
    if !masks.is_empty() {
        let (w, h) = (out.width, out.height);
        let mut strip = Rgb8::new(w * masks.len(), h, [0, 0, 0]);
        for (i, m) in masks.iter().enumerate() {
            let mut tile = Rgb8::new(w, h, [0, 0, 0]);
            for y in 0..h {
                for x in 0..w {
                    let px = |c: usize| (m[c * w * h + y * w + x].clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
                    tile.set(x, y, [px(0), px(1), px(2)]);
                }
            }
            strip.blit(&tile, i * w, 0);
        }
        let dir = run.join("masks");
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        strip.save(&dir.join(format!("step-{step:08}.png")))?;
    }
    let summary = dead
        .iter()
        .map(|(n, f)| format!("{n} {:.0}%", f * 100.0))
        .collect::<Vec<_>>()
        .join(", ");
    Ok(Some(format!("dead units: {summary}")))
}
