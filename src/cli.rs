//! Command-line interface (clap derive). `main` parses, calls [`run`], prints the error chain.

use crate::config::Config;
use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "decompdn",
    version,
    about = "Train, evaluate and run neural denoisers for Monte Carlo renderings (Deep Compositional Denoising, EGSR 2021, and baselines)"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Train a method from a TOML config (no --data: the built-in procedural dataset).
    Train {
        /// The method's config; with --resume optional (the run's own config.toml is used).
        #[arg(long, required_unless_present = "resume")]
        config: Option<PathBuf>,
        #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
        sets: Vec<String>,
        /// Dataset folder (overrides data.path of the config).
        #[arg(long)]
        data: Option<PathBuf>,
        /// Run folder (default: runs/<config file name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Continue the run in --out from its last checkpoint.
        #[arg(long)]
        resume: bool,
        /// Stop after this many completed steps, leaving a run that --resume continues.
        #[arg(long)]
        until: Option<usize>,
        /// Wall-clock budget in minutes (sets train.max_minutes).
        #[arg(long)]
        max_minutes: Option<f64>,
        #[arg(long, value_enum, default_value = "cpu")]
        backend: crate::backend::BackendChoice,
        /// Data-parallel training over this many devices of --backend (wgpu: the first N
        /// discrete GPUs); the batch is split evenly, gradients are summed on the first device.
        #[arg(long, default_value_t = 1)]
        devices: usize,
    },
    /// Score runs on a test split: SMAPE/relMSE/PSNR tables, multi-seed variance, plots, images.
    Eval {
        /// A dataset split folder, e.g. DATA/test.
        #[arg(long)]
        data: PathBuf,
        /// Run folders (repeatable).
        #[arg(long = "run", required = true)]
        runs: Vec<PathBuf>,
        /// spp levels (default: all the split has).
        #[arg(long, value_delimiter = ',')]
        spp: Option<Vec<u32>>,
        /// Seeds per spp level; > 1 adds the multi-seed variance study.
        #[arg(long, default_value_t = 1)]
        seeds: u32,
        #[arg(long, value_enum, default_value = "table")]
        format: crate::eval::Format,
        /// Folder for results.json, plots, denoised EXRs and PNG strips.
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long, value_enum, default_value = "best")]
        checkpoint: crate::run_dir::Checkpoint,
        /// Leave degenerate outputs out of the means.
        #[arg(long)]
        exclude_degenerate: bool,
        /// Add Intel Open Image Denoise rows (colour + albedo + normal, and with prefiltered
        /// auxiliaries); the library is loaded at run time (see --oidn-lib).
        #[arg(long)]
        oidn: bool,
        /// libOpenImageDenoise.so.2 to load (default: $OIDN_LIBRARY, else pyoidn's in the active Python).
        #[arg(long)]
        oidn_lib: Option<PathBuf>,
        #[arg(long, value_enum, default_value = "cpu")]
        backend: crate::backend::BackendChoice,
    },
    /// Denoise one frame (a multi-layer EXR, or OIDN-style NAME.hdr.exr + .alb/.nrm files).
    Denoise {
        /// A run folder (from `decompdn train`); default: the shipped model --model.
        #[arg(long, conflicts_with = "model")]
        run: Option<PathBuf>,
        /// A shipped model of models/ (ours-c4, ours-c2, kpal-c); the default when no --run.
        #[arg(long)]
        model: Option<String>,
        /// `oidn` or `oidn-prefiltered`: denoise with Intel Open Image Denoise instead of a
        /// model (same inputs; needs albedo and normal).
        #[arg(long, conflicts_with_all = ["run", "model"])]
        method: Option<DenoiseMethod>,
        /// libOpenImageDenoise.so.2 for --method oidn (default: $OIDN_LIBRARY, else pyoidn's).
        #[arg(long)]
        oidn_lib: Option<PathBuf>,
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        output: PathBuf,
        #[arg(long)]
        albedo: Option<PathBuf>,
        #[arg(long)]
        normal: Option<PathBuf>,
        #[arg(long)]
        depth: Option<PathBuf>,
        /// Per-sample file of the input, for sample-based runs (default: INPUT.samples.exr).
        #[arg(long)]
        samples: Option<PathBuf>,
        /// Write every leaf's noisy component, mask and denoised component here.
        #[arg(long)]
        components: Option<PathBuf>,
        /// Write a PNG: noisy | denoised.
        #[arg(long)]
        preview: Option<PathBuf>,
        /// Tile side for large frames (multiple of 4).
        #[arg(long, default_value_t = 512)]
        tile: usize,
        /// Pixels of context on each side of a tile (multiple of 4); default: the model's
        /// receptive radius, with which tiled output equals whole-frame output.
        #[arg(long)]
        overlap: Option<usize>,
        #[arg(long, value_enum, default_value = "best")]
        checkpoint: crate::run_dir::Checkpoint,
        #[arg(long, value_enum, default_value = "cpu")]
        backend: crate::backend::BackendChoice,
    },
    /// Print every module of a config's model with its parameter count.
    Model {
        #[arg(long)]
        config: PathBuf,
        #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
        sets: Vec<String>,
    },
    /// Render a procedural dataset (train/val/test scenes, references, noisy renders, per-sample files).
    Render(RenderArgs),
    /// Describe an EXR file (size, channels with min/max/mean, NaN/Inf counts) or a dataset folder.
    Inspect {
        /// An .exr file, a dataset folder, or one split folder of a dataset.
        path: PathBuf,
        /// For an .exr file: also write its colour, tonemapped, as a PNG (x/(1+x), gamma 2.2).
        #[arg(long)]
        png: Option<PathBuf>,
    },
    /// Plot training loss (smoothed) and validation SMAPE of one or more runs into one PNG.
    Curves {
        /// Run folders (repeatable).
        #[arg(long = "run", required = true)]
        runs: Vec<PathBuf>,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
        /// Moving-average window of the training loss, in logged rows.
        #[arg(long, default_value_t = 5)]
        smooth: usize,
    },
    /// Print the fully resolved config (defaults, then the file, then --set overrides).
    Config {
        #[arg(long)]
        config: PathBuf,
        /// Override a key: --set train.steps=2 (repeatable).
        #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
        sets: Vec<String>,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DenoiseMethod {
    /// Intel Open Image Denoise, RT filter on colour + albedo + normal.
    Oidn,
    /// The same with albedo and normal prefiltered by their own filters (cleanAux).
    OidnPrefiltered,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// A few 16x16 scenes (seconds): for tests.
    Tiny,
    /// The built-in training dataset (what `train` renders when no --data is given).
    Default,
    /// 128x128, 4096 spp references.
    Full,
    /// Training data at scale: 256 train scenes of 96x96 from seven families, 2 seeds.
    Large,
}

#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// Output dataset folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Start from a preset; explicit flags override its values.
    #[arg(long, value_enum, default_value = "full")]
    pub preset: Preset,
    #[arg(long)]
    pub train: Option<usize>,
    #[arg(long)]
    pub val: Option<usize>,
    #[arg(long)]
    pub test: Option<usize>,
    /// Image side in pixels (square images).
    #[arg(long)]
    pub size: Option<usize>,
    /// Noisy spp levels, comma separated.
    #[arg(long, value_delimiter = ',')]
    pub spp: Option<Vec<u32>>,
    /// Independent noisy renders per spp level in the test split.
    #[arg(long)]
    pub seeds: Option<u32>,
    /// Independent noisy renders per spp level in train and val.
    #[arg(long)]
    pub train_seeds: Option<u32>,
    /// Samples per pixel of the references.
    #[arg(long)]
    pub ref_spp: Option<u32>,
    /// spp of the renders that also get per-sample files (0: none).
    #[arg(long)]
    pub samples_spp: Option<u32>,
    /// Per-sample files in the test split at every spp level (true|false; presets default/full: true).
    #[arg(long)]
    pub test_samples_all: Option<bool>,
    /// Master seed of the scene generator and all random streams.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Scene families of train and val, comma separated (objects, field, room, glass, metals,
    /// interior, outdoor); the test split adds the held-out motion-grid.
    #[arg(long, value_delimiter = ',')]
    pub families: Option<Vec<String>>,
    /// spp of the val and test references (default: --ref-spp; preset large: 2048).
    #[arg(long)]
    pub eval_ref_spp: Option<u32>,
}

