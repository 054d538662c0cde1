//! `decompdn denoise`: clean one frame with a trained run.

use crate::channels::Buffer;
use crate::frame::Frame;
use crate::infer::{denoise_frame, Tiling};
use crate::png_out::Rgb8;
use crate::run::{Checkpoint, TrainedRun};
use anyhow::{bail, Result};
use burn::prelude::*;
use std::path::{Path, PathBuf};

pub struct DenoiseArgs {
    pub run: PathBuf,
    pub checkpoint: Checkpoint,
    pub input: PathBuf,
    pub output: PathBuf,
    pub albedo: Option<PathBuf>,
    pub normal: Option<PathBuf>,
    pub depth: Option<PathBuf>,
    /// The per-sample file of the input (sample-based methods); default: INPUT.samples.exr.
    pub samples: Option<PathBuf>,
    pub components: Option<PathBuf>,
    pub preview: Option<PathBuf>,
    pub tiling: Tiling,
    pub device: Device,
}

/// Peak resident memory of this process in MiB (Linux: VmHWM), if known.
pub fn peak_memory_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

pub fn denoise(a: &DenoiseArgs) -> Result<(usize, usize)> {
    let run = TrainedRun::open(&a.run, a.checkpoint, &a.device)?;
    let separate = a.albedo.is_some() || a.normal.is_some() || a.depth.is_some() || a.input.to_string_lossy().ends_with(".hdr.exr");
    let (frame, report) = if separate {
        Frame::load_separate(&a.input, a.albedo.as_deref(), a.normal.as_deref(), a.depth.as_deref())?
    } else {
        Frame::load(&a.input)?
    };
    for w in report.warnings(&a.input) {
        eprintln!("warning: {w}");
    }
    let user = run.config.model.user_decomposition;
    for b in crate::batch::required_buffers(user) {
        if frame.get(b).is_none() {
            bail!(
                "{}: the model of {} ({}) needs the {} buffer ({}); it is not in the input. Give it as channels of the input EXR, or with --{} FILE",
                a.input.display(),
                a.run.display(),
                run.name,
                b.name(),
                b.channel_names().join(","),
                b.name()
            );
        }
    }
    let samples = if run.model.is_sample_based() {
        let p = a.samples.clone().unwrap_or_else(|| a.input.with_extension("samples.exr"));
        if !p.exists() {
            bail!(
                "{}: {} is sample-based and needs the per-sample file of the input; pass --samples FILE (not found: {})",
                a.input.display(),
                run.name,
                p.display()
            );
        }
        let mut warnings = Vec::new();
        let r = crate::batch::Render::load(&a.input, Some(&p), &mut warnings)?;
        warnings.iter().for_each(|w| eprintln!("warning: {w}"));
        r.samples
    } else {
        None
    };
    let render = crate::batch::Render { frame, samples };
    let out = denoise_frame(&run.model, &render, user, &a.device, Some(a.tiling))?;
    let frame = render.frame;
    let mut f = Frame::new(out.width, out.height);
    f.buffers.insert(Buffer::Color, out.image.clone());
    f.save(&a.output)?;
    if let Some(p) = &a.preview {
        let (w, h) = (out.width, out.height);
        let mut strip = Rgb8::new(2 * w, h, [0, 0, 0]);
        strip.blit(&Rgb8::from_linear(frame.color(), w, h), 0, 0);
        strip.blit(&Rgb8::from_linear(&out.image, w, h), w, 0);
        strip.save(p)?;
    }
    if let Some(dir) = &a.components {
        write_components(dir, &out)?;
    }
    Ok((out.width, out.height))
}

/// Every leaf's noisy component, mask (decomposition methods) and denoised component.
fn write_components(dir: &Path, out: &crate::infer::Denoised) -> Result<()> {
    for (i, l) in out.leaves.iter().enumerate() {
        let mut f = Frame::new(out.width, out.height);
        f.buffers.insert(Buffer::Color, l.denoised.clone());
        f.save(&dir.join(format!("leaf{i}_denoised.exr")))?;
        let mut f = Frame::new(out.width, out.height);
        f.buffers.insert(Buffer::Color, l.noisy.clone());
        f.save(&dir.join(format!("leaf{i}_noisy.exr")))?;
        if let Some(m) = &l.mask {
            let mut f = Frame::new(out.width, out.height);
            f.buffers.insert(Buffer::Color, m.clone());
            f.save(&dir.join(format!("leaf{i}_mask.exr")))?;
        }
    }
    Ok(())
}
