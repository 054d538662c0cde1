//! The built-in data source: a small physically based path tracer and random scene generator
//! that writes datasets in the layout of DESIGN §3 (`decompdn render`).

mod extend;
pub use extend::added_levels;
pub mod families;
pub mod generate;
pub mod math;
pub mod scene;
pub mod tracer;

use crate::io::channels::Buffer;
use crate::io::dataset::{noisy_name, samples_name};
use crate::io::frame::Frame;
use anyhow::{bail, Context, Result};
use math::{hash, Vec3};
use rayon::prelude::*;
use scene::Scene;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tracer::{render_pixel, Sample};

/// Version of the generator; recorded in dataset.toml and part of the default cache key.
/// 2: grid texture fix. 3: the default dataset's test split has per-sample files at every spp
/// level (same images as 2). 4: the large preset's families (rough glass, a sun, tinted metals,
/// sunlit interiors, fences), per-split reference spp, measured reference noise, resumable
/// renders (the classic families render the same images as 3).
pub const GENERATOR_VERSION: u32 = 4;

const BUFFERS: [Buffer; 8] = Buffer::ALL;

fn sample_value(s: &Sample, b: Buffer) -> [f32; 3] {
    let v = |v: Vec3| [v.x, v.y, v.z];
    match b {
        Buffer::Color => v(s.color),
        Buffer::Albedo => v(s.albedo),
        Buffer::Normal => v(s.normal),
        Buffer::Depth => [s.depth, 0.0, 0.0],
        Buffer::Diffuse => v(s.diffuse),
        Buffer::Specular => v(s.specular),
        Buffer::Direct => v(s.direct),
        Buffer::Indirect => v(s.indirect),
    }
}

/// Render `spp` samples per pixel from stream `stream`. Returns the pixel means and, when
/// `keep_samples`, the per-sample frame (width * spp columns: sample s of pixel x at x*spp+s).
pub fn render_image(scene: &Scene, width: usize, height: usize, spp: u32, stream: u64, keep_samples: bool) -> (Frame, Option<Frame>) {
    let rows: Vec<(Vec<[f32; 22]>, Vec<[f32; 22]>)> = (0..height)
        .into_par_iter()
        .map(|y| {
            let mut means = Vec::with_capacity(width);
            let mut samples = Vec::new();
            for x in 0..width {
                let mut acc = [0f64; 22];
                render_pixel(scene, x, y, width, height, spp, stream, |s| {
                    let mut flat = [0f32; 22];
                    let mut k = 0;
                    for b in BUFFERS {
                        let v = sample_value(s, b);
                        for c in 0..b.channels() {
                            flat[k] = v[c];
                            k += 1;
                        }
                    }
                    for (a, f) in acc.iter_mut().zip(flat) {
                        *a += f as f64;
                    }
                    if keep_samples {
                        samples.push(flat);
                    }
                });
                let mut m = [0f32; 22];
                for (m, a) in m.iter_mut().zip(acc) {
                    *m = (a / spp as f64) as f32;
                }
                means.push(m);
            }
            (means, samples)
        })
        .collect();
    let to_frame = |w: usize, get: &dyn Fn(usize, usize) -> [f32; 22]| {
        let mut f = Frame::new(w, height);
        let mut k = 0;
        for b in BUFFERS {
            let c = b.channels();
            let mut plane = vec![0f32; c * w * height];
            for ch in 0..c {
                for y in 0..height {
                    for x in 0..w {
                        plane[ch * w * height + y * w + x] = get(x, y)[k + ch];
                    }
                }
            }
            k += c;
            f.buffers.insert(b, plane);
        }
        f
    };
    let means = to_frame(width, &|x, y| rows[y].0[x]);
    let samples = keep_samples.then(|| to_frame(width * spp as usize, &|x, y| rows[y].1[x]));
    (means, samples)
}

/// The built-in datasets that `train` renders into the cache on first use (`data.preset`).
pub const BUILTIN_PRESETS: [&str; 2] = ["default", "large"];

impl RenderSpec {
    /// The spec of a built-in dataset (`BUILTIN_PRESETS`).
    pub fn builtin(name: &str) -> Option<RenderSpec> {
        match name {
            "default" => Some(RenderSpec::default_dataset()),
            "large" => Some(RenderSpec::large()),
            _ => None,
        }
    }
}

