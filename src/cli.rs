//! Command-line interface (clap derive). `main` parses, calls [`run`], prints the error chain.

use crate::config::Config;
use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(name = "decompdn", version, about = "Train, evaluate and run neural denoisers for Monte Carlo renderings (Deep Compositional Denoising, EGSR 2021, and baselines)")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Render a procedural dataset (train/val/test scenes, references, noisy renders, per-sample files).
    Render(RenderArgs),
    /// Describe an EXR file (size, channels with min/max/mean, NaN/Inf counts) or a dataset folder.
    Inspect {
        /// An .exr file, a dataset folder, or one split folder of a dataset.
        path: PathBuf,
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
    /// Master seed of the scene generator and all random streams.
    #[arg(long)]
    pub seed: Option<u64>,
}

impl RenderArgs {
    pub fn spec(&self) -> crate::render::RenderSpec {
        use crate::render::RenderSpec;
        let mut s = match self.preset {
            Preset::Tiny => RenderSpec::tiny(),
            Preset::Default => RenderSpec::default_dataset(),
            Preset::Full => RenderSpec::full(),
        };
        macro_rules! over {
            ($($f:ident => $g:ident),*) => { $(if let Some(v) = self.$f.clone() { s.$g = v; })* };
        }
        over!(train => train, val => val, test => test, size => size, spp => spp, seeds => test_seeds,
              train_seeds => train_seeds, ref_spp => ref_spp, samples_spp => samples_spp, seed => seed);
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
        Command::Inspect { path } => {
            print!("{}", crate::inspect::inspect(&path)?);
        }
        Command::Config { config, sets } => {
            let c = Config::load(&config, &sets)?;
            println!("# resolved config of {} ({})", config.display(), c.method_name());
            print!("{}", c.to_toml());
        }
    }
    Ok(())
}
