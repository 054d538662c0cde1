//! Adding spp levels to a finished dataset: the same scenes and references, noisy renders at
//! levels the dataset lacks. A noisy render's random stream depends on its scene, spp and seed
//! only (`render_noisy`), so the extended dataset has the bytes a render of the whole spec
//! from the start has (tested), and a built-in preset that gains a level completes its cache
//! in seconds instead of rendering it again.

use super::{generate, keeps_samples, render_noisy, write_dataset_toml, RenderSpec, SceneEntry, GENERATOR_VERSION, SCENE_FILE};
use crate::io::dataset::{noisy_name, samples_name};
use anyhow::{bail, Context, Result};
use serde::Deserialize;
use std::path::Path;

#[derive(Deserialize)]
struct Finished {
    version: u32,
    spec: RenderSpec,
    scenes: Vec<SceneEntry>,
}

fn finished(out: &Path) -> Result<Option<Finished>> {
    let meta = out.join("dataset.toml");
    if !meta.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&meta).with_context(|| format!("reading {}", meta.display()))?;
    Ok(toml::from_str(&text).ok())
}

/// The spp levels `spec` has and the finished dataset in `out` lacks, when that is all that
/// differs (same generator version, scenes, references and seeds; every level of the dataset
/// kept); `None` otherwise (no finished dataset, the same spec, or another one).
pub fn added_levels(out: &Path, spec: &RenderSpec) -> Result<Option<Vec<u32>>> {
    let Some(old) = finished(out)? else { return Ok(None) };
    if old.version != GENERATOR_VERSION {
        return Ok(None);
    }
    let added: Vec<u32> = spec.spp.iter().copied().filter(|l| !old.spec.spp.contains(l)).collect();
    let keeps_all = old.spec.spp.iter().all(|l| spec.spp.contains(l));
    let same_otherwise = RenderSpec {
        spp: old.spec.spp.clone(),
        ..spec.clone()
    } == old.spec;
    Ok((!added.is_empty() && keeps_all && same_otherwise).then_some(added))
}

/// Render the noisy renders of `levels` for every scene of the finished dataset in `out`, then
/// record `spec` in its dataset.toml. Interrupted, it leaves the dataset as it was plus whole
/// files (each written atomically), and a rerun goes on from them.
pub fn add_levels(out: &Path, spec: &RenderSpec, levels: &[u32], quiet: bool) -> Result<()> {
    let old = finished(out)?.context("internal: add_levels needs a finished dataset")?;
    if !quiet {
        eprintln!(
            "{}: adding spp levels {levels:?} to the finished dataset (same scenes and references)",
            out.display()
        );
    }
    for (split, i, family, sseed) in spec.scenes() {
        let name = format!("{i:03}_{family}");
        let dir = out.join(split).join(&name);
        if !dir.join(SCENE_FILE).exists() {
            bail!(
                "{}: scene {split}/{name} of the dataset is missing; render into an empty folder",
                out.display()
            );
        }
        let scene = generate::generate(family, sseed);
        for &spp in levels {
            for s in 0..spec.seeds_for(split) {
                let done =
                    dir.join(noisy_name(spp, s)).exists() && (!keeps_samples(spec, split, spp) || dir.join(samples_name(spp, s)).exists());
                if !done {
                    render_noisy(&dir, &scene, spec, split, sseed, spp, s)?;
                }
            }
        }
    }
    write_dataset_toml(out, spec, old.scenes)
}