impl RenderArgs {
    pub fn spec(&self) -> crate::render::RenderSpec {
        use crate::render::RenderSpec;
        let mut s = match self.preset {
            Preset::Tiny => RenderSpec::tiny(),
            Preset::Default => RenderSpec::default_dataset(),
            Preset::Full => RenderSpec::full(),
            Preset::Large => RenderSpec::large(),
        };
        macro_rules! over {
            ($($f:ident => $g:ident),*) => { $(if let Some(v) = self.$f.clone() { s.$g = v; })* };
        }
        over!(train => train, val => val, test => test, size => size, spp => spp, seeds => test_seeds,
              train_seeds => train_seeds, ref_spp => ref_spp, samples_spp => samples_spp, test_samples_all => test_samples_all, seed => seed,
              families => families);
        if self.eval_ref_spp.is_some() {
            s.eval_ref_spp = self.eval_ref_spp;
        }
        s
    }
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Render(args) => {
            let spec = args.spec();
            let t = std::time::Instant::now();
            crate::render::render_dataset(&args.out, &spec, false)?;
            let secs = t.elapsed().as_secs_f64();
            println!(
                "rendered {} scenes into {} in {:.1} s ({:.2} M paths/s)",
                spec.scenes().len(),
                args.out.display(),
                secs,
                spec.total_paths() as f64 / secs / 1e6
            );
        }
        Command::Curves { runs, out, smooth } => {
            print!("{}", crate::curves::curves(&runs, &out, smooth)?);
            println!("wrote {}", out.display());
        }
        Command::Inspect { path, png } => {
            print!("{}", crate::inspect::inspect(&path)?);
            if let Some(out) = png {
                let (f, _) = crate::frame::Frame::load(&path)?;
                crate::png_out::Rgb8::from_linear(f.color(), f.width, f.height).save(&out)?;
                println!("wrote {}", out.display());
            }
        }
        Command::Train {
            config,
            mut sets,
            data,
            out,
            resume,
            until,
            max_minutes,
            backend,
            devices,
        } => {
            if let Some(m) = max_minutes {
                sets.push(format!("train.max_minutes={m}"));
            }
            let out = match (&out, &config) {
                (Some(o), _) => o.clone(),
                (None, Some(c)) => PathBuf::from("runs").join(c.file_stem().unwrap_or_default()),
                (None, None) => anyhow::bail!("--resume without --config needs --out RUN (the run folder to continue)"),
            };
            let cfg = match &config {
                Some(c) => Config::load(c, &sets)?,
                // --resume alone: the run's own config, with any (safe) --set on top.
                None => {
                    let stored = out.join("config.toml");
                    let text = std::fs::read_to_string(&stored)
                        .map_err(|e| anyhow::anyhow!("{}: cannot read the run's config ({e}); is --out a run folder?", stored.display()))?;
                    Config::from_str_with(&text, &stored.display().to_string(), &sets)?
                }
            };
            let devices = crate::backend::devices(backend, devices)?;
            let name = cfg.method_name();
            let report = crate::train::train(crate::train::TrainArgs {
                config: cfg,
                data,
                out: out.clone(),
                resume,
                until,
                device: devices[0].clone(),
                extra_devices: devices[1..].to_vec(),
                quiet: false,
            })?;
            println!(
                "{name}: {} steps in {:.1} s; run folder {}{}",
                report.steps,
                report.seconds,
                out.display(),
                match &report.stopped {
                    Some(r) if r == "time budget" => format!(
                        " (stopped: time budget; `decompdn train --out {} --resume --max-minutes M` with a larger M goes on)",
                        out.display()
                    ),
                    Some(r) => format!(" (stopped: {r}; `decompdn train --out {} --resume` continues)", out.display()),
                    None => String::new(),
                }
            );
            if let Some(v) = report.final_val {
                println!(
                    "validation SMAPE: model {v:.4} (best {:.4}), noisy input {:.4}",
                    report.best_val.unwrap_or(v),
                    report.noisy_val
                );
            }
            if report.skipped > 0 {
                println!("{} steps were skipped for a non-finite loss or gradient", report.skipped);
            }
        }
        Command::Eval {
            data,
            oidn,
            oidn_lib,
            runs,
            spp,
            seeds,
            format,
            out,
            checkpoint,
            exclude_degenerate,
            backend,
        } => {
            let args = crate::eval::EvalArgs {
                data,
                runs,
                spp,
                seeds,
                checkpoint,
                exclude_degenerate,
                out: out.clone(),
                tiling: None,
                device: crate::backend::device(backend)?,
                oidn,
                oidn_lib,
            };
            let res = crate::eval::evaluate(&args)?;
            print!("{}", crate::eval::format(&res, format)?);
            if let Some(o) = out {
                eprintln!("wrote results.json, plots and images to {}", o.display());
            }
        }
        Command::Denoise {
            run,
            model,
            method,
            oidn_lib,
            input,
            output,
            albedo,
            normal,
            depth,
            samples,
            components,
            preview,
            tile,
            overlap,
            checkpoint,
            backend,
        } => {
            let t = std::time::Instant::now();
            let run = match (&run, &method) {
                (Some(r), _) => r.clone(),
                (None, Some(_)) => PathBuf::new(),
                (None, None) => crate::run_dir::shipped::find(model.as_deref().unwrap_or(crate::run_dir::shipped::DEFAULT))?,
            };
            let args = crate::denoise::DenoiseArgs {
                run,
                checkpoint,
                input,
                output: output.clone(),
                albedo,
                normal,
                depth,
                samples,
                components,
                preview,
                tile,
                overlap,
                oidn: method.map(|m| (m == DenoiseMethod::OidnPrefiltered, oidn_lib.clone())),
                device: crate::backend::device(backend)?,
            };
            let (w, h) = crate::denoise::denoise(&args)?;
            println!(
                "denoised {w}x{h} into {} in {:.2} s, peak memory {}",
                output.display(),
                t.elapsed().as_secs_f64(),
                crate::denoise::peak_memory_mib()
                    .map(|m| format!("{m:.0} MiB"))
                    .unwrap_or_else(|| "unknown".into())
            );
        }
        Command::Model { config, sets } => {
            let cfg = Config::load(&config, &sets)?;
            let model = crate::model::Denoiser::new(&cfg.model, &crate::backend::cpu())?;
            println!("{} ({}), width {}", cfg.method_name(), config.display(), cfg.model.width);
            let mut total = 0;
            for (name, n) in model.parts() {
                println!("  {name:<48} {n:>12}");
                total += n;
            }
            println!("  {:<48} {:>12}", "total", total);
        }
        Command::Config { config, sets } => {
            let c = Config::load(&config, &sets)?;
            println!("# resolved config of {} ({})", config.display(), c.method_name());
            print!("{}", c.to_toml());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn cli_is_well_formed() {
        use clap::CommandFactory;
        super::Cli::command().debug_assert();
    }
}
