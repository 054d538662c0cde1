//! The built-in data source: a small physically based path tracer and random scene generator
//! that writes datasets in the layout of DESIGN §3 (`decompdn render`).

pub mod generate;
pub mod math;
pub mod scene;
pub mod tracer;

use crate::channels::Buffer;
use crate::dataset::{noisy_name, samples_name};
use crate::frame::Frame;
use anyhow::{bail, Context, Result};
use math::{hash, Vec3};
use rayon::prelude::*;
use scene::Scene;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tracer::{render_pixel, Sample};

/// Version of the generator; recorded in dataset.toml and part of the default cache key.
/// 2: grid texture fix. 3: the default dataset's test split has per-sample files at every spp
/// level (same images as 2).
pub const GENERATOR_VERSION: u32 = 3;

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
                    generate::FAMILIES[(sseed % 3) as usize]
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
                px * (self.ref_spp as u64 + self.seeds_for(split) as u64 * self.spp_levels().iter().map(|&s| s as u64).sum::<u64>())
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

#[derive(Serialize)]
struct SceneEntry {
    split: String,
    name: String,
    family: String,
}

/// Render a whole dataset into `out`. Same spec, same bytes.
pub fn render_dataset(out: &Path, spec: &RenderSpec, quiet: bool) -> Result<()> {
    spec.validate()?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let pb = crate::progress::bar(spec.total_paths(), "render");
    if quiet {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut entries = Vec::new();
    let (w, h) = (spec.size, spec.size);
    for (split, i, family, sseed) in spec.scenes() {
        let name = format!("{i:03}_{family}");
        let dir: PathBuf = out.join(split).join(&name);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let scene = generate::generate(family, sseed);
        pb.set_message(format!("{split}/{name}"));
        let (reference, _) = render_image(&scene, w, h, spec.ref_spp, hash(&[sseed, 0xEEF]), false);
        reference.save(&dir.join("ref.exr"))?;
        pb.inc((w * h) as u64 * spec.ref_spp as u64);
        for spp in spec.spp_levels() {
            for s in 0..spec.seeds_for(split) {
                let keep = spp == spec.samples_spp || (split == "test" && spec.test_samples_all);
                let (frame, samples) = render_image(&scene, w, h, spp, hash(&[sseed, 0x5EED, spp as u64, s as u64]), keep);
                frame.save(&dir.join(noisy_name(spp, s)))?;
                if let Some(samples) = samples {
                    samples.save(&dir.join(samples_name(spp, s)))?;
                }
                pb.inc((w * h) as u64 * spp as u64);
            }
        }
        entries.push(SceneEntry {
            split: split.into(),
            name,
            family: family.into(),
        });
    }
    pb.finish_and_clear();
    let meta = DatasetToml {
        generator: "decompdn-pt (built-in path tracer)".into(),
        version: GENERATOR_VERSION,
        spec,
        scenes: entries,
        notes: vec![
            "diffuse/specular split by the lobe at the first scattering vertex; directly seen emitters and environment are diffuse",
            "direct = paths with at most one scattering vertex; indirect = the rest",
            "depth = distance along the camera ray; normal = world-space shading normal facing the camera; 0 where the ray escapes",
            "per-sample files: width = W * spp, sample s of pixel x at column x*spp + s",
        ],
    };
    let text = toml::to_string_pretty(&meta).context("serialising dataset.toml")?;
    std::fs::write(out.join("dataset.toml"), text).with_context(|| format!("writing {}", out.join("dataset.toml").display()))?;
    Ok(())
}

#[cfg(test)]
mod tests;
