//! Command-line interface (clap derive). `main` parses, calls [`run`], prints the error chain.

use crate::config::Config;
use anyhow::Result;
use clap::{Parser, Subcommand};

pub mod denoise;
pub mod eval;
pub mod inspect;
pub mod train;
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
    Train(train::TrainCmd),
    /// Score runs on a test split: SMAPE/relMSE/PSNR tables, multi-seed variance, plots, images.
    Eval(eval::EvalCmd),
    /// Denoise one frame (a multi-layer EXR, or OIDN-style NAME.hdr.exr + .alb/.nrm files).
    Denoise(denoise::DenoiseCmd),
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

/// Sets this process's convolution precision for inference (`--precision`), with the notice
/// when the CPU cannot run the one asked for.
fn use_precision(p: crate::config::Precision, device: &burn::tensor::Device) {
    if let (_, Some(notice)) = crate::ops::precision::select_for(p, device) {
        eprintln!("{notice}");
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
            print!("{}", crate::eval::curves::curves(&runs, &out, smooth)?);
            println!("wrote {}", out.display());
        }
        Command::Inspect { path, png } => {
            print!("{}", crate::cli::inspect::inspect(&path)?);
            if let Some(out) = png {
                let (f, _) = crate::io::frame::Frame::load(&path)?;
                crate::io::png::Rgb8::from_linear(f.color(), f.width, f.height).save(&out)?;
                println!("wrote {}", out.display());
            }
        }
        Command::Train(a) => train::run(a)?,
        Command::Eval(a) => eval::run(a)?,
        Command::Denoise(a) => denoise::run(a)?,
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
