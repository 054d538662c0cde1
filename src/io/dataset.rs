//! Discovery of dataset folders laid out as DESIGN §3:
//! `DIR/{train,val,test}/SCENE/ref.exr`, `spp0008_seed00.exr`, `spp0008_seed00.samples.exr`.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

pub const SPLITS: [&str; 3] = ["train", "val", "test"];

/// One noisy render of a scene.
#[derive(Debug, Clone, PartialEq)]
pub struct NoisyRender {
    pub spp: u32,
    pub seed: u32,
    pub path: PathBuf,
    /// The per-sample file of the same render, where present.
    pub samples: Option<PathBuf>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub name: String,
    pub dir: PathBuf,
    pub reference: PathBuf,
    /// Sorted by (spp, seed).
    pub noisy: Vec<NoisyRender>,
}

impl Scene {
    pub fn find(&self, spp: u32, seed: u32) -> Option<&NoisyRender> {
        self.noisy.iter().find(|n| n.spp == spp && n.seed == seed)
    }
    pub fn spp_levels(&self) -> Vec<u32> {
        let mut v: Vec<u32> = self.noisy.iter().map(|n| n.spp).collect();
        v.dedup();
        v
    }
    pub fn seeds(&self, spp: u32) -> Vec<u32> {
        self.noisy.iter().filter(|n| n.spp == spp).map(|n| n.seed).collect()
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Split {
    pub name: String,
    pub dir: PathBuf,
    /// Sorted by name.
    pub scenes: Vec<Scene>,
}

impl Split {
    /// Open a split folder (`DIR/test`). An empty split is an error.
    pub fn open(dir: &Path) -> Result<Split> {
        if !dir.is_dir() {
            bail!(
                "{}: no such folder; pass a dataset split such as DATA/test (make one with `decompdn render --out DATA`)",
                dir.display()
            );
        }
        let mut scenes = Vec::new();
        let entries = std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))?;
        for e in entries {
            let e = e?;
            let name = e.file_name().to_string_lossy().to_string();
            // Hidden folders (.git, .ipynb_checkpoints, editor state) are not scenes.
            if !e.file_type()?.is_dir() || name.starts_with('.') {
                continue;
            }
            let sdir = e.path();
            let reference = sdir.join("ref.exr");
            if !reference.exists() && SPLITS.contains(&name.as_str()) {
                bail!(
                    "{}: this is a dataset root, not a split; pass {} (or the split you mean)",
                    dir.display(),
                    dir.join("test").display()
                );
            }
            if !reference.exists() {
                bail!(
                    "{}: scene folder has no ref.exr (every scene needs a converged reference)",
                    sdir.display()
                );
            }
            let mut noisy = Vec::new();
            for f in std::fs::read_dir(&sdir).with_context(|| format!("listing {}", sdir.display()))? {
                let f = f?;
                let fname = f.file_name().to_string_lossy().to_string();
                if let Some((spp, seed)) = parse_noisy_name(&fname) {
                    let samples = sdir.join(samples_name(spp, seed));
                    noisy.push(NoisyRender {
                        spp,
                        seed,
                        path: f.path(),
                        samples: samples.exists().then_some(samples),
                    });
                }
            }
            noisy.sort_by_key(|n| (n.spp, n.seed));
            scenes.push(Scene {
                name,
                dir: sdir,
                reference,
                noisy,
            });
        }
        if scenes.is_empty() {
            bail!(
                "{}: the split is empty (no SCENE/ folders with ref.exr); render data with `decompdn render --out DATA`",
                dir.display()
            );
        }
        scenes.sort_by(|a, b| a.name.cmp(&b.name));
        let name = dir.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
        Ok(Split {
            name,
            dir: dir.to_path_buf(),
            scenes,
        })
    }
}

/// A dataset root with whichever of train/val/test exist.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub root: PathBuf,
    pub splits: Vec<Split>,
}

impl Dataset {
    pub fn open(root: &Path) -> Result<Dataset> {
        if !root.is_dir() {
            bail!(
                "{}: dataset folder does not exist; make one with `decompdn render --out {}`",
                root.display(),
                root.display()
            );
        }
        let mut splits = Vec::new();
        for s in SPLITS {
            let d = root.join(s);
            if d.is_dir() {
                splits.push(Split::open(&d)?);
            }
        }
        if splits.is_empty() {
            bail!(
                "{}: no train/, val/ or test/ folder; a dataset is DIR/{{train,val,test}}/SCENE/ref.exr (see README)",
                root.display()
            );
        }
        Ok(Dataset {
            root: root.to_path_buf(),
            splits,
        })
    }

    pub fn split(&self, name: &str) -> Result<&Split> {
        self.splits.iter().find(|s| s.name == name).with_context(|| {
            format!(
                "{}: has no {name}/ split; it has: {}",
                self.root.display(),
                self.splits.iter().map(|s| s.name.as_str()).collect::<Vec<_>>().join(", ")
            )
        })
    }
}

pub fn noisy_name(spp: u32, seed: u32) -> String {
    format!("spp{spp:04}_seed{seed:02}.exr")
}

pub fn samples_name(spp: u32, seed: u32) -> String {
    format!("spp{spp:04}_seed{seed:02}.samples.exr")
}

/// `spp0008_seed00.exr` -> (8, 0); per-sample files and anything else -> None.
pub fn parse_noisy_name(name: &str) -> Option<(u32, u32)> {
    let rest = name.strip_prefix("spp")?.strip_suffix(".exr")?;
    let (spp, seed) = rest.split_once("_seed")?;
    if seed.contains('.') {
        return None;
    }
    Some((spp.parse().ok()?, seed.parse().ok()?))
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn names_round_trip() {
        assert_eq!(parse_noisy_name(&noisy_name(8, 2)), Some((8, 2)));
        assert_eq!(parse_noisy_name(&samples_name(8, 2)), None);
        assert_eq!(parse_noisy_name("ref.exr"), None);
    }
}
