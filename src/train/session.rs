//! Starting or resuming a run folder: which config it trains with, whether the folder may be
//! used, and what a failed earlier start left behind.
//!
//! - A new run refuses a folder that holds trained state, and starts afresh in a folder that
//!   holds none (a start that failed before its first checkpoint): no dead ends.
//! - A resumed run trains with its own `config.toml` (see `run_dir::resume`); `--data` must
//!   name the dataset the run was started on, which the config records as `data.path`.

use crate::config::Config;
use crate::run_dir::{self, read_state, TrainState};
use anyhow::{bail, Result};
use std::path::{Path, PathBuf};

/// How a training session starts.
pub struct Session {
    pub config: Config,
    /// The dataset folder given with `--data` (None: `data.path` or the built-in preset).
    pub data: Option<PathBuf>,
    /// The state to continue from (None: a new run).
    pub resumed: Option<TrainState>,
}

/// Decide the config, the dataset and the starting state of a run in `run`.
pub fn open(run: &Path, requested: &Config, data: Option<&Path>, resume: bool) -> Result<Session> {
    if resume {
        open_resumed(run, requested, data)
    } else {
        open_new(run, requested, data)
    }
}

/// A new run: the folder must hold no trained state (a failed start's leftovers are cleared).
fn open_new(run: &Path, requested: &Config, data: Option<&Path>) -> Result<Session> {
    if run.exists() && run_dir::has_trained_state(run) {
        bail!(
            "{}: run folder exists and holds trained state; pass --resume to continue it, or choose another --out",
            run.display()
        );
    }
    if run.exists() {
        eprintln!(
            "{}: the folder holds no checkpoint (an earlier start stopped before its first one): starting afresh",
            run.display()
        );
        run_dir::clear_untrained(run)?;
    }
    let mut config = requested.clone();
    if let Some(d) = data {
        // The run folder records its dataset, so that --resume needs no --data.
        config.data.path = Some(std::path::absolute(d).unwrap_or_else(|_| d.to_path_buf()));
    }
    Ok(Session {
        data: config.data.path.clone(),
        config,
        resumed: None,
    })
}

/// A resumed run: its own config (with the safe changes of `requested`) and its last state.
fn open_resumed(run: &Path, requested: &Config, data: Option<&Path>) -> Result<Session> {
    let config_path = run.join("config.toml");
    if !run.join("last.json").exists() {
        if run.exists() && !run_dir::has_trained_state(run) {
            bail!(
                "{}: no checkpoint to resume (the run stopped before its first one); run the same command without --resume to start it afresh",
                run.display()
            );
        }
        bail!(
            "{}: no checkpoint to resume (last.json missing); start a new run without --resume",
            run.display()
        );
    }
    let stored = Config::load(&config_path, &[])?;
    let mut requested = requested.clone();
    match (&stored.data.path, data) {
        (Some(p), Some(d)) => {
            let d_abs = std::path::absolute(d).unwrap_or_else(|_| d.to_path_buf());
            if d_abs != *p {
                bail!(
                    "{}: the run was trained on {}; --data {} would change its data. Resume without --data",
                    run.display(),
                    p.display(),
                    d.display()
                );
            }
            requested.data.path = Some(p.clone());
        }
        (Some(p), None) if requested.data.path.is_none() => requested.data.path = Some(p.clone()),
        (None, Some(d)) => requested.data.path = Some(std::path::absolute(d).unwrap_or_else(|_| d.to_path_buf())),
        _ => {}
    }
    // A run started before data.path was recorded (with --data) resumes on the --data given.
    let mut stored_cmp = stored.clone();
    if stored_cmp.data.path.is_none() {
        stored_cmp.data.path = requested.data.path.clone();
    }
    let (config, changes) = run_dir::config_on_resume(run, &stored_cmp, &requested)?;
    if !changes.is_empty() {
        eprintln!("resuming with changed settings: {}", changes.join("; "));
        let mut log = std::fs::read_to_string(run.join("changes.log")).unwrap_or_default();
        let state = read_state(&run.join("last.json"))?;
        for c in &changes {
            log.push_str(&format!("step {}: {c}\n", state.step));
        }
        run_dir::write_atomic(&run.join("changes.log"), log.as_bytes())?;
    }
    let mut state = read_state(&run.join("last.json"))?;
    if changes.iter().any(|c| c.starts_with("train.max_minutes")) {
        // A new budget plans its step count afresh at the next validation.
        state.planned_steps = None;
    }
    Ok(Session {
        data: config.data.path.clone(),
        config,
        resumed: Some(state),
    })
}
