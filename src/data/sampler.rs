//! Training and validation data in memory: random crops with the 8 flips/rotations of the
//! square, the spp of each example drawn from the configured levels. The
//! batch of step s depends only on (seed, s), so a resumed run sees the same data order.

use crate::config::{Config, UserDecomposition};
use crate::data::colour_permutation::{draw as draw_permutation, permute_example};
use crate::data::feature_augment::{augment_features, augment_reference_features, specular_mask};
use crate::data::inputs::{check_buffers, Render};
use crate::io::dataset::{Dataset, Scene};
use crate::io::frame::{augment, Frame};
use crate::rng::{hash, Rng};
use anyhow::{bail, Context, Result};

/// One scene's noisy renders (of the configured spp levels, all seeds) and its reference.
pub struct SceneData {
    pub name: String,
    pub noisy: Vec<(u32, Render)>,
    pub reference: Frame,
}

pub struct TrainData {
    pub scenes: Vec<SceneData>,
    pub user: UserDecomposition,
    /// Renders carry their per-sample files (sample-based methods).
    pub samples: bool,
}

fn load_checked(n: &crate::io::dataset::NoisyRender, user: UserDecomposition, samples: bool, warnings: &mut Vec<String>) -> Result<Render> {
    let sp = if samples {
        match &n.samples {
            Some(p) => Some(p.as_path()),
            None => bail!(
                "{}: a sample-based method needs its per-sample file {}; render the dataset with --samples-spp {} or set data.spp to the level that has per-sample files",
                n.path.display(),
                crate::io::dataset::samples_name(n.spp, n.seed),
                n.spp
            ),
        }
    } else {
        None
    };
    let r = Render::load(&n.path, sp, warnings)?;
    check_buffers(&r.frame, user, &n.path)?;
    Ok(r)
}

fn load_reference(scene: &Scene, like: &Frame, warnings: &mut Vec<String>) -> Result<Frame> {
    let (mut r, report) = Frame::load(&scene.reference)?;
    warnings.extend(report.warnings(&scene.reference));
    // The prefilter's target reads the albedo by the same convention as its inputs.
    crate::data::albedo_convention::fill_specular_albedo(&mut r);
    if (r.width, r.height) != (like.width, like.height) {
        bail!(
            "{}: reference is {}x{} but the noisy renders of {} are {}x{}; re-render one of them at the same size",
            scene.reference.display(),
            r.width,
            r.height,
            scene.name,
            like.width,
            like.height
        );
    }
    Ok(r)
}

impl TrainData {
    /// Load the `split` of `ds` at the given spp levels (`seed_limit`: only seeds < limit).
    pub fn load(
        ds: &Dataset,
        split: &str,
        spp: &[u32],
        seed_limit: Option<u32>,
        user: UserDecomposition,
        samples: bool,
        warnings: &mut Vec<String>,
    ) -> Result<TrainData> {
        let split = ds.split(split)?;
        let mut scenes = Vec::new();
        for scene in &split.scenes {
            let mut noisy = Vec::new();
            for n in &scene.noisy {
                if spp.contains(&n.spp) && seed_limit.is_none_or(|l| n.seed < l) {
                    noisy.push((n.spp, load_checked(n, user, samples, warnings)?));
                }
            }
            if noisy.is_empty() {
                bail!(
                    "{}: no noisy render at spp {:?} (has {:?}); set {} to levels the dataset has",
                    scene.dir.display(),
                    spp,
                    scene.spp_levels(),
                    if split.name == "val" { "data.val_spp" } else { "data.spp" }
                );
            }
            let reference = load_reference(scene, &noisy[0].1.frame, warnings)?;
            for (_, r) in &noisy {
                let f = &r.frame;
                if (f.width, f.height) != (reference.width, reference.height) {
                    bail!("{}: noisy renders differ in size", scene.dir.display());
                }
            }
            scenes.push(SceneData {
                name: scene.name.clone(),
                noisy,
                reference,
            });
        }
        Ok(TrainData { scenes, user, samples })
    }

    pub fn min_size(&self) -> usize {
        self.scenes
            .iter()
            .map(|s| s.reference.width.min(s.reference.height))
            .min()
            .unwrap_or(0)
    }

