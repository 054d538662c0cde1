//! `decompdn eval`: its arguments and what it does.

use anyhow::Result;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct EvalCmd {
    /// A dataset split folder, e.g. DATA/test.
    #[arg(long)]
    data: PathBuf,
    /// Run folders (repeatable; none: only the baseline rows, noisy input, cross-bilateral and --oidn).
    #[arg(long = "run")]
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
    /// Multiply the radiance of every noisy render and its reference by this factor before
    /// denoising and scoring (0.01 or 100: frames far darker or brighter than the training
    /// data); the table's footer says so.
    #[arg(long, default_value_t = 1.0)]
    exposure: f32,
    #[arg(long, value_enum, default_value = "cpu")]
    backend: crate::backend::BackendChoice,
    /// The convolutions' arithmetic: fp32, or bf16 on the AMX tile units or
    /// AVX512-BF16 (fp32 with a notice where the CPU has neither).
    #[arg(long, value_enum, default_value = "fp32")]
    precision: crate::config::Precision,
    /// Combine each trained run's outputs (per-pixel median) on this many symmetries of the frame: 1 (off), 2
    /// (flip x), 4 (the flips) or 8 (flips and transposes); each costs one more inference.
    /// A list (1,8) gives each run a row per size. Default: each run's inference.ensemble.
    #[arg(long, value_delimiter = ',')]
    ensemble: Option<Vec<usize>>,
}

pub fn run(a: EvalCmd) -> Result<()> {
    let EvalCmd {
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
        exposure,
        backend,
        precision,
        ensemble,
    } = a;
    let ensembles = ensemble.map(|e| crate::infer::ensemble::Ensemble::list(&e)).transpose()?;
    if ensembles.is_some() && runs.is_empty() {
        anyhow::bail!("--ensemble combines trained runs' outputs; give the runs with --run");
    }
    let device = crate::backend::device(backend)?;
    super::use_precision(precision, &device);
    let args = crate::eval::EvalArgs {
        data,
        runs,
        spp,
        seeds,
        checkpoint,
        exclude_degenerate,
        out: out.clone(),
        tiling: None,
        device,
        oidn,
        oidn_lib,
        exposure,
        ensembles,
    };
    let res = crate::eval::evaluate(&args)?;
    print!("{}", crate::eval::format(&res, format)?);
    if let Some(o) = out {
        eprintln!("wrote results.json, plots and images to {}", o.display());
    }
    Ok(())
}
