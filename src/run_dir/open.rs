//! Opening a run folder for inference: its own config and the chosen checkpoint, nothing else.
//! A folder of `models/` (a shipped model) is a run folder too.

use crate::config::Config;
use crate::model::Denoiser;
use anyhow::{bail, Result};
use burn::prelude::*;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Default)]
pub enum Checkpoint {
    /// The checkpoint with the best validation SMAPE.
    #[default]
    Best,
    /// The last checkpoint.
    Last,
}

pub struct TrainedRun {
    pub dir: PathBuf,
    pub config: Config,
    pub model: Denoiser,
    /// The method's name in tables.
    pub name: String,
}

impl TrainedRun {
    /// Whether the model learned to denoise without some feature buffers (it was trained
    /// with `train.feature_dropout`): an absent albedo, normal or depth is then given as zeros.
    pub fn accepts_absent_features(&self) -> bool {
        self.config.train.feature_dropout > 0.0
    }

    pub fn open(dir: &Path, which: Checkpoint, device: &Device) -> Result<TrainedRun> {
        let cfg_path = dir.join("config.toml");
        if !cfg_path.exists() {
            bail!(
                "{}: not a run folder (no config.toml); pass a folder made by `decompdn train`",
                dir.display()
            );
        }
        let config = Config::load(&cfg_path, &[])?;
        let weights = match which {
            Checkpoint::Best => super::state::best_dir(dir).join("model.bpk"),
            Checkpoint::Last => {
                let state = super::read_state(&dir.join("last.json"))?;
                dir.join(state.dir).join("model.bpk")
            }
        };
        if !weights.exists() {
            bail!(
                "{}: no checkpoint ({} missing); train the run until its first validation",
                dir.display(),
                weights.display()
            );
        }
        let model = Denoiser::new(&config.model, device)?.load_weights(&weights)?;
        let name = config.method_name();
        Ok(TrainedRun {
            dir: dir.to_path_buf(),
            config,
            model,
            name,
        })
    }
}