    /// The examples of `step`'s batch (noisy crops and reference crops), before they become
    /// tensors: data-parallel training puts each device's share on its own device.
    pub fn examples(&self, cfg: &Config, step: usize) -> (Vec<Render>, Vec<Frame>) {
        let mut rng = Rng::new(hash(&[cfg.train.seed, step as u64, 0xDA7A]));
        let levels = &cfg.data.spp;
        let p = cfg.train.patch_size;
        let mut inputs = Vec::new();
        let mut targets = Vec::new();
        for i in 0..cfg.train.batch_size {
            let scene = &self.scenes[rng.below(self.scenes.len())];
            let spp = levels[rng.below(levels.len())];
            let candidates: Vec<&Render> = scene.noisy.iter().filter(|(s, _)| *s == spp).map(|(_, f)| f).collect();
            let noisy = if candidates.is_empty() {
                &scene.noisy[rng.below(scene.noisy.len())].1
            } else {
                candidates[rng.below(candidates.len())]
            };
            let (w, h) = (noisy.frame.width, noisy.frame.height);
            let x0 = rng.below(w - p + 1);
            let y0 = rng.below(h - p + 1);
            let t = rng.below(8);
            let mut target = augment(&scene.reference.crop(x0, y0, p, p), t);
            let specular = (cfg.train.specular_albedo_zero > 0.0).then(|| specular_mask(&target)).flatten();
            let mut input = noisy.crop(x0, y0, p, p).augment(t);
            if cfg.train.permute_channels {
                permute_example(&mut input, &mut target, draw_permutation(cfg.train.seed, step, i));
            }
            augment_features(&mut input, &cfg.train, step, i, specular.as_deref());
            inputs.push(input);
            if cfg.trains_prefilter_towards_references() {
                augment_reference_features(&mut target, &cfg.train, step, i, specular.as_deref());
            }
            targets.push(target);
        }
        (inputs, targets)
    }

    /// Whole images at one spp (seed 0) for validation: (input frame, reference colour).
    pub fn validation_set(&self, spp: u32) -> Vec<(&Render, &Frame)> {
        self.scenes
            .iter()
            .filter_map(|s| s.noisy.iter().find(|(l, _)| *l == spp).map(|(_, f)| (f, &s.reference)))
            .collect()
    }
}

/// Resolve the dataset of a run: `--data`, else `data.path`, else the built-in dataset named
/// by `data.preset` (rendered into the cache on first use; an interrupted render resumes).
pub fn resolve_dataset(cli_data: Option<&std::path::Path>, cfg: &Config) -> Result<Dataset> {
    if let Some(p) = cli_data.or(cfg.data.path.as_deref()) {
        return Dataset::open(p);
    }
    let preset = cfg.data.preset.as_str();
    let Some(spec) = crate::render::RenderSpec::builtin(preset) else {
        bail!("data.preset = {preset:?} is not a built-in dataset");
    };
    let dir = builtin_dataset_dir(preset)?;
    if let Some(levels) = crate::render::added_levels(&dir, &spec)? {
        // The preset has gained spp levels since this cache was rendered.
        eprintln!(
            "the built-in {preset} dataset at {} lacks spp levels {levels:?} of the preset: adding them (same scenes and references; seconds to minutes)",
            dir.display()
        );
        crate::render::render_dataset(&dir, &spec, false)?;
    }
    if !dir.join("dataset.toml").exists() {
        let tmp = dir.with_extension("partial");
        eprintln!(
            "no --data given: rendering the built-in {preset} dataset ({} train / {} val / {} test scenes, {}x{} px) into {} (once; reused afterwards; an interrupted render resumes)",
            spec.train,
            spec.val,
            spec.test,
            spec.size,
            spec.size,
            dir.display()
        );
        crate::render::render_dataset(&tmp, &spec, false)?;
        std::fs::rename(&tmp, &dir).with_context(|| format!("moving {} to {}", tmp.display(), dir.display()))?;
    } else {
        eprintln!("using the built-in {preset} dataset at {}", dir.display());
    }
    Dataset::open(&dir)
}

/// The cache folder of the built-in default dataset.
pub fn default_dataset_dir() -> Result<std::path::PathBuf> {
    builtin_dataset_dir("default")
}

