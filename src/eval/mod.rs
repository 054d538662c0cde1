//! `decompdn eval`: score runs on a test split (SMAPE, relMSE, PSNR), with reference rows
//! (noisy input, cross-bilateral filter), multi-seed variance, degenerate-output detection,
//! plots and image strips.
//!
//! Degenerate rule (supplemental §4): a learned method's output on one (scene, spp, seed) is
//! degenerate when it has a non-finite pixel, or when its SMAPE is worse than the noisy input's
//! SMAPE on the same image. Degenerate outputs are listed always and excluded from the
//! averages only with `--exclude-degenerate`.

pub mod artefacts;
pub mod curves;
pub mod report;
pub mod results;
pub mod rows;
pub mod score;
pub mod variance;

use crate::data::inputs::Render;
use crate::infer::Tiling;
use crate::io::dataset::{Scene, Split};
use crate::io::frame::Frame;
use crate::metrics;
use crate::run_dir::Checkpoint;
use anyhow::{bail, Context, Result};
use burn::prelude::*;
use std::path::{Path, PathBuf};

pub use artefacts::color_for;
pub use report::{format, Format};
pub use results::{EvalResults, Record, Summary, Timing, Variance};

pub const NOISY: &str = "Noisy input";
pub const CLASSICAL: &str = "Cross-bilateral";
pub const OIDN: &str = "OIDN (colour + albedo + normal)";
pub const OIDN_PREFILTERED: &str = "OIDN, prefiltered auxiliaries";

pub struct EvalArgs {
    pub data: PathBuf,
    pub runs: Vec<PathBuf>,
    pub spp: Option<Vec<u32>>,
    pub seeds: u32,
    pub checkpoint: Checkpoint,
    pub exclude_degenerate: bool,
    pub out: Option<PathBuf>,
    pub tiling: Option<Tiling>,
    pub device: Device,
    /// Add the two Open Image Denoise rows (`--oidn`), with the library from this path or
    /// found as `crate::infer::oidn::locate` says.
    pub oidn: bool,
    pub oidn_lib: Option<PathBuf>,
    /// Multiply the radiance of every noisy render and reference by this (1: as on disk): a
    /// test of how a method copes with frames brighter or darker than its training data.
    pub exposure: f32,
    /// Each trained run is a row per entry: its outputs combined over that many symmetries of
    /// the frame (`--ensemble`; crate::infer::ensemble; distinct, at least one). None: one row
    /// per run, with its config's `inference.ensemble`.
    pub ensembles: Option<Vec<crate::infer::ensemble::Ensemble>>,
}

/// Table names of the runs: the method name, and where several runs share one, each of them
/// gets its folder name appended ("Ours-C4 (ours-c4-8spp)").
pub fn unique_names(runs: &[(String, PathBuf)]) -> Vec<String> {
    runs.iter()
        .map(|(name, dir)| {
            if runs.iter().filter(|(n, _)| n == name).count() > 1 {
                format!("{name} ({})", dir.file_name().unwrap_or_default().to_string_lossy())
            } else {
                name.clone()
            }
        })
        .collect()
}

/// Score every row on every (scene, spp, seed) of the split; with `--out`, also write
/// results.json, the learned outputs, the strips and the plots.
pub fn evaluate(args: &EvalArgs) -> Result<EvalResults> {
    if args.seeds == 0 {
        bail!("--seeds must be >= 1");
    }
    if !(args.exposure > 0.0 && args.exposure.is_finite()) {
        bail!(
            "--exposure {} must be a positive number (1: the radiance as on disk)",
            args.exposure
        );
    }
    let split = Split::open(&args.data)?;
    let rows = rows::Rows::open(args)?;
    let spp = match &args.spp {
        Some(s) => s.clone(),
        None => split.scenes[0].spp_levels(),
    };
    let mut seconds = vec![0f64; rows.names.len()];
    let mut megapixels = 0f64;
    let pb = crate::progress::bar((split.scenes.len() * spp.len() * args.seeds as usize) as u64, "eval");
    let mut records = Vec::new();
    let mut variance = variance::VarianceSums::default();
    let mut noted_absent = false;
    let mut noted_albedo = false;
    for scene in &split.scenes {
        let reference = Frame::load(&scene.reference)?.0.scaled_radiance(args.exposure);
        let r = reference.color();
        for &level in &spp {
            // Every row's output for each seed.
            let mut outputs: Vec<Vec<Vec<f32>>> = vec![Vec::new(); rows.names.len()];
            for seed in 0..args.seeds {
                let (input, source) = load_input(scene, level, seed, &reference, rows.need_samples(), args.exposure, &pb)?;
                let noisy = &input.frame;
                note_absent_features(noisy, &source, &mut noted_absent, &pb);
                if input.albedo_filled > 0 && !noted_albedo {
                    noted_albedo = true;
                    let notice = crate::data::albedo_convention::notice(&source, input.albedo_filled, noisy.pixels());
                    crate::progress::say(&pb, format!("{notice}; said for the first such frame only"));
                }
                megapixels += noisy.pixels() as f64 / 1e6;
                let image = score::Image {
                    scene: &scene.name,
                    spp: level,
                    seed,
                    reference: r,
                    noisy_smape: metrics::smape(noisy.color(), r),
                };
                for (m, outs) in outputs.iter_mut().enumerate() {
                    let t = std::time::Instant::now();
                    let out = rows.denoise(m, &input, &source, args)?;
                    seconds[m] += t.elapsed().as_secs_f64();
                    records.push(score::record(&rows.names[m], rows.is_learned(m), &out, &image));
                    if let (Some(dir), true) = (&args.out, rows.is_learned(m)) {
                        artefacts::save_output(dir, &rows.names[m], &scene.name, level, seed, &out, noisy.width, noisy.height)?;
                    }
                    outs.push(out);
                }
                pb.inc(1);
            }
            if args.seeds > 1 {
                for (m, outs) in outputs.iter().enumerate() {
                    variance.add(m, level, outs, r);
                }
            }
            // One strip per scene at the middle spp level, seed 0.
            if let (Some(dir), true) = (&args.out, level == spp[spp.len() / 2]) {
                let firsts: Vec<&[f32]> = outputs.iter().map(|o| o[0].as_slice()).collect();
                artefacts::save_strip(dir, &scene.name, level, &firsts, r, reference.width, reference.height)?;
            }
        }
    }
    pb.finish_and_clear();
    let results = assemble(args, &rows, spp, records, variance, &seconds, megapixels);
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        crate::run_dir::write_atomic(&dir.join("results.json"), serde_json::to_string_pretty(&results)?.as_bytes())?;
        artefacts::write_plots(dir, &results)?;
    }
    Ok(results)
}