/// What `decompdn render` makes; recorded in dataset.toml.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RenderSpec {
    pub train: usize,
    pub val: usize,
    pub test: usize,
    pub size: usize,
    pub spp: Vec<u32>,
    /// Seeds (independent noisy renders per spp) for train and val.
    pub train_seeds: u32,
    /// Seeds for test (the multi-seed variance study needs several).
    pub test_seeds: u32,
    pub ref_spp: u32,
    /// spp of the renders that also get per-sample files; 0 = none.
    pub samples_spp: u32,
    /// The test split keeps per-sample files at every spp level (S-LD evaluated per spp).
    #[serde(default)]
    pub test_samples_all: bool,
    pub seed: u64,
    /// Scene families of train and val (test adds the held-out family); absent in datasets made
    /// before version 4, which used the classic three.
    #[serde(default = "classic_families")]
    pub families: Vec<String>,
    /// spp of the val and test references (None: `ref_spp`); the large preset traces the
    /// references it judges by more than the ones it trains on.
    #[serde(default)]
    pub eval_ref_spp: Option<u32>,
    /// Render each reference as two independent halves, and record the estimated SMAPE of the
    /// reference against the converged image in dataset.toml (`ref_noise_smape`).
    #[serde(default)]
    pub ref_noise: bool,
}

fn classic_families() -> Vec<String> {
    generate::FAMILIES.iter().map(|f| f.to_string()).collect()
}

impl RenderSpec {
    /// A few 16x16 scenes for tests (seconds).
    pub fn tiny() -> RenderSpec {
        RenderSpec {
            train: 3,
            val: 1,
            test: 2,
            size: 16,
            spp: vec![2, 4, 8],
            train_seeds: 1,
            test_seeds: 2,
            ref_spp: 128,
            samples_spp: 4,
            test_samples_all: false,
            seed: 0,
            families: classic_families(),
            eval_ref_spp: None,
            ref_noise: false,
        }
    }
    /// The built-in default dataset that `train` renders on first use (see README for timing).
    pub fn default_dataset() -> RenderSpec {
        RenderSpec {
            train: 24,
            val: 4,
            test: 6,
            size: 64,
            spp: vec![2, 4, 8, 16, 32],
            train_seeds: 1,
            test_seeds: 3,
            ref_spp: 2048,
            samples_spp: 8,
            test_samples_all: true,
            seed: 0,
            families: classic_families(),
            eval_ref_spp: None,
            ref_noise: false,
        }
    }
    /// The full-size defaults of `decompdn render` with no preset.
    pub fn full() -> RenderSpec {
        RenderSpec {
            train: 64,
            val: 8,
            test: 12,
            size: 128,
            spp: vec![2, 4, 8, 16, 32],
            train_seeds: 1,
            test_seeds: 3,
            ref_spp: 4096,
            samples_spp: 8,
            test_samples_all: true,
            seed: 0,
            families: classic_families(),
            eval_ref_spp: None,
            ref_noise: false,
        }
    }

    /// The training data at scale (`render --preset large`, `data.preset = "large"`): 256
    /// train scenes of 96x96 from all seven families, 2 noisy seeds per spp level, 1024 spp
    /// training references, 2048 spp val/test references with their noise measured. About 24x
    /// the default set's pixels per level (README: wall time here).
    pub fn large() -> RenderSpec {
        RenderSpec {
            train: 256,
            val: 16,
            test: 24,
            size: 96,
            spp: vec![2, 4, 8, 16, 32],
            train_seeds: 2,
            test_seeds: 3,
            ref_spp: 1024,
            samples_spp: 8,
            test_samples_all: false,
            seed: 0,
            families: generate::known_families().iter().map(|f| f.to_string()).collect(),
            eval_ref_spp: Some(2048),
            ref_noise: true,
        }
    }

    /// spp of a split's references.
    pub fn ref_spp_for(&self, split: &str) -> u32 {
        if split == "train" {
            self.ref_spp
        } else {
            self.eval_ref_spp.unwrap_or(self.ref_spp)
        }
    }

