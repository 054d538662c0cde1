//! What a resumed run trains with: the run folder's own `config.toml`, whole. A `--config` or
//! `--set` given with `--resume` may change only what does not change the trained result
//! ([`SAFE_ON_RESUME`]); anything else is refused with the keys that differ, so a resumed
//! run is always the run that was started.

use crate::config::Config;
use anyhow::{bail, Result};
use std::collections::BTreeMap;
use std::path::Path;

/// Keys that a resume may change: how often to validate and checkpoint, the time budget, the
/// convolutions' arithmetic (`train.precision`: a run moved to a CPU without AMX-BF16 or
/// AVX512-BF16 runs bf16 as fp32 in any case), and how eval and denoise run the result (`inference.ensemble`:
/// training does not read it); the change is logged like the others.
pub const SAFE_ON_RESUME: [&str; 5] = [
    "train.validate_every",
    "train.checkpoint_every",
    "train.max_minutes",
    "train.precision",
    "inference.ensemble",
];

fn flatten(prefix: &str, v: &toml::Value, out: &mut BTreeMap<String, String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                flatten(&key, v, out);
            }
        }
        other => {
            out.insert(prefix.to_string(), other.to_string());
        }
    }
}

fn keys(cfg: &Config) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    let table: toml::Value = toml::from_str(&cfg.to_toml()).expect("a resolved config is valid TOML");
    flatten("", &table, &mut out);
    out
}

/// The keys whose values differ between two configs: (key, stored, requested).
pub fn differences(stored: &Config, requested: &Config) -> Vec<(String, String, String)> {
    let (a, b) = (keys(stored), keys(requested));
    let mut all: Vec<&String> = a.keys().chain(b.keys()).collect();
    all.sort();
    all.dedup();
    all.into_iter()
        .filter_map(|k| {
            let (x, y) = (
                a.get(k).cloned().unwrap_or_else(|| "(unset)".into()),
                b.get(k).cloned().unwrap_or_else(|| "(unset)".into()),
            );
            (x != y).then(|| (k.clone(), x, y))
        })
        .collect()
}

/// The config of a resumed run: `stored` (the run's config.toml) with the `--set` overrides
/// applied, or `requested` (from `--config` + `--set`), refused unless every difference from
/// `stored` is in [`SAFE_ON_RESUME`]. Returns the config and the changes made ("key: a -> b").
pub fn config_on_resume(run: &Path, stored: &Config, requested: &Config) -> Result<(Config, Vec<String>)> {
    let diff = differences(stored, requested);
    let unsafe_: Vec<&(String, String, String)> = diff.iter().filter(|(k, ..)| !SAFE_ON_RESUME.contains(&k.as_str())).collect();
    if !unsafe_.is_empty() {
        let list = unsafe_
            .iter()
            .map(|(k, a, b)| format!("{k} = {a} in the run, {b} requested"))
            .collect::<Vec<_>>()
            .join("; ");
        bail!(
            "{}: --resume continues the run as it was started, from its own config.toml; these would change it: {list}. Resume without --config/--set (or change only {}), or start a new run with another --out",
            run.display(),
            SAFE_ON_RESUME.join(", ")
        );
    }
    let changes = diff.iter().map(|(k, a, b)| format!("{k}: {a} -> {b}")).collect();
    Ok((requested.clone(), changes))
}
