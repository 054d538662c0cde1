//! What an evaluation finds: one record per (method, scene, spp, seed), the means per
//! (method, spp), the multi-seed variance, the time per megapixel; the JSON document.

use serde::Serialize;
use std::collections::BTreeMap;

/// Seconds per megapixel of one method, over every frame it denoised in this run.
#[derive(Debug, Clone, Serialize)]
pub struct Timing {
    pub method: String,
    pub seconds_per_megapixel: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Record {
    pub method: String,
    pub scene: String,
    pub spp: u32,
    pub seed: u32,
    pub smape: f64,
    pub relmse: f64,
    pub psnr: f64,
    /// Why the output is degenerate (see the module docs), or null.
    pub degenerate: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub method: String,
    pub spp: u32,
    /// Means over scenes and seeds (degenerate outputs excluded when `exclude_degenerate`).
    pub smape: f64,
    pub relmse: f64,
    pub psnr: f64,
    pub count: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct Variance {
    pub method: String,
    pub spp: u32,
    /// Per-pixel variance across seeds of the outputs, averaged over pixels, channels, scenes.
    pub variance: f64,
    /// The same, each pixel divided by reference^2 + 0.01.
    pub relative_variance: f64,
}

/// The JSON document of `eval --format json` (and `results.json` under `--out`).
#[derive(Debug, Clone, Serialize)]
pub struct EvalResults {
    pub data: String,
    pub methods: Vec<String>,
    pub spp: Vec<u32>,
    pub seeds: u32,
    pub checkpoint: String,
    pub exclude_degenerate: bool,
    pub definitions: BTreeMap<String, String>,
    pub summary: Vec<Summary>,
    pub records: Vec<Record>,
    pub variance: Vec<Variance>,
    pub degenerate: Vec<Record>,
    /// Time per megapixel of every row, measured on this machine in this run.
    pub timing: Vec<Timing>,
    /// Index in `methods` of the first trained run (the rows before it are references).
    pub first_run: usize,
    /// The Open Image Denoise library of the OIDN rows and its version, when there are any.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub oidn: Option<String>,
    /// The factor every noisy render's and reference's radiance was multiplied by
    /// (`--exposure`; 1: as on disk).
    #[serde(skip_serializing_if = "is_one")]
    pub exposure: f32,
    /// For each of `methods`, the number of symmetries of the frame its outputs are the mean
    /// over (`--ensemble` or the run's inference.ensemble; 1: plain inference).
    #[serde(skip_serializing_if = "is_plain")]
    pub ensembles: Vec<usize>,
}

fn is_plain(v: &[usize]) -> bool {
    v.iter().all(|&n| n == 1)
}

fn is_one(v: &f32) -> bool {
    *v == 1.0
}

pub fn definitions() -> BTreeMap<String, String> {
    [
        (
            "smape",
            "mean over pixels and channels of |d-r| / (|d| + |r| + 0.01), linear radiance",
        ),
        ("relmse", "mean of (d-r)^2 / (r^2 + 0.01), linear radiance"),
        (
            "psnr",
            "10 log10(1 / MSE) of tonemapped images, tonemap (x/(1+x))^(1/2.2) clamped to [0,1]",
        ),
        (
            "variance",
            "per-pixel variance across seeds of the denoised images, averaged; relative: divided by r^2 + 0.01 per pixel",
        ),
        (
            "degenerate",
            "a learned output with a non-finite pixel or a SMAPE above the noisy input's on the same image",
        ),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect()
}

/// Means over scenes and seeds of every (method, spp); degenerate records left out when
/// `exclude_degenerate`. No record left (all excluded): NaN, printed as n/a, never 0.
pub fn summarise(methods: &[String], spp: &[u32], records: &[Record], exclude_degenerate: bool) -> Vec<Summary> {
    let mut summary = Vec::new();
    for m in methods {
        for &level in spp {
            let sel: Vec<&Record> = records
                .iter()
                .filter(|x| &x.method == m && x.spp == level && !(exclude_degenerate && x.degenerate.is_some()))
                .collect();
            let n = if sel.is_empty() { f64::NAN } else { sel.len() as f64 };
            summary.push(Summary {
                method: m.clone(),
                spp: level,
                smape: sel.iter().map(|x| x.smape).sum::<f64>() / n,
                relmse: sel.iter().map(|x| x.relmse).sum::<f64>() / n,
                psnr: sel.iter().map(|x| x.psnr).sum::<f64>() / n,
                count: sel.len(),
            });
        }
    }
    summary
}
