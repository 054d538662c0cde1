//! `decompdn eval`: score runs on a test split (SMAPE, relMSE, PSNR), with reference rows
//! (noisy input, cross-bilateral filter), multi-seed variance, degenerate-output detection,
//! plots and image strips.
//!
//! Degenerate rule (supplemental §4): a learned method's output on one (scene, spp, seed) is
//! degenerate when it has a non-finite pixel, or when its SMAPE is worse than the noisy input's
//! SMAPE on the same image. Degenerate outputs are listed always and excluded from the
//! averages only with `--exclude-degenerate`.

use crate::batch::check_buffers;
use crate::classical::CrossBilateral;
use crate::dataset::Split;
use crate::frame::Frame;
use crate::infer::{denoise_frame, Tiling};
use crate::metrics;
use crate::png_out::Rgb8;
use crate::run_dir::{Checkpoint, TrainedRun};
use anyhow::{bail, Context, Result};
use burn::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::{Path, PathBuf};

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
    /// found as `crate::oidn::locate` says.
    pub oidn: bool,
    pub oidn_lib: Option<PathBuf>,
}

/// Seconds per megapixel of one method, over every frame it denoised in this run.
#[derive(Debug, Clone, Serialize)]
pub struct Timing {
    pub method: String,
    pub seconds_per_megapixel: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Record {
    pub method: String,
    pub scene: String,
    pub spp: u32,
    pub seed: u32,
    pub smape: f64,
    pub relmse: f64,
    pub psnr: f64,
    /// Why the output is degenerate (see the module docs), or null.
    pub degenerate: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub method: String,
    pub spp: u32,
    /// Means over scenes and seeds (degenerate outputs excluded when `exclude_degenerate`).
    pub smape: f64,
    pub relmse: f64,
    pub psnr: f64,
    pub count: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct Variance {
    pub method: String,
    pub spp: u32,
    /// Per-pixel variance across seeds of the outputs, averaged over pixels, channels, scenes.
    pub variance: f64,
    /// The same, each pixel divided by reference^2 + 0.01.
    pub relative_variance: f64,
}

/// The JSON document of `eval --format json` (and `results.json` under `--out`).
#[derive(Debug, Clone, Serialize)]
pub struct EvalResults {
    pub data: String,
    pub methods: Vec<String>,
    pub spp: Vec<u32>,
    pub seeds: u32,
    pub checkpoint: String,
    pub exclude_degenerate: bool,
    pub definitions: BTreeMap<String, String>,
    pub summary: Vec<Summary>,
    pub records: Vec<Record>,
    pub variance: Vec<Variance>,
    pub degenerate: Vec<Record>,
    /// Time per megapixel of every row, measured on this machine in this run.
    pub timing: Vec<Timing>,
    /// Index in `methods` of the first trained run (the rows before it are references).
    pub first_run: usize,
    /// The Open Image Denoise library of the OIDN rows and its version, when there are any.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub oidn: Option<String>,
}

pub fn definitions() -> BTreeMap<String, String> {
    [
        (
            "smape",
            "mean over pixels and channels of |d-r| / (|d| + |r| + 0.01), linear radiance",
        ),
        ("relmse", "mean of (d-r)^2 / (r^2 + 0.01), linear radiance"),
        (
            "psnr",
            "10 log10(1 / MSE) of tonemapped images, tonemap (x/(1+x))^(1/2.2) clamped to [0,1]",
        ),
        (
            "variance",
            "per-pixel variance across seeds of the denoised images, averaged; relative: divided by r^2 + 0.01 per pixel",
        ),
        (
            "degenerate",
            "a learned output with a non-finite pixel or a SMAPE above the noisy input's on the same image",
        ),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect()
}

fn slug(name: &str) -> String {
    name.chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' })
        .collect()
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

pub fn evaluate(args: &EvalArgs) -> Result<EvalResults> {
    let split = Split::open(&args.data)?;
    let mut runs = Vec::new();
    let mut seen: Vec<PathBuf> = Vec::new();
    for r in &args.runs {
        let canon = std::fs::canonicalize(r).unwrap_or_else(|_| r.clone());
        if seen.contains(&canon) {
            bail!("--run {} is given twice; give each run once", r.display());
        }
        seen.push(canon);
        runs.push(TrainedRun::open(r, args.checkpoint, &args.device)?);
    }
    let names = unique_names(&runs.iter().map(|r| (r.name.clone(), r.dir.clone())).collect::<Vec<_>>());
    let spp = match &args.spp {
        Some(s) => s.clone(),
        None => split.scenes[0].spp_levels(),
    };
    if args.seeds == 0 {
        bail!("--seeds must be >= 1");
    }
    let classical = CrossBilateral::default();
    let mut methods = vec![NOISY.to_string(), CLASSICAL.to_string()];
    let oidn = if args.oidn {
        Some(crate::oidn::Oidn::load(args.oidn_lib.as_deref())?)
    } else {
        None
    };
    if oidn.is_some() {
        methods.extend([OIDN.to_string(), OIDN_PREFILTERED.to_string()]);
    }
    // Rows from here on are the trained runs (the degenerate rule applies to them).
    let first_run = methods.len();
    methods.extend(names.iter().cloned());
    let mut seconds = vec![0f64; methods.len()];
    let mut megapixels = 0f64;
    let total = (split.scenes.len() * spp.len() * args.seeds as usize) as u64;
    let pb = crate::progress::bar(total, "eval");
    let mut records = Vec::new();
    // (method, spp) -> (sum var, sum rel var, count of scenes)
    let mut var_acc: BTreeMap<(usize, u32), (f64, f64, usize)> = BTreeMap::new();
    for scene in &split.scenes {
        let (reference, _) = Frame::load(&scene.reference)?;
        let r = reference.color();
        for &level in &spp {
            let mut outputs: Vec<Vec<Vec<f32>>> = vec![Vec::new(); methods.len()];
            for seed in 0..args.seeds {
                let Some(render) = scene.find(level, seed) else {
                    bail!(
                        "{}: no noisy render at spp {level} seed {seed} (has spp {:?}, seeds {:?}); pass --spp/--seeds the dataset has",
                        scene.dir.display(),
                        scene.spp_levels(),
                        scene.seeds(level)
                    );
                };
                let need_samples = runs.iter().any(|r| r.model.is_sample_based());
                if need_samples && render.samples.is_none() {
                    bail!(
                        "{}: a sample-based run needs the per-sample file {} (render with --samples-spp {level}, or evaluate that run at the spp that has per-sample files)",
                        render.path.display(),
                        crate::dataset::samples_name(level, seed)
                    );
                }
                let mut warnings = Vec::new();
                let input = crate::batch::Render::load(
                    &render.path,
                    if need_samples { render.samples.as_deref() } else { None },
                    &mut warnings,
                )?;
                for w in warnings {
                    pb.println(format!("warning: {w}"));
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
                let noisy_smape = metrics::smape(noisy.color(), r);
                megapixels += (noisy.width * noisy.height) as f64 / 1e6;
                let mut outs = vec![noisy.color().to_vec()];
                let mut timed = |m: usize, f: &mut dyn FnMut() -> Result<Vec<f32>>| -> Result<Vec<f32>> {
                    let t = std::time::Instant::now();
                    let out = f()?;
                    seconds[m] += t.elapsed().as_secs_f64();
                    Ok(out)
                };
                outs.push(timed(1, &mut || Ok(classical.apply(noisy)))?);
                if let Some(o) = &oidn {
                    for (i, prefilter) in [false, true].into_iter().enumerate() {
                        outs.push(timed(2 + i, &mut || oidn_denoise(o, noisy, prefilter))?);
                    }
                }
                for (i, run) in runs.iter().enumerate() {
                    check_buffers(noisy, run.config.model.user_decomposition, &render.path)?;
                    let user = run.config.model.user_decomposition;
                    outs.push(timed(first_run + i, &mut || {
                        Ok(denoise_frame(&run.model, &input, user, &args.device, args.tiling)?.image)
                    })?);
                }
                for (m, out) in outs.into_iter().enumerate() {
                    let learned = m >= first_run;
                    let s = metrics::smape(&out, r);
                    let degenerate = if !learned {
                        None
                    } else if out.iter().any(|v| !v.is_finite()) {
                        Some("non-finite pixels".to_string())
                    } else if s > noisy_smape {
                        Some(format!("SMAPE {s:.4} above the noisy input's {noisy_smape:.4}"))
                    } else {
                        None
                    };
                    records.push(Record {
                        method: methods[m].clone(),
                        scene: scene.name.clone(),
                        spp: level,
                        seed,
                        smape: s,
                        relmse: metrics::relmse(&out, r),
                        psnr: metrics::psnr(&out, r),
                        degenerate,
                    });
                    if let Some(dir) = &args.out {
                        if learned {
                            let mut f = Frame::new(noisy.width, noisy.height);
                            f.buffers.insert(crate::channels::Buffer::Color, out.clone());
                            f.save(
                                &dir.join("images")
                                    .join(&scene.name)
                                    .join(format!("{}_spp{level:04}_seed{seed:02}.exr", slug(&methods[m]))),
                            )?;
                        }
                    }
                    outputs[m].push(out);
                }
                pb.inc(1);
            }
            if args.seeds > 1 {
                for (m, outs) in outputs.iter().enumerate() {
                    let (v, rv) = seed_variance(outs, r);
                    let e = var_acc.entry((m, level)).or_insert((0.0, 0.0, 0));
                    e.0 += v;
                    e.1 += rv;
                    e.2 += 1;
                }
            }
            // One strip per scene at the middle spp level, seed 0.
            if let Some(dir) = &args.out {
                if level == spp[spp.len() / 2] {
                    let (w, h) = (reference.width, reference.height);
                    let k = (256 / w.max(h)).max(1);
                    let mut strip = Rgb8::new(w * k * (methods.len() + 1), h * k, [0, 0, 0]);
                    for (m, outs) in outputs.iter().enumerate() {
                        strip.blit(&Rgb8::from_linear(&outs[0], w, h).upscale(k), m * w * k, 0);
                    }
                    strip.blit(&Rgb8::from_linear(r, w, h).upscale(k), methods.len() * w * k, 0);
                    strip.save(&dir.join("images").join(format!("{}_spp{level:04}.png", scene.name)))?;
                }
            }
        }
    }
    pb.finish_and_clear();
    let mut summary = Vec::new();
    for m in &methods {
        for &level in &spp {
            let sel: Vec<&Record> = records
                .iter()
                .filter(|x| &x.method == m && x.spp == level && !(args.exclude_degenerate && x.degenerate.is_some()))
                .collect();
            // No record left (all excluded as degenerate): NaN, printed as n/a, never 0.
            let n = if sel.is_empty() { f64::NAN } else { sel.len() as f64 };
            summary.push(Summary {
                method: m.clone(),
                spp: level,
                smape: sel.iter().map(|x| x.smape).sum::<f64>() / n,
                relmse: sel.iter().map(|x| x.relmse).sum::<f64>() / n,
                psnr: sel.iter().map(|x| x.psnr).sum::<f64>() / n,
                count: sel.len(),
            });
        }
    }
    let variance = var_acc
        .into_iter()
        .map(|((m, level), (v, rv, n))| Variance {
            method: methods[m].clone(),
            spp: level,
            variance: v / n as f64,
            relative_variance: rv / n as f64,
        })
        .collect::<Vec<_>>();
    let degenerate = records.iter().filter(|r| r.degenerate.is_some()).cloned().collect();
    let timing = methods
        .iter()
        .zip(&seconds)
        .skip(1)
        .map(|(m, s)| Timing {
            method: m.clone(),
            seconds_per_megapixel: s / megapixels.max(1e-12),
        })
        .collect();
    let results = EvalResults {
        data: args.data.display().to_string(),
        methods,
        spp,
        seeds: args.seeds,
        checkpoint: format!("{:?}", args.checkpoint).to_lowercase(),
        exclude_degenerate: args.exclude_degenerate,
        definitions: definitions(),
        summary,
        records,
        variance,
        degenerate,
        timing,
        first_run,
        oidn: oidn
            .as_ref()
            .map(|o| format!("Open Image Denoise {} ({})", o.version, o.path.display())),
    };
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        crate::run_dir::write_atomic(&dir.join("results.json"), serde_json::to_string_pretty(&results)?.as_bytes())?;
        write_plots(dir, &results)?;
    }
    Ok(results)
}

/// Per-pixel variance across seeds (population variance), averaged; and relative to r^2+0.01.
pub fn seed_variance(outs: &[Vec<f32>], r: &[f32]) -> (f64, f64) {
    let n = outs.len() as f64;
    let (mut v, mut rv) = (0.0, 0.0);
    for i in 0..r.len() {
        let mean = outs.iter().map(|o| o[i] as f64).sum::<f64>() / n;
        let var = outs.iter().map(|o| (o[i] as f64 - mean).powi(2)).sum::<f64>() / n;
        v += var;
        rv += var / ((r[i] as f64).powi(2) + 0.01);
    }
    (v / r.len() as f64, rv / r.len() as f64)
}

/// The colour of a table row, the same in every plot: the reference rows (noisy input,
/// cross-bilateral, the two OIDN rows) have their own; runs take the rest in order.
pub fn color_for(method: &str, run_index: usize) -> [u8; 3] {
    match method {
        NOISY => crate::plot::COLORS[7],
        CLASSICAL => crate::plot::COLORS[5],
        OIDN => crate::plot::COLORS[6],
        OIDN_PREFILTERED => crate::plot::COLORS[4],
        _ => [
            crate::plot::COLORS[0],
            crate::plot::COLORS[1],
            crate::plot::COLORS[2],
            crate::plot::COLORS[3],
        ][run_index % 4],
    }
}

fn write_plots(dir: &Path, res: &EvalResults) -> Result<()> {
    use crate::plot::{plot, Labels, Series};
    let pts = |m: &str, f: &dyn Fn(&Summary) -> f64| {
        res.summary
            .iter()
            .filter(|s| s.method == m)
            .map(|s| (s.spp as f64, f(s)))
            .collect::<Vec<_>>()
    };
    let draw = |file: &str, points: &[Vec<(f64, f64)>], labels: &Labels| {
        let series: Vec<Series> = points
            .iter()
            .enumerate()
            .map(|(i, p)| Series {
                points: p,
                color: color_for(&res.methods[i], i.saturating_sub(res.first_run)),
                label: &res.methods[i],
            })
            .collect();
        plot(&dir.join(file), &series, true, labels)
    };
    let smape: Vec<Vec<(f64, f64)>> = res.methods.iter().map(|m| pts(m, &|s| s.smape)).collect();
    draw(
        "smape_vs_spp.png",
        &smape,
        &Labels {
            title: "SMAPE vs spp",
            x: "samples per pixel (spp)",
            y: "SMAPE (mean over scenes and seeds)",
        },
    )?;
    if !res.variance.is_empty() {
        let var: Vec<Vec<(f64, f64)>> = res
            .methods
            .iter()
            .map(|m| {
                res.variance
                    .iter()
                    .filter(|v| &v.method == m)
                    .map(|v| (v.spp as f64, v.relative_variance))
                    .collect()
            })
            .collect();
        draw(
            "variance_vs_spp.png",
            &var,
            &Labels {
                title: "multi-seed relative variance",
                x: "samples per pixel (spp)",
                y: "relative variance across seeds",
            },
        )?;
    }
    Ok(())
}

/// Denoise a frame with OIDN: its colour, albedo (black where absent) and normal.
pub fn oidn_denoise(o: &crate::oidn::Oidn, f: &Frame, prefilter: bool) -> Result<Vec<f32>> {
    use crate::channels::Buffer;
    let zeros = vec![0.0; 3 * f.pixels()];
    let albedo = f.get(Buffer::Albedo).unwrap_or(&zeros);
    let normal = f.get(Buffer::Normal).unwrap_or(&zeros);
    o.denoise(f.color(), albedo, normal, f.width, f.height, prefilter)
}

/// A table cell: the value, or "n/a" where there is none (every record excluded).
fn cell(v: f64, prec: usize) -> String {
    if v.is_finite() {
        format!("{v:.prec$}")
    } else {
        "n/a".to_string()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    Table,
    Md,
    Csv,
    Json,
}

/// Render the results in a format.
pub fn format(res: &EvalResults, fmt: Format) -> Result<String> {
    let mut s = String::new();
    match fmt {
        Format::Json => s = serde_json::to_string_pretty(res)?,
        Format::Csv => {
            writeln!(s, "method,scene,spp,seed,smape,relmse,psnr,degenerate")?;
            for r in &res.records {
                writeln!(
                    s,
                    "{},{},{},{},{:.6},{:.6},{:.4},{}",
                    r.method,
                    r.scene,
                    r.spp,
                    r.seed,
                    r.smape,
                    r.relmse,
                    r.psnr,
                    r.degenerate.as_deref().unwrap_or("")
                )?;
            }
        }
        Format::Table | Format::Md => {
            let md = fmt == Format::Md;
            let width = res.methods.iter().map(|m| m.len()).max().unwrap_or(6).max(8);
            let header = |s: &mut String, title: &str| -> std::fmt::Result {
                writeln!(s, "\n{title}")?;
                if md {
                    writeln!(
                        s,
                        "| method | {} |",
                        res.spp.iter().map(|p| format!("{p} spp")).collect::<Vec<_>>().join(" | ")
                    )?;
                    writeln!(s, "|---|{}", "---:|".repeat(res.spp.len()))
                } else {
                    writeln!(
                        s,
                        "{:<width$} {}",
                        "method",
                        res.spp.iter().map(|p| format!("{:>10}", format!("{p} spp"))).collect::<String>()
                    )
                }
            };
            let row = |s: &mut String, name: &str, vals: Vec<f64>, prec: usize| -> std::fmt::Result {
                if md {
                    writeln!(
                        s,
                        "| {name} | {} |",
                        vals.iter().map(|v| cell(*v, prec)).collect::<Vec<_>>().join(" | ")
                    )
                } else {
                    writeln!(
                        s,
                        "{name:<width$} {}",
                        vals.iter().map(|v| format!("{:>10}", cell(*v, prec))).collect::<String>()
                    )
                }
            };
            let get = |m: &str, p: u32| res.summary.iter().find(|x| x.method == m && x.spp == p).unwrap();
            for (title, f, prec) in [
                ("SMAPE (lower is better)", 0usize, 4usize),
                ("relMSE (lower is better)", 1, 4),
                ("PSNR dB (higher is better)", 2, 2),
            ] {
                header(&mut s, title)?;
                for m in &res.methods {
                    let vals = res.spp.iter().map(|&p| {
                        let x = get(m, p);
                        [x.smape, x.relmse, x.psnr][f]
                    });
                    row(&mut s, m, vals.collect(), prec)?;
                }
            }
            // Time per megapixel (one number per row, over every frame of this run).
            writeln!(
                s,
                "\nTime per megapixel on this machine (s/MP, every frame of this run){}",
                if md { "" } else { ":" }
            )?;
            if md {
                writeln!(s, "| method | s/MP |\n|---|---:|")?;
            }
            for t in &res.timing {
                if md {
                    writeln!(s, "| {} | {:.3} |", t.method, t.seconds_per_megapixel)?;
                } else {
                    writeln!(s, "{:<width$} {:>10.3}", t.method, t.seconds_per_megapixel)?;
                }
            }
            if let Some(o) = &res.oidn {
                writeln!(
                    s,
                    "\nOIDN rows: {o}, CPU device, hdr on; prefiltered: albedo and normal denoised by their own RT filters, then cleanAux."
                )?;
            }
            if !res.variance.is_empty() {
                header(
                    &mut s,
                    &format!("Multi-seed relative variance across {} seeds (lower is more stable)", res.seeds),
                )?;
                for m in &res.methods {
                    let vals = res.spp.iter().map(|&p| {
                        res.variance
                            .iter()
                            .find(|v| &v.method == m && v.spp == p)
                            .map(|v| v.relative_variance)
                            .unwrap_or(f64::NAN)
                    });
                    row(&mut s, m, vals.collect(), 6)?;
                }
            }
            // Per-scene SMAPE, averaged over seeds.
            let scenes: Vec<String> = {
                let mut v: Vec<String> = res.records.iter().map(|r| r.scene.clone()).collect();
                v.dedup();
                v.sort();
                v.dedup();
                v
            };
            for scene in &scenes {
                header(&mut s, &format!("SMAPE on {scene}"))?;
                for m in &res.methods {
                    let vals = res.spp.iter().map(|&p| {
                        let sel: Vec<f64> = res
                            .records
                            .iter()
                            .filter(|r| &r.method == m && r.spp == p && &r.scene == scene)
                            .map(|r| r.smape)
                            .collect();
                        sel.iter().sum::<f64>() / sel.len().max(1) as f64
                    });
                    row(&mut s, m, vals.collect(), 4)?;
                }
            }
            writeln!(s)?;
            for (k, v) in &res.definitions {
                writeln!(s, "{}{k}: {v}", if md { "- " } else { "" })?;
            }
            writeln!(
                s,
                "{}means over {} scene(s) x {} seed(s); checkpoint: {}; degenerate outputs: {} ({})",
                if md { "- " } else { "" },
                scenes.len(),
                res.seeds,
                res.checkpoint,
                res.degenerate.len(),
                if res.exclude_degenerate {
                    "excluded from the means"
                } else {
                    "included in the means; --exclude-degenerate drops them"
                }
            )?;
            for d in &res.degenerate {
                writeln!(
                    s,
                    "{}degenerate: {} {} spp {} seed {}: {}",
                    if md { "- " } else { "  " },
                    d.method,
                    d.scene,
                    d.spp,
                    d.seed,
                    d.degenerate.as_deref().unwrap_or("")
                )?;
            }
        }
    }
    Ok(s)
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