    pub fn validate(&self) -> Result<()> {
        if self.size < 4 {
            bail!("--size {} is too small (at least 4 pixels)", self.size);
        }
        if self.spp.is_empty() || self.spp.contains(&0) {
            bail!(
                "--spp {:?}: give a comma-separated list of positive sample counts, e.g. 2,4,8",
                self.spp
            );
        }
        if self.ref_spp == 0 || self.train_seeds == 0 || self.test_seeds == 0 {
            bail!("--ref-spp and --seeds must be >= 1");
        }
        if self.train + self.val + self.test == 0 {
            bail!("nothing to render: --train, --val and --test are all 0");
        }
        if self.eval_ref_spp == Some(0) {
            bail!("eval_ref_spp must be >= 1");
        }
        if self.ref_noise && self.ref_spp_for("train").min(self.ref_spp_for("test")) < 2 {
            bail!("ref_noise renders each reference as two halves: --ref-spp must be >= 2");
        }
        if self.families.is_empty() {
            bail!("no scene families to render");
        }
        let known = generate::known_families();
        for f in &self.families {
            if !known.contains(&f.as_str()) {
                bail!("unknown scene family {f:?}: known families are {}", known.join(", "));
            }
            if f == generate::HELD_OUT {
                bail!("{f:?} is the held-out test family: it cannot be a train/val family");
            }
        }
        Ok(())
    }

    /// (split, index, family, scene seed) of every scene.
    pub fn scenes(&self) -> Vec<(&'static str, usize, &'static str, u64)> {
        let mut out = Vec::new();
        for (split, n, salt) in [("train", self.train, 1u64), ("val", self.val, 2), ("test", self.test, 3)] {
            for i in 0..n {
                let sseed = hash(&[self.seed, salt, i as u64]);
                let family = if split == "test" && i % 3 == 0 {
                    generate::HELD_OUT
                } else {
                    let f = &self.families[(sseed % self.families.len() as u64) as usize];
                    generate::known_families()
                        .into_iter()
                        .find(|k| k == f)
                        .unwrap_or(generate::FAMILIES[0])
                };
                out.push((split, i, family, sseed));
            }
        }
        out
    }

    fn seeds_for(&self, split: &str) -> u32 {
        if split == "test" {
            self.test_seeds
        } else {
            self.train_seeds
        }
    }

    /// Sample counts this spec traces in all (for progress bars and timing).
    pub fn total_paths(&self) -> u64 {
        let px = (self.size * self.size) as u64;
        self.scenes()
            .iter()
            .map(|(split, ..)| {
                px * (self.ref_spp_for(split) as u64
                    + self.seeds_for(split) as u64 * self.spp_levels().iter().map(|&s| s as u64).sum::<u64>())
            })
            .sum()
    }

    /// The noisy spp levels, including `samples_spp`.
    pub fn spp_levels(&self) -> Vec<u32> {
        let mut v = self.spp.clone();
        if self.samples_spp > 0 && !v.contains(&self.samples_spp) {
            v.push(self.samples_spp);
        }
        v.sort();
        v
    }
}

#[derive(Serialize)]
struct DatasetToml<'a> {
    generator: String,
    version: u32,
    spec: &'a RenderSpec,
    scenes: Vec<SceneEntry>,
    notes: Vec<&'static str>,
}

/// One finished scene; also written alone as `SCENE/scene.toml`, which marks the scene complete
/// (a rerun of a killed render skips it).
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
struct SceneEntry {
    split: String,
    name: String,
    family: String,
    /// Estimated SMAPE of the reference against the converged image (from its two halves).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    ref_noise_smape: Option<f64>,
}

/// Written when a render starts and removed when dataset.toml is written: a rerun with the same
/// spec goes on from the last finished scene, a rerun with another spec is refused.
const PROGRESS_FILE: &str = "render-progress.toml";
const SCENE_FILE: &str = "scene.toml";

#[derive(Serialize, Deserialize, PartialEq)]
struct Progress {
    version: u32,
    spec: RenderSpec,
}

