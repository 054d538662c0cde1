//! Checkpoints and their pointer files. A checkpoint (or the best weights) is written into a
//! new folder; the pointer (`last.json`, `best.json`) is replaced only once the folder is
//! complete, and older folders are removed after. Killing the process at any moment leaves
//! the previous pointer naming a complete folder.

use super::write_atomic;
use crate::model::Denoiser;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// What a checkpoint knows besides the weights (`last.json`, `best.json`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
pub struct TrainState {
    /// Steps completed.
    pub step: usize,
    /// Best validation SMAPE so far and its step.
    pub best_val: Option<f64>,
    pub best_step: Option<usize>,
    /// Steps skipped because the loss or a gradient was not finite.
    pub skipped: usize,
    /// Wall-clock seconds of training so far.
    pub elapsed_s: f64,
    /// CPU seconds of training so far (all threads; `train.budget_clock = "cpu"`). Absent in
    /// run folders written before it was recorded: 0.
    #[serde(default)]
    pub cpu_s: f64,
    /// Folder of this checkpoint, relative to the run folder.
    pub dir: String,
    /// Why training stopped before `train.steps`, when it did: "until", "time budget",
    /// "interrupted".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stopped: Option<String>,
    /// Under a time budget (`train.max_minutes`): the step count fixed from the measured speed
    /// at the first validation; the schedule applies to it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub planned_steps: Option<usize>,
}

pub fn read_state(path: &Path) -> Result<TrainState> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not a decompdn checkpoint pointer", path.display()))
}

pub fn ckpt_dir(run: &Path, step: usize) -> PathBuf {
    run.join(format!("ckpt-{step:08}"))
}

fn save_model(model: &Denoiser, path: &Path) -> Result<()> {
    let tmp = path.with_extension("bpk.tmp");
    model.save_weights(&tmp)?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {}", tmp.display()))
}

/// Write weights and optimizer state into a new folder `run/name` (via `name.part`).
fn write_folder(run: &Path, name: &str, model: &Denoiser, optim: &burn::optim::ModuleOptimizer) -> Result<()> {
    let dir = run.join(name);
    let tmp = run.join(format!("{name}.part"));
    for d in [&dir, &tmp] {
        if d.exists() {
            std::fs::remove_dir_all(d).with_context(|| format!("removing {}", d.display()))?;
        }
    }
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    save_model(model, &tmp.join("model.bpk"))?;
    optim
        .save(tmp.join("optim.bpk"))
        .map_err(|e| anyhow::anyhow!("writing optimizer state in {}: {e:?}", tmp.display()))?;
    std::fs::rename(&tmp, &dir).with_context(|| format!("renaming {} to {}", tmp.display(), dir.display()))
}

/// Remove folders starting with `prefix` other than `keep` (older or half-written ones).
fn prune(run: &Path, prefix: &str, keep: &str) -> Result<()> {
    for e in std::fs::read_dir(run).with_context(|| format!("listing {}", run.display()))? {
        let e = e?;
        let name = e.file_name().to_string_lossy().to_string();
        if name.starts_with(prefix) && name != keep && e.file_type()?.is_dir() {
            std::fs::remove_dir_all(e.path()).with_context(|| format!("removing {}", e.path().display()))?;
        }
    }
    Ok(())
}

/// Write the last checkpoint (`ckpt-NNNNNNNN/`, `last.json`).
pub fn save_checkpoint(run: &Path, model: &Denoiser, optim: &burn::optim::ModuleOptimizer, state: &mut TrainState) -> Result<()> {
    let name = ckpt_dir(run, state.step).file_name().unwrap().to_string_lossy().to_string();
    write_folder(run, &name, model, optim)?;
    state.dir = name;
    write_atomic(&run.join("last.json"), serde_json::to_string_pretty(state)?.as_bytes())?;
    prune(run, "ckpt-", &state.dir)
}

/// Write the best weights as a whole: a complete `best.tmp/` (weights, Adam state and its own
/// `state.json`) is renamed into place as `best/` (the previous one moved aside to `best.old/`
/// first and removed after), then `best.json` is replaced. A kill at any moment leaves one
/// complete folder whose `state.json` says what it holds.
pub fn save_best(run: &Path, model: &Denoiser, optim: &burn::optim::ModuleOptimizer, state: &TrainState) -> Result<()> {
    let best = TrainState {
        dir: "best".into(),
        ..state.clone()
    };
    let json = serde_json::to_string_pretty(&best)?;
    write_folder(run, "best.tmp", model, optim)?;
    let tmp = run.join("best.tmp");
    write_atomic(&tmp.join("state.json"), json.as_bytes())?;
    let (dir, old) = (run.join("best"), run.join("best.old"));
    if dir.exists() {
        if old.exists() {
            std::fs::remove_dir_all(&old).with_context(|| format!("removing {}", old.display()))?;
        }
        std::fs::rename(&dir, &old).with_context(|| format!("renaming {} to {}", dir.display(), old.display()))?;
    }
    std::fs::rename(&tmp, &dir).with_context(|| format!("renaming {} to {}", tmp.display(), dir.display()))?;
    write_atomic(&run.join("best.json"), json.as_bytes())?;
    if old.exists() {
        std::fs::remove_dir_all(&old).with_context(|| format!("removing {}", old.display()))?;
    }
    Ok(())
}

/// The folder of the best weights: `best/`, or `best.old/` when a kill came between the two
/// renames of [`save_best`].
pub fn best_dir(run: &Path) -> PathBuf {
    let dir = run.join("best");
    let old = run.join("best.old");
    if !dir.join("model.bpk").exists() && old.join("model.bpk").exists() {
        return old;
    }
    dir
}
