//! The pretrained models shipped in the repository's `models/` folder. Each is a run folder
//! (config.toml, best.json, best/model.bpk) with a model card (`MODEL.md`), so
//! everything that takes `--run` takes a shipped model too.

use anyhow::{bail, Result};
use std::path::PathBuf;

/// The model `decompdn denoise` uses when given neither --run nor --model: the shipped model
/// with the lowest SMAPE at every spp of models/EVAL.md (KPAL-C; Ours-C4 trails it there and
/// fails on the held-out family, see models/ours-c4/MODEL.md).
pub const DEFAULT: &str = "kpal-c";

/// The model `denoise` uses instead of [`DEFAULT`] when given neither --run nor --model and the
/// input lacks an albedo, normal or depth buffer: KPAL-C fine-tuned with feature dropout
/// (models/kpal-c-dropout/MODEL.md), which denoises without them.
pub const WITHOUT_FEATURES: &str = "kpal-c-dropout";

/// The folders searched for shipped models, in order: `$DECOMPDN_MODELS`, `./models`, and the
/// `models/` of the source tree this binary was built from.
pub fn search_path() -> Vec<PathBuf> {
    let mut v = Vec::new();
    if let Some(p) = std::env::var_os("DECOMPDN_MODELS") {
        v.push(PathBuf::from(p));
    }
    v.push(PathBuf::from("models"));
    v.push(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models"));
    v
}

/// The folder of shipped model `name`.
pub fn find(name: &str) -> Result<PathBuf> {
    if name.is_empty() || name.contains(['/', '\\']) || name.starts_with('.') {
        bail!("--model {name:?}: give the name of a shipped model (a folder of models/), e.g. {DEFAULT}");
    }
    let dirs = search_path();
    for d in &dirs {
        let p = d.join(name);
        if p.join("config.toml").exists() {
            return Ok(p);
        }
    }
    let mut known: Vec<String> = dirs
        .iter()
        .filter_map(|d| std::fs::read_dir(d).ok())
        .flat_map(|it| it.flatten())
        .filter(|e| e.path().join("config.toml").exists())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    known.sort();
    known.dedup();
    bail!(
        "no shipped model {name:?} (searched {}); shipped models: {}. Or pass --run RUN for a run folder of your own",
        dirs.iter().map(|d| d.display().to_string()).collect::<Vec<_>>().join(", "),
        if known.is_empty() {
            "none found".to_string()
        } else {
            known.join(", ")
        }
    )
}
