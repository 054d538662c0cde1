//! `decompdn train`: one loop for every method (Adam, schedules, the variance penalty's
//! schedule, validation, best/last checkpoints, exact resume, a time budget, CSV log and loss
//! plot). The loop is `trainer`; one optimizer step is `step`.

pub mod adam;
pub mod budget;
pub mod health;
pub mod log;
pub mod probe;
pub mod schedule;
pub mod session;
pub mod step;
pub mod trainer;
pub mod validate;

use crate::config::Config;
use crate::data::sampler::{resolve_dataset, TrainData};
use anyhow::{bail, Context, Result};
use burn::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

pub use schedule::{learning_rate, penalty_weight};
pub use step::{clip_gradients, split_even, train_step};
pub use validate::validate;

pub struct TrainArgs {
    pub config: Config,
    pub data: Option<PathBuf>,
    pub out: PathBuf,
    pub resume: bool,
    /// Stop after this many completed steps (a resumable partial run).
    pub until: Option<usize>,
    pub device: Device,
    /// Further devices for data-parallel training: each step's batch is split evenly over
    /// `device` and these, every replica runs forward and backward on its share, and the
    /// gradients are summed on `device` for one optimizer step. Empty: one device.
    pub extra_devices: Vec<Device>,
    pub quiet: bool,
}

/// Train (or resume) the run in `args.out`.
pub fn train(args: TrainArgs) -> Result<TrainReport> {
    let run = &args.out;
    let session = session::open(run, &args.config, args.data.as_deref(), args.resume)?;
    let cfg = &session.config;
    budget::check_clock(cfg.train.budget_clock)?;
    if cfg.train.budget_clock == crate::config::BudgetClock::Cpu {
        // A CPU-time budget counts every thread's time: it must buy steps, not the spare
        // thread's spinning between them.
        crate::pool::wait_passively();
    }
    let (precision, notice) = crate::ops::precision::select_for(cfg.train.precision, &args.device);
    if let Some(notice) = notice {
        eprintln!("{notice}");
    } else if precision == crate::config::Precision::Bf16 && !args.quiet {
        let unit = crate::ops::precision::bf16_unit_name();
        eprintln!("precision: bf16 convolutions on {unit} (f32 sums, weights and optimizer)");
    }
    std::fs::create_dir_all(run).with_context(|| format!("creating {}", run.display()))?;
    // The resolved config first: the run folder is self-contained from its first moment.
    crate::run_dir::write_atomic(&run.join("config.toml"), cfg.to_toml().as_bytes())?;
    // Resolved before the data is loaded (or rendered): a wrong folder fails at once.
    let init = match (&cfg.train.init_from, &session.resumed) {
        (Some(from), None) => Some(trainer::init_weights(from, cfg)?),
        _ => None,
    };
    let data = load_data(cfg, session.data.as_deref())?;
    let mut t = trainer::Trainer::start(&args, cfg, &data, session.resumed, init.as_ref())?;
    while !t.done() {
        t.step()?;
        let validated = if t.validation_due() { Some(t.validate()?) } else { None };
        t.log(validated)?;
        let stopped = t.stop_reason();
        t.checkpoint_if_due(stopped)?;
        if stopped.is_some() {
            break;
        }
    }
    t.finish()
}

pub struct TrainReport {
    pub steps: usize,
    pub final_val: Option<f64>,
    pub noisy_val: f64,
    pub best_val: Option<f64>,
    pub skipped: usize,
    pub seconds: f64,
    /// Why training stopped before its configured steps, if it did.
    pub stopped: Option<String>,
}

/// Set by SIGINT/SIGTERM: the loop finishes its step, writes a checkpoint and stops.
pub(crate) fn interrupt_flag() -> Arc<AtomicBool> {
    static FLAG: std::sync::OnceLock<Arc<AtomicBool>> = std::sync::OnceLock::new();
    FLAG.get_or_init(|| {
        let flag = Arc::new(AtomicBool::new(false));
        for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            // A second signal while the checkpoint is written ends the process at once (the
            // checkpoint's files are atomic, so the previous one stays loadable).
            let _ = signal_hook::flag::register_conditional_shutdown(sig, 130, Arc::clone(&flag));
            let _ = signal_hook::flag::register(sig, Arc::clone(&flag));
        }
        flag
    })
    .clone()
}

/// The training data of a run, loaded and checked against the config.
pub struct Data {
    pub train: TrainData,
    pub val: TrainData,
}

fn load_data(cfg: &Config, data: Option<&Path>) -> Result<Data> {
    let ds = resolve_dataset(data, cfg)?;
    let mut warnings = Vec::new();
    let sample_based = cfg.model.method == crate::config::MethodKind::Sld;
    let user = cfg.model.user_decomposition;
    let train = TrainData::load(&ds, "train", &cfg.data.spp, None, user, sample_based, &mut warnings)?;
    let val = TrainData::load(&ds, "val", &[cfg.data.val_spp], Some(1), user, sample_based, &mut warnings)?;
    for w in warnings.iter().take(10) {
        eprintln!("warning: {w}");
    }
    if cfg.trains_prefilter_towards_references() {
        // The prefilter's loss needs every training reference's features (validation only
        // reports its feature error where the references have them). `TrainData::load` keeps
        // the split's scene order.
        for (scene, loaded) in ds.split("train")?.scenes.iter().zip(&train.scenes) {
            for b in [crate::io::channels::Buffer::Albedo, crate::io::channels::Buffer::Normal] {
                if loaded.reference.get(b).is_none() {
                    bail!(
                        "{}: model.feature_prefilter trains towards the reference's {} ({}), which this reference lacks; render the references with it, or remove model.feature_prefilter",
                        scene.reference.display(),
                        b.name(),
                        b.channel_names().join(", ")
                    );
                }
            }
        }
    }
    if cfg.train.specular_albedo_zero > 0.0 {
        // The augmentation finds specular surfaces in the reference's specular buffer.
        for (scene, loaded) in ds.split("train")?.scenes.iter().zip(&train.scenes) {
            if loaded.reference.get(crate::io::channels::Buffer::Specular).is_none() {
                bail!(
                    "{}: train.specular_albedo_zero finds specular surfaces in the reference's specular buffer ({}), which this reference lacks; render the references with it, or set train.specular_albedo_zero = 0",
                    scene.reference.display(),
                    crate::io::channels::Buffer::Specular.channel_names().join(", ")
                );
            }
        }
    }
    if train.min_size() < cfg.train.patch_size {
        bail!(
            "train.patch_size = {} is larger than the smallest training image ({} px); lower it (--set train.patch_size=N, a multiple of 4)",
            cfg.train.patch_size,
            train.min_size()
        );
    }
    Ok(Data { train, val })
}

/// A tiny Ours-C2 config (100 steps, width 4) with `--set` overrides, for the unit tests.
#[cfg(test)]
pub(crate) fn test_config(sets: &[&str]) -> Config {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Config::from_str_with(
        "[model]\nmethod = \"ours\"\ncomponents = 2\nwidth = 4\n[train]\nsteps = 100\npatch_size = 16\n",
        "t",
        &sets,
    )
    .unwrap()
}
