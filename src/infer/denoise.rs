//! `decompdn denoise`: clean one frame with a trained run.

use crate::infer::ensemble::Ensemble;
use crate::infer::Tiling;
use crate::io::channels::Buffer;
use crate::io::frame::Frame;
use crate::io::png::Rgb8;
use crate::run_dir::{Checkpoint, TrainedRun};
use anyhow::{bail, Result};
use burn::prelude::*;
use std::path::{Path, PathBuf};

pub struct DenoiseArgs {
    pub run: PathBuf,
    /// The runs to use instead when the input lacks a feature buffer and `run` was not trained
    /// without them, best first, each with whether it needs the albedo (the shipped default's
    /// stand-ins, crate::run_dir::shipped::STAND_INS): the first whose needs the input meets.
    pub fallback: Vec<(PathBuf, bool)>,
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
    /// Tile side for large frames (None: [`Tiling::default_tile`]), and context per side
    /// (None: the model's receptive radius).
    pub tile: Option<usize>,
    pub overlap: Option<usize>,
    /// Denoise with Open Image Denoise instead of a run: (prefilter the auxiliaries, library).
    pub oidn: Option<(bool, Option<PathBuf>)>,
    /// Symmetries the model's outputs are combined over (crate::infer::ensemble); None: the
    /// run's inference.ensemble.
    pub ensemble: Option<Ensemble>,
    pub device: Device,
}

/// Refuse outputs that would destroy an input or could not be written as asked: the same file
/// as an input (also through a link), a directory, a name that is not `.exr`.
fn check_outputs(a: &DenoiseArgs) -> Result<()> {
    let mut inputs: Vec<&Path> = vec![&a.input];
    inputs.extend(
        [&a.albedo, &a.normal, &a.depth, &a.samples]
            .into_iter()
            .flatten()
            .map(|p| p.as_path()),
    );
    let hdr = a.input.to_string_lossy().strip_suffix(".hdr.exr").map(str::to_string);
    let siblings: Vec<PathBuf> = hdr
        .iter()
        .flat_map(|s| [PathBuf::from(format!("{s}.alb.exr")), PathBuf::from(format!("{s}.nrm.exr"))])
        .collect();
    inputs.extend(siblings.iter().map(|p| p.as_path()));
    let default_samples = a.input.with_extension("samples.exr");
    inputs.push(&default_samples);
    let mut outputs: Vec<(&str, &Path)> = vec![("--output", &a.output)];
    if let Some(p) = &a.preview {
        outputs.push(("--preview", p));
    }
    for (flag, out) in &outputs {
        if out.is_dir() {
            bail!(
                "{flag} {}: is a folder; give a file name such as {}/clean.exr",
                out.display(),
                out.display()
            );
        }
        for i in &inputs {
            if same_file(out, i) {
                bail!(
                    "{flag} {} is the input {}: writing it would destroy the input; choose another output name",
                    out.display(),
                    i.display()
                );
            }
        }
    }
    let ext = |p: &Path| p.extension().map(|e| e.to_string_lossy().to_ascii_lowercase());
    if ext(&a.output).as_deref() != Some("exr") {
        bail!(
            "--output {}: the denoised image is written as OpenEXR; name it .exr (for a PNG preview add --preview FILE.png)",
            a.output.display()
        );
    }
    if let Some(p) = &a.preview {
        if ext(p).as_deref() != Some("png") {
            bail!("--preview {}: the preview is a PNG; name it .png", p.display());
        }
    }
    Ok(())
}