/// The results document: means, variance, degenerate outputs and time per megapixel.
fn assemble(
    args: &EvalArgs,
    rows: &rows::Rows,
    spp: Vec<u32>,
    records: Vec<Record>,
    variance: variance::VarianceSums,
    seconds: &[f64],
    megapixels: f64,
) -> EvalResults {
    let timing = rows
        .names
        .iter()
        .zip(seconds)
        .skip(1)
        .map(|(m, s)| Timing {
            method: m.clone(),
            seconds_per_megapixel: s / megapixels.max(1e-12),
        })
        .collect();
    EvalResults {
        data: args.data.display().to_string(),
        summary: results::summarise(&rows.names, &spp, &records, args.exclude_degenerate),
        variance: variance.means(&rows.names),
        degenerate: records.iter().filter(|r| r.degenerate.is_some()).cloned().collect(),
        methods: rows.names.clone(),
        spp,
        seeds: args.seeds,
        checkpoint: format!("{:?}", args.checkpoint).to_lowercase(),
        exclude_degenerate: args.exclude_degenerate,
        definitions: results::definitions(),
        records,
        timing,
        first_run: rows.first_run(),
        oidn: rows
            .oidn
            .as_ref()
            .map(|o| format!("Open Image Denoise {} ({})", o.version, o.path.display())),
        exposure: args.exposure,
        ensembles: rows.ensembles(),
    }
}

/// Say once what the rows do with an input that lacks feature buffers.
fn note_absent_features(noisy: &Frame, source: &Path, noted: &mut bool, pb: &indicatif::ProgressBar) {
    let absent: Vec<&str> = crate::data::inputs::absent_features(noisy).iter().map(|b| b.name()).collect();
    if absent.is_empty() || *noted {
        return;
    }
    *noted = true;
    crate::progress::say(
        pb,
        format!(
        "notice: {} (and maybe others) has no {} buffer: OIDN denoises it from {}, the cross-bilateral filter is guided without it, runs trained with train.feature_dropout are given zeros for it, other runs stop with an error",
        source.display(),
        absent.join(", "),
        crate::infer::oidn::Oidn::inputs_used(noisy)
    ),
    );
}

/// The noisy render of (`level`, `seed`) in `scene`, checked against its reference (and for
/// sample-based runs, its per-sample file), its radiance times `exposure`; returns it and its
/// path.
fn load_input(
    scene: &Scene,
    level: u32,
    seed: u32,
    reference: &Frame,
    need_samples: bool,
    exposure: f32,
    pb: &indicatif::ProgressBar,
) -> Result<(Render, PathBuf)> {
    let Some(render) = scene.find(level, seed) else {
        bail!(
            "{}: no noisy render at spp {level} seed {seed} (has spp {:?}, seeds {:?}); pass --spp/--seeds the dataset has",
            scene.dir.display(),
            scene.spp_levels(),
            scene.seeds(level)
        );
    };
    if need_samples && render.samples.is_none() {
        bail!(
            "{}: a sample-based run needs the per-sample file {} (render with --samples-spp {level}, or evaluate that run at the spp that has per-sample files)",
            render.path.display(),
            crate::io::dataset::samples_name(level, seed)
        );
    }
    let mut warnings = Vec::new();
    let input = Render::load(
        &render.path,
        if need_samples { render.samples.as_deref() } else { None },
        &mut warnings,
    )?;
    for w in warnings {
        crate::progress::say(pb, format!("warning: {w}"));
    }
    let noisy = &input.frame;
    if (noisy.width, noisy.height) != (reference.width, reference.height) {
        bail!(
            "{}: is {}x{} but its reference {} is {}x{}",
            render.path.display(),
            noisy.width,
            noisy.height,
            scene.reference.display(),
            reference.width,
            reference.height
        );
    }
    let input = if exposure == 1.0 { input } else { input.scaled_radiance(exposure) };
    Ok((input, render.path.clone()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shared_method_names_all_get_their_folder() {
        let runs = [
            ("Ours-C4".to_string(), PathBuf::from("runs/ours-c4-8spp")),
            ("KPAL-C".to_string(), PathBuf::from("runs/kpal-c")),
            ("Ours-C4".to_string(), PathBuf::from("runs/ours-c4")),
        ];
        assert_eq!(unique_names(&runs), ["Ours-C4 (ours-c4-8spp)", "KPAL-C", "Ours-C4 (ours-c4)"]);
    }
}
