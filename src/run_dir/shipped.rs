//! The pretrained models shipped in the repository's `models/` folder. Each is a run folder
//! (config.toml, best.json, best/model.bpk) with a model card (`MODEL.md`), so
//! everything that takes `--run` takes a shipped model too.

use anyhow::{bail, Result};
use std::path::PathBuf;

/// The model `decompdn denoise` uses when given neither --run nor --model: the shipped model
/// with the lowest SMAPE at every spp of models/EVAL.md (KPAL-C; Ours-C4 trails it there and
/// fails on the held-out family, see models/ours-c4/MODEL.md).
pub const DEFAULT: &str = "kpal-c";

/// A model `denoise` uses instead of [`DEFAULT`] when given neither --run nor --model and the
/// input lacks an albedo, normal or depth buffer.
pub struct StandIn {
    /// The shipped model's name (a folder of models/).
    pub name: &'static str,
    /// Whether it needs the albedo (it is given zeros for any other absent buffer).
    pub needs_albedo: bool,
}

/// The stand-ins, best first; `denoise` takes the first whose needs the input meets:
/// - `kpal-c-albedo`, the demodulated KPAL-C fine-tuned with feature dropout, for inputs with an
///   albedo but no depth or normal (OIDN-style files), where it is 5% better than
///   `kpal-c-dropout` at 2 spp; without the albedo it divides by is 12% worse
///   (docs/generalisation.md, "A demodulated feature-dropout model");
/// - `kpal-c-dropout` (models/kpal-c-dropout/MODEL.md) for every other input.
pub const STAND_INS: [StandIn; 2] = [
    StandIn {
        name: "kpal-c-albedo",
        needs_albedo: true,
    },
    StandIn {
        name: WITHOUT_FEATURES,
        needs_albedo: false,
    },
];

/// The stand-in for an input without albedo (and the last resort for any partial input).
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
