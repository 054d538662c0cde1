//! `decompdn denoise`: its arguments and what it does.

use anyhow::Result;
use std::path::PathBuf;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DenoiseMethod {
    /// Intel Open Image Denoise, RT filter on colour + albedo + normal.
    Oidn,
    /// The same with albedo and normal prefiltered by their own filters (cleanAux).
    OidnPrefiltered,
}

#[derive(clap::Args, Debug)]
pub struct DenoiseCmd {
    /// A run folder (from `decompdn train`); default: the shipped model --model.
    #[arg(long, conflicts_with = "model")]
    run: Option<PathBuf>,
    /// A shipped model of models/ (kpal-c, the default when no --run; kpal-c-albedo for an input
    /// with albedo but no normal or depth, kpal-c-dropout for one without albedo; ours-c2; ours-c4).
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
    /// Write every leaf's noisy component, mask and denoised component here (and, for a model
    /// with a feature prefilter, its albedo and normal as prefiltered.exr).
    #[arg(long)]
    components: Option<PathBuf>,
    /// Write a PNG: noisy | denoised.
    #[arg(long)]
    preview: Option<PathBuf>,
    /// Tile side for large frames (multiple of 4); default: 1024, or 512 for a sample-based
    /// model (S-LD). Each tile's `--overlap` px of context are computed again by its neighbours,
    /// so smaller tiles take longer and larger ones more memory.
    #[arg(long)]
    tile: Option<usize>,
    /// Pixels of context on each side of a tile (multiple of 4); default: the model's
    /// receptive radius, with which tiled output equals whole-frame output.
    #[arg(long)]
    overlap: Option<usize>,
    #[arg(long, value_enum, default_value = "best")]
    checkpoint: crate::run_dir::Checkpoint,
    #[arg(long, value_enum, default_value = "cpu")]
    backend: crate::backend::BackendChoice,
    /// The convolutions' arithmetic: fp32, or bf16 on the AMX tile units or
    /// AVX512-BF16 (fp32 with a notice where the CPU has neither).
    #[arg(long, value_enum, default_value = "fp32")]
    precision: crate::config::Precision,
    /// Combine the model's outputs (per-pixel median) on this many symmetries of the frame: 1 (off), 2 (flip
    /// x), 4 (the flips) or 8 (flips and transposes); each costs one more inference.
    /// Default: the run's inference.ensemble (the shipped KPAL-C models: 8).
    #[arg(long)]
    ensemble: Option<usize>,
}

pub fn run(a: DenoiseCmd) -> Result<()> {
    let DenoiseCmd {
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
        precision,
        ensemble,
    } = a;
    let ensemble = ensemble.map(crate::infer::ensemble::Ensemble::new).transpose()?;
    if method.is_some() && ensemble.is_some_and(|e| e.size() > 1) {
        anyhow::bail!("--ensemble combines a model's outputs; it does not apply to --method (Open Image Denoise)");
    }
    let device = crate::backend::device(backend)?;
    super::use_precision(precision, &device);
    let t = std::time::Instant::now();
    let run_given = run.is_some();
    let run = match (&run, &method) {
        (Some(r), _) => r.clone(),
        (None, Some(_)) => PathBuf::new(),
        (None, None) => crate::run_dir::shipped::find(model.as_deref().unwrap_or(crate::run_dir::shipped::DEFAULT))?,
    };
    // The default model gives way to a feature-dropout model for inputs without features.
    let fallback = match (&run_given, &model, &method) {
        (false, None, None) => crate::run_dir::shipped::STAND_INS
            .iter()
            .filter_map(|s| crate::run_dir::shipped::find(s.name).ok().map(|p| (p, s.needs_albedo)))
            .collect(),
        _ => Vec::new(),
    };
    let args = crate::infer::denoise::DenoiseArgs {
        run,
        fallback,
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
        ensemble,
        oidn: method.map(|m| (m == DenoiseMethod::OidnPrefiltered, oidn_lib.clone())),
        device,
    };
    let (w, h) = crate::infer::denoise::denoise(&args)?;
    println!(
        "denoised {w}x{h} into {} in {:.2} s, peak memory {}",
        output.display(),
        t.elapsed().as_secs_f64(),
        crate::infer::denoise::peak_memory_mib()
            .map(|m| format!("{m:.0} MiB"))
            .unwrap_or_else(|| "unknown".into())
    );
    Ok(())
}
