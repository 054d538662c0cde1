//! Checkpoints: every file is written to a temporary name and renamed, and the pointer file
//! `last.json` is replaced only after the checkpoint it names is complete, so killing the
//! process at any moment leaves the previous checkpoint loadable.
//!
//! Layout of a run folder:
//! `config.toml` (resolved config, written first), `ckpt-NNNNNNNN/{model.bpk, optim.bpk}`,
//! `last.json` (names the newest checkpoint), `best/model.bpk` + `best.json` (best validation
//! SMAPE), `log.csv`, `loss.png`.

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// What a checkpoint knows besides the weights.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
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
    /// Folder of this checkpoint, relative to the run folder.
    pub dir: String,
}

pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

pub fn read_state(path: &Path) -> Result<TrainState> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not a decompdn checkpoint pointer", path.display()))
}

pub fn ckpt_dir(run: &Path, step: usize) -> PathBuf {
    run.join(format!("ckpt-{step:08}"))
}

/// Remove checkpoint folders other than `keep` (finished or half-written ones).
pub fn prune(run: &Path, keep: &str) -> Result<()> {
    for e in std::fs::read_dir(run).with_context(|| format!("listing {}", run.display()))? {
        let e = e?;
        let name = e.file_name().to_string_lossy().to_string();
        if name.starts_with("ckpt-") && name != keep && e.file_type()?.is_dir() {
            std::fs::remove_dir_all(e.path()).with_context(|| format!("removing {}", e.path().display()))?;
        }
    }
    Ok(())
}