fn write_text_atomic(path: &Path, text: &str) -> Result<()> {
    let tmp = path.with_extension("toml.tmp");
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

/// Refuse to mix two specs in one folder; say whether the folder already holds this dataset.
fn check_folder(out: &Path, spec: &RenderSpec) -> Result<bool> {
    let progress = Progress {
        version: GENERATOR_VERSION,
        spec: spec.clone(),
    };
    let meta = out.join("dataset.toml");
    if meta.exists() {
        #[derive(Deserialize)]
        struct Head {
            version: u32,
            spec: RenderSpec,
        }
        let text = std::fs::read_to_string(&meta).with_context(|| format!("reading {}", meta.display()))?;
        let head: Option<Head> = toml::from_str(&text).ok();
        if head.is_some_and(|h| h.version == GENERATOR_VERSION && h.spec == *spec) {
            return Ok(true);
        }
        bail!(
            "{} already holds a finished dataset made with other settings (or by another generator version); render into an empty folder",
            out.display()
        );
    }
    let path = out.join(PROGRESS_FILE);
    if path.exists() {
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let old: Option<Progress> = toml::from_str(&text).ok();
        if old.as_ref() != Some(&progress) {
            bail!(
                "{} holds an unfinished render with other settings ({}): rerun it with the same flags to finish it, or render into an empty folder",
                out.display(),
                path.display()
            );
        }
        return Ok(false);
    }
    let non_empty = std::fs::read_dir(out)
        .with_context(|| format!("listing {}", out.display()))?
        .next()
        .is_some();
    if non_empty {
        bail!(
            "{} is not empty and holds no render of decompdn: render into an empty or new folder",
            out.display()
        );
    }
    write_text_atomic(
        &path,
        &toml::to_string_pretty(&progress).context("serialising the render progress")?,
    )?;
    Ok(false)
}

/// The reference of a scene: one render of `spp`, or, with `ref_noise`, the mean of two
/// independent halves and the estimated SMAPE of that mean against the converged image:
/// mean of (|a - b| / 2) / (2 |ref| + eps), since ref - truth has the spread of (a - b) / 2.
fn render_reference(scene: &Scene, size: usize, spp: u32, sseed: u64, ref_noise: bool) -> (Frame, Option<f64>) {
    if !ref_noise {
        return (render_image(scene, size, size, spp, hash(&[sseed, 0xEEF]), false).0, None);
    }
    let half = spp / 2;
    let (a, _) = render_image(scene, size, size, half, hash(&[sseed, 0xEEF, 0]), false);
    let (b, _) = render_image(scene, size, size, spp - half, hash(&[sseed, 0xEEF, 1]), false);
    let (wa, wb) = (half as f32 / spp as f32, (spp - half) as f32 / spp as f32);
    let mut out = a.clone();
    for (buf, plane) in out.buffers.iter_mut() {
        let pb = &b.buffers[buf];
        for (x, y) in plane.iter_mut().zip(pb) {
            *x = *x * wa + *y * wb;
        }
    }
    let (ca, cb, cr) = (a.color(), b.color(), out.color());
    let est = ca
        .iter()
        .zip(cb)
        .zip(cr)
        .map(|((x, y), r)| (0.5 * (x - y).abs() / (2.0 * r.abs() + crate::metrics::SMAPE_EPS)) as f64)
        .sum::<f64>()
        / cr.len().max(1) as f64;
    (out, Some(est))
}

/// Render one scene into `dir`: its reference and every noisy render (and per-sample file),
/// advancing `pb` by the paths traced; returns its entry for dataset.toml.
fn render_scene(
    dir: &Path,
    spec: &RenderSpec,
    split: &str,
    name: &str,
    family: &str,
    sseed: u64,
    pb: &indicatif::ProgressBar,
) -> Result<SceneEntry> {
    let (w, h) = (spec.size, spec.size);
    let ref_spp = spec.ref_spp_for(split);
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let scene = generate::generate(family, sseed);
    pb.set_message(format!("{split}/{name}"));
    let (reference, ref_noise_smape) = render_reference(&scene, w, ref_spp, sseed, spec.ref_noise);
    reference.save(&dir.join("ref.exr"))?;
    pb.inc((w * h) as u64 * ref_spp as u64);
    for spp in spec.spp_levels() {
        for s in 0..spec.seeds_for(split) {
            render_noisy(dir, &scene, spec, split, sseed, spp, s)?;
            pb.inc((w * h) as u64 * spp as u64);
        }
    }
    Ok(SceneEntry {
        split: split.into(),
        name: name.to_string(),
        family: family.into(),
        ref_noise_smape,
    })
}

/// Whether the noisy renders of `split` at `spp` get per-sample files.
fn keeps_samples(spec: &RenderSpec, split: &str, spp: u32) -> bool {
    spp == spec.samples_spp || (split == "test" && spec.test_samples_all)
}

/// Render noisy render `seed` at `spp` of a scene into `dir` (with its per-sample file where
/// the spec keeps one). Its random stream depends on the scene, `spp` and `seed` only, so a
/// level added to a finished dataset later gets the bytes a render with it from the start has.
fn render_noisy(dir: &Path, scene: &Scene, spec: &RenderSpec, split: &str, sseed: u64, spp: u32, seed: u32) -> Result<()> {
    let keep = keeps_samples(spec, split, spp);
    let (frame, samples) = render_image(
        scene,
        spec.size,
        spec.size,
        spp,
        hash(&[sseed, 0x5EED, spp as u64, seed as u64]),
        keep,
    );
    frame.save(&dir.join(noisy_name(spp, seed)))?;
    if let Some(samples) = samples {
        samples.save(&dir.join(samples_name(spp, seed)))?;
    }
    Ok(())
}

/// Render a whole dataset into `out`. Same spec, same bytes. Resumable: a rerun after an
/// interruption skips the finished scenes (and a finished dataset) and goes on.
pub fn render_dataset(out: &Path, spec: &RenderSpec, quiet: bool) -> Result<()> {
    spec.validate()?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    if let Some(levels) = extend::added_levels(out, spec)? {
        return extend::add_levels(out, spec, &levels, quiet);
    }
    if check_folder(out, spec)? {
        if !quiet {
            eprintln!("{}: already rendered with these settings", out.display());
        }
        return Ok(());
    }
    let pb = crate::progress::bar(spec.total_paths(), "render");
    if quiet {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut entries = Vec::new();
    let (w, h) = (spec.size, spec.size);
    let mut resumed = 0;
    for (split, i, family, sseed) in spec.scenes() {
        let name = format!("{i:03}_{family}");
        let dir: PathBuf = out.join(split).join(&name);
        let ref_spp = spec.ref_spp_for(split);
        let scene_paths =
            (w * h) as u64 * (ref_spp as u64 + spec.seeds_for(split) as u64 * spec.spp_levels().iter().map(|&s| s as u64).sum::<u64>());
        let marker = dir.join(SCENE_FILE);
        if let Some(entry) = std::fs::read_to_string(&marker)
            .ok()
            .and_then(|t| toml::from_str::<SceneEntry>(&t).ok())
        {
            pb.inc(scene_paths);
            pb.reset_eta();
            entries.push(entry);
            resumed += 1;
            continue;
        }
        let entry = render_scene(&dir, spec, split, &name, family, sseed, &pb)?;
        write_text_atomic(&marker, &toml::to_string_pretty(&entry).context("serialising scene.toml")?)?;
        entries.push(entry);
        if pb.is_hidden() && !quiet {
            // Logs get a line per scene (the bar shows the same live on a terminal).
            eprintln!(
                "render: {}",
                crate::progress::eta_line(&pb, entries.len(), spec.scenes().len(), "scenes", "paths")
            );
        }
    }
    pb.finish_and_clear();
    if resumed > 0 && !quiet {
        eprintln!("resumed: {resumed} of {} scenes were already rendered", entries.len());
    }
    write_dataset_toml(out, spec, entries)?;
    std::fs::remove_file(out.join(PROGRESS_FILE)).with_context(|| format!("removing {}", out.join(PROGRESS_FILE).display()))?;
    Ok(())
}

/// Write `out/dataset.toml` (atomically): the spec, the scenes and the conventions.
fn write_dataset_toml(out: &Path, spec: &RenderSpec, scenes: Vec<SceneEntry>) -> Result<()> {
    let meta = DatasetToml {
        generator: "decompdn-pt (built-in path tracer)".into(),
        version: GENERATOR_VERSION,
        spec,
        scenes,
        notes: vec![
            "diffuse/specular split by the lobe at the first scattering vertex; directly seen emitters and environment are diffuse",
            "direct = paths with at most one scattering vertex; indirect = the rest",
            "depth = distance along the camera ray; normal = world-space shading normal facing the camera; 0 where the ray escapes",
            "per-sample files: width = W * spp, sample s of pixel x at column x*spp + s",
            "ref_noise_smape: SMAPE of the reference against the converged image, estimated from two independent halves",
        ],
    };
    let text = toml::to_string_pretty(&meta).context("serialising dataset.toml")?;
    write_text_atomic(&out.join("dataset.toml"), &text)
}

#[cfg(test)]
mod tests;
