//! The run folder: its layout, atomic writes, checkpoint state, the log, and opening a run for
//! inference. Training writes it (`crate::train`); eval, denoise and curves read it.
//!
//! Layout:
//! - `config.toml`: the resolved config the run trains with, written first; the truth for a
//!   resumed run (`--resume` takes it whole; see [`config_on_resume`]).
//! - `ckpt-NNNNNNNN/{model.bpk, optim.bpk}`: the last checkpoint (weights and Adam state);
//!   `last.json` ([`TrainState`]) names it and is replaced only once it is complete.
//! - `best/{model.bpk, optim.bpk, state.json}`: the best-validation weights, written as a
//!   whole (a complete new folder renamed into place); `best.json` repeats its `state.json`.
//! - `log.csv`, `loss.png`, `health.csv`, `masks/`: the training log, its plot, dead units per
//!   module and the learned masks at each validation.
//!
//! Every file is written to a temporary name and renamed, so killing the process at any moment
//! leaves the previous state loadable.

pub mod log;
pub mod open;
pub mod resume;
pub mod shipped;
pub mod state;

pub use log::{read_log, write_log, LogRow};
pub use open::{Checkpoint, TrainedRun};
pub use resume::config_on_resume;
pub use state::{read_state, TrainState};

use anyhow::{Context, Result};
use std::path::Path;

/// Write `bytes` to `path` through a temporary file in the same folder and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".tmp");
    let tmp = path.with_file_name(name);
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

/// Does the folder hold trained state (a checkpoint, best weights or their pointers)? A run
/// folder without any (a start that failed before its first checkpoint) can be started afresh.
pub fn has_trained_state(run: &Path) -> bool {
    if run.join("last.json").exists() || run.join("best.json").exists() || run.join("best").exists() {
        return true;
    }
    std::fs::read_dir(run)
        .map(|it| it.flatten().any(|e| e.file_name().to_string_lossy().starts_with("ckpt-")))
        .unwrap_or(false)
}

/// Remove what a failed start left (config, logs, plots, masks) so the run starts afresh.
pub fn clear_untrained(run: &Path) -> Result<()> {
    for name in ["config.toml", "log.csv", "loss.png", "health.csv", "changes.log"] {
        let p = run.join(name);
        if p.exists() {
            std::fs::remove_file(&p).with_context(|| format!("removing {}", p.display()))?;
        }
    }
    let masks = run.join("masks");
    if masks.exists() {
        std::fs::remove_dir_all(&masks).with_context(|| format!("removing {}", masks.display()))?;
    }
    Ok(())
}
