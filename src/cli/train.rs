//! `decompdn train`: its arguments and what it does.

use crate::config::Config;
use anyhow::Result;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct TrainCmd {
    /// The method's config; with --resume optional (the run's own config.toml is used).
    #[arg(long, required_unless_present = "resume")]
    config: Option<PathBuf>,
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    sets: Vec<String>,
    /// Dataset folder (overrides data.path of the config).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Run folder (default: runs/NAME, NAME being the config file's name without .toml).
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
    /// The convolutions' arithmetic (sets train.precision): fp32, or bf16 on the AMX tile
    /// units or AVX512-BF16 (fp32 with a notice where the CPU has neither).
    #[arg(long, value_enum)]
    precision: Option<crate::config::Precision>,
    #[arg(long, value_enum, default_value = "cpu")]
    backend: crate::backend::BackendChoice,
    /// Data-parallel training over this many devices of --backend (wgpu: the first N
    /// discrete GPUs); the batch is split evenly, gradients are summed on the first device.
    #[arg(long, default_value_t = 1)]
    devices: usize,
}

pub fn run(a: TrainCmd) -> Result<()> {
    let TrainCmd {
        config,
        mut sets,
        data,
        out,
        resume,
        until,
        max_minutes,
        precision,
        backend,
        devices,
    } = a;
    if let Some(m) = max_minutes {
        sets.push(format!("train.max_minutes={m}"));
    }
    if let Some(p) = precision {
        sets.push(format!("train.precision=\"{}\"", p.name()));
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
    Ok(())
}