/// `$DECOMPDN_CACHE`, else `$XDG_CACHE_HOME/decompdn`, else `~/.cache/decompdn`; one folder per
/// preset and generator version (`large-v4`).
pub fn builtin_dataset_dir(preset: &str) -> Result<std::path::PathBuf> {
    let base = if let Some(p) = std::env::var_os("DECOMPDN_CACHE") {
        std::path::PathBuf::from(p)
    } else if let Some(p) = std::env::var_os("XDG_CACHE_HOME") {
        std::path::PathBuf::from(p).join("decompdn")
    } else if let Some(h) = std::env::var_os("HOME") {
        std::path::PathBuf::from(h).join(".cache").join("decompdn")
    } else {
        bail!("cannot find a cache folder: set DECOMPDN_CACHE or pass --data");
    };
    std::fs::create_dir_all(&base).with_context(|| format!("creating cache folder {}", base.display()))?;
    Ok(base.join(format!("{preset}-v{}", crate::render::GENERATOR_VERSION)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::channels::Buffer;

    /// Every example's reference crop gets its input's crop, flip and feature augmentation: on
    /// a scene whose noisy render is its reference (non-constant planes), the targets' albedo and
    /// normal equal the inputs', and an input albedo zeroed on specular pixels is zeroed on
    /// pixels whose reference is specular.
    #[test]
    fn references_follow_their_inputs_augmentation() {
        let (w, h) = (24, 20);
        let mut f = Frame::new(w, h);
        for b in [Buffer::Color, Buffer::Albedo, Buffer::Normal, Buffer::Depth] {
            f.buffers
                .insert(b, (0..b.channels() * w * h).map(|i| ((i * 37) % 101 + 1) as f32 / 102.0).collect());
        }
        // Specular where x < 8 (all of the colour), diffuse elsewhere: the albedo augmentation's
        // mask comes from the reference crop, so it moves with the crop and the flip.
        let specular: Vec<f32> = (0..3 * w * h).map(|i| if i % w < 8 { f.color()[i] } else { 0.0 }).collect();
        f.buffers.insert(Buffer::Specular, specular);
        let data = TrainData {
            scenes: vec![SceneData {
                name: "s".into(),
                noisy: vec![(4, Render::pixels_only(f.clone()))],
                reference: f,
            }],
            user: UserDecomposition::None,
            samples: false,
        };
        let cfg = crate::train::test_config(&[
            "model.method=\"kpal\"",
            "model.components=1",
            "model.feature_prefilter={ width = 4, kernel_size = 3, kernel_scales = 1 }",
            "train.rotate_normals=true",
            "train.feature_dropout=0.3",
            "train.specular_albedo_zero=0.5",
            "train.permute_channels=true",
            "train.batch_size=6",
            "train.patch_size=8",
            "data.spp=[4]",
        ]);
        let mut zeroed_some = false;
        for step in 0..4 {
            let (inputs, targets) = data.examples(&cfg, step);
            for (i, (x, t)) in inputs.iter().zip(&targets).enumerate() {
                for b in [Buffer::Albedo, Buffer::Normal, Buffer::Color] {
                    assert_eq!(x.frame.get(b), t.get(b), "step {step}, example {i}: {}", b.name());
                }
                // No buffer holds a 0 but where an augmentation wrote it: the albedo is all 0
                // (dropped), or 0 on some or all specular pixels and nowhere else.
                let (albedo, mask) = (x.frame.get(Buffer::Albedo).unwrap(), specular_mask(t).unwrap());
                let hw = mask.len();
                let zero_at = |p: usize| (0..3).all(|c| albedo[c * hw + p] == 0.0);
                let dropped = (0..hw).all(zero_at);
                assert!(
                    dropped || (0..hw).all(|p| mask[p] || !zero_at(p)),
                    "step {step}, example {i}: albedo zeroed off the specular pixels"
                );
                zeroed_some |= !dropped && (0..hw).any(|p| mask[p] && zero_at(p));
            }
        }
        assert!(zeroed_some, "the albedo augmentation never drew");
    }

    /// `train.permute_channels` reorders the colours of the same crops: with it on, every
    /// example's colour and albedo are those of the run without it, channels permuted (input
    /// and reference by the same permutation), its normals and depth are unchanged, and more
    /// than one permutation is drawn.
    #[test]
    fn channel_permutation_reorders_the_same_crops() {
        let (w, h) = (20, 16);
        let mut f = Frame::new(w, h);
        for (k, b) in [Buffer::Color, Buffer::Albedo, Buffer::Normal, Buffer::Depth]
            .into_iter()
            .enumerate()
        {
            f.buffers.insert(
                b,
                (0..b.channels() * w * h)
                    .map(|i| ((i * 31 + k * 7) % 97 + 1) as f32 / 98.0)
                    .collect(),
            );
        }
        let mut reference = f.clone();
        reference.buffers.insert(Buffer::Color, f.color().iter().map(|v| 0.5 * v).collect());
        let data = TrainData {
            scenes: vec![SceneData {
                name: "s".into(),
                noisy: vec![(4, Render::pixels_only(f))],
                reference,
            }],
            user: UserDecomposition::None,
            samples: false,
        };
        let base = [
            "model.method=\"kpal\"",
            "model.components=1",
            "train.batch_size=4",
            "train.patch_size=8",
            "data.spp=[4]",
        ];
        let plain = crate::train::test_config(&base);
        let permuted = crate::train::test_config(&[&base[..], &["train.permute_channels=true"]].concat());
        let hw = 8 * 8;
        let mut seen = std::collections::BTreeSet::new();
        for step in 0..6 {
            let (xa, ta) = data.examples(&plain, step);
            let (xb, tb) = data.examples(&permuted, step);
            for i in 0..xa.len() {
                let perm = crate::data::colour_permutation::draw(permuted.train.seed, step, i);
                seen.insert(perm);
                for (a, b) in [(&xa[i].frame, &xb[i].frame), (&ta[i], &tb[i])] {
                    for buf in [Buffer::Color, Buffer::Albedo] {
                        let (pa, pb) = (a.get(buf).unwrap(), b.get(buf).unwrap());
                        for c in 0..3 {
                            assert_eq!(
                                &pb[c * hw..(c + 1) * hw],
                                &pa[perm[c] * hw..(perm[c] + 1) * hw],
                                "step {step} example {i} {}",
                                buf.name()
                            );
                        }
                    }
                    for buf in [Buffer::Normal, Buffer::Depth] {
                        assert_eq!(a.get(buf), b.get(buf));
                    }
                }
            }
        }
        assert!(seen.len() > 1, "one permutation only: {seen:?}");
    }
}