/// The same file: equal paths, or the same device and inode (hard or symbolic links).
fn same_file(a: &Path, b: &Path) -> bool {
    if a == b {
        return true;
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        if let (Ok(x), Ok(y)) = (std::fs::metadata(a), std::fs::metadata(b)) {
            return x.dev() == y.dev() && x.ino() == y.ino();
        }
    }
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

/// Replace non-finite output values by the (sanitised) noisy input's and count them; never
/// write NaN or infinity.
pub fn guard_finite(image: &mut [f32], noisy: &[f32]) -> usize {
    let mut bad = 0;
    for (o, n) in image.iter_mut().zip(noisy) {
        if !o.is_finite() {
            *o = if n.is_finite() { *n } else { 0.0 };
            bad += 1;
        }
    }
    bad
}

/// Peak resident memory of this process in MiB (Linux: VmHWM), if known.
pub fn peak_memory_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Write a denoised image: non-finite values replaced by the noisy input's (counted in a
/// warning), the input's data-window origin kept, and the `--preview` strip noisy | denoised.
fn write_output(a: &DenoiseArgs, noisy: &Frame, image: &mut [f32]) -> Result<()> {
    let bad = guard_finite(image, noisy.color());
    if bad > 0 {
        eprintln!(
            "warning: {bad} output values were not finite (an input beyond the float range the denoiser handles?); they were replaced by the noisy input's values"
        );
    }
    let (w, h) = (noisy.width, noisy.height);
    let mut f = Frame::new(w, h);
    f.origin = noisy.origin;
    f.buffers.insert(Buffer::Color, image.to_vec());
    f.save(&a.output)?;
    if let Some(p) = &a.preview {
        let mut strip = Rgb8::new(2 * w, h, [0, 0, 0]);
        strip.blit(&Rgb8::from_linear(noisy.color(), w, h), 0, 0);
        strip.blit(&Rgb8::from_linear(image, w, h), w, 0);
        strip.save(p)?;
    }
    Ok(())
}

/// Denoise with Open Image Denoise: the same inputs and outputs as a model's denoise.
fn denoise_oidn(a: &DenoiseArgs, prefilter: bool, lib: Option<&Path>) -> Result<(usize, usize)> {
    let oidn = crate::infer::oidn::Oidn::load(lib)?;
    let (mut frame, report) = load_input(a)?;
    for w in report.warnings(&a.input) {
        eprintln!("warning: {w}");
    }
    // The same albedo convention as the models' input transform (crate::data::inputs::Render).
    let filled = crate::data::albedo_convention::fill_specular_albedo(&mut frame);
    if filled > 0 {
        eprintln!("{}", crate::data::albedo_convention::notice(&a.input, filled, frame.pixels()));
    }
    let mut image = oidn.denoise_frame(&frame, prefilter)?;
    write_output(a, &frame, &mut image)?;
    eprintln!(
        "denoised with Open Image Denoise {} ({}) from {}",
        oidn.version,
        oidn.path.display(),
        crate::infer::oidn::Oidn::inputs_used(&frame)
    );
    Ok((frame.width, frame.height))
}

fn load_input(a: &DenoiseArgs) -> Result<(Frame, crate::io::frame::LoadReport)> {
    let separate = a.albedo.is_some() || a.normal.is_some() || a.depth.is_some() || a.input.to_string_lossy().ends_with(".hdr.exr");
    if separate {
        Frame::load_separate(&a.input, a.albedo.as_deref(), a.normal.as_deref(), a.depth.as_deref())
    } else {
        Frame::load(&a.input)
    }
}

/// The run to denoise with and its input frame: the default model gives way to its
/// feature-dropout stand-in (`a.fallback`) for an input without some feature buffers, and a
/// run trained with feature dropout is given zeros for the absent ones, with a notice each.
fn run_and_input(a: &DenoiseArgs) -> Result<(TrainedRun, Frame)> {
    let mut run = TrainedRun::open(&a.run, a.checkpoint, &a.device)?;
    let (mut frame, report) = load_input(a)?;
    for w in report.warnings(&a.input) {
        eprintln!("warning: {w}");
    }
    let absent = crate::data::inputs::absent_features(&frame);
    let lacks_albedo = absent.contains(&crate::io::channels::Buffer::Albedo);
    let fallback = a
        .fallback
        .iter()
        .find(|(_, needs_albedo)| !(*needs_albedo && lacks_albedo))
        .map(|(p, _)| p);
    if let (Some(fallback), true, false) = (fallback, !absent.is_empty(), run.accepts_absent_features()) {
        let stand_in = TrainedRun::open(fallback, a.checkpoint, &a.device)?;
        eprintln!(
            "notice: {} lacks a feature buffer that {} ({}) reads: denoising with {} ({}, trained with feature dropout) instead",
            a.input.display(),
            a.run.display(),
            run.name,
            fallback.display(),
            stand_in.name
        );
        run = stand_in;
    }
    if run.accepts_absent_features() {
        let filled = crate::data::inputs::fill_absent_features(&mut frame);
        if !filled.is_empty() {
            let names: Vec<&str> = filled.iter().map(|b| b.name()).collect();
            eprintln!(
                "notice: {}: no {} buffer; {} was trained with feature dropout (train.feature_dropout = {}) and denoises without it",
                a.input.display(),
                names.join(", "),
                run.name,
                run.config.train.feature_dropout
            );
        }
    }
    Ok((run, frame))
}

pub fn denoise(a: &DenoiseArgs) -> Result<(usize, usize)> {
    check_outputs(a)?;
    if let Some((prefilter, lib)) = &a.oidn {
        return denoise_oidn(a, *prefilter, lib.as_deref());
    }
    let (run, frame) = run_and_input(a)?;
    let user = run.config.model.user_decomposition;
    for b in crate::data::inputs::required_buffers(user) {
        if frame.get(b).is_none() {
            let hint = if crate::data::inputs::FEATURES.contains(&b) {
                " (or denoise with a model trained with train.feature_dropout, which can do without albedo, normal and depth)"
            } else {
                ""
            };
            bail!(
                "{}: the model of {} ({}) needs the {} buffer ({}); it is not in the input. Give it as channels of the input EXR, or with --{} FILE{hint}",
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
        let r = crate::data::inputs::Render::load(&a.input, Some(&p), &mut warnings)?;
        warnings.iter().for_each(|w| eprintln!("warning: {w}"));
        r.samples
    } else {
        None
    };
    let render = crate::data::inputs::Render::new(frame, samples);
    if render.albedo_filled > 0 {
        eprintln!(
            "{}",
            crate::data::albedo_convention::notice(&a.input, render.albedo_filled, render.frame.pixels())
        );
    }
    let tiling = Tiling {
        tile: a.tile.unwrap_or_else(|| Tiling::default_tile(&run.model)),
        overlap: a
            .overlap
            .unwrap_or_else(|| crate::model::receptive::default_overlap(&run.config.model)),
    };
    let ensemble = ensemble_of(a, &run);
    let mut out = crate::infer::ensemble::denoise_ensemble(&run.model, &render, &a.device, Some(tiling), ensemble)?;
    let frame = render.frame;
    write_output(a, &frame, &mut out.image)?;
    if let Some(dir) = &a.components {
        write_components(dir, &frame, &out)?;
    }
    Ok((out.width, out.height))
}

/// `--ensemble`, else the run's inference.ensemble; an ensemble is said on stderr.
fn ensemble_of(a: &DenoiseArgs, run: &TrainedRun) -> Ensemble {
    let e = a.ensemble.unwrap_or_else(|| Ensemble::configured(&run.config.inference));
    if e.size() > 1 {
        eprintln!(
            "{}: the per-pixel median of the model's outputs on {} symmetries of the frame ({}; --ensemble 1 is {}x faster)",
            a.output.display(),
            e.size(),
            if a.ensemble.is_some() {
                "--ensemble"
            } else {
                "the run's inference.ensemble"
            },
            e.size()
        );
    }
    e
}

/// Every leaf's noisy component, mask (decomposition methods) and denoised component, and,
/// when the model has a feature prefilter, `prefiltered.exr`: `input` (its noisy colour, and
/// its depth where it has one, divided by its largest as every model reads it) with the
/// prefilter's albedo and normal, a frame to give another denoiser. With an ensemble the
/// features are the prefilter's on the frame as given.
fn write_components(dir: &Path, input: &Frame, out: &crate::infer::Denoised) -> Result<()> {
    if let Some(p) = &out.prefiltered {
        let mut f = Frame::new(out.width, out.height);
        let hw = out.width * out.height;
        f.buffers.insert(Buffer::Color, input.color().to_vec());
        if let Some(d) = input.get(Buffer::Depth) {
            f.buffers.insert(Buffer::Depth, d.to_vec());
        }
        f.buffers.insert(Buffer::Albedo, p[..3 * hw].to_vec());
        f.buffers.insert(Buffer::Normal, p[3 * hw..].to_vec());
        f.save(&dir.join("prefiltered.exr"))?;
    }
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
