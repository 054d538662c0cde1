//! The multi-seed variance study (supplemental Figure 3): how much a method's output changes
//! between noisy renders of the same scene with different seeds.

use super::results::Variance;
use std::collections::BTreeMap;

/// Per-pixel variance across seeds (population variance), averaged; and relative to r^2+0.01.
pub fn seed_variance(outs: &[Vec<f32>], r: &[f32]) -> (f64, f64) {
    let n = outs.len() as f64;
    let (mut v, mut rv) = (0.0, 0.0);
    for i in 0..r.len() {
        let mean = outs.iter().map(|o| o[i] as f64).sum::<f64>() / n;
        let var = outs.iter().map(|o| (o[i] as f64 - mean).powi(2)).sum::<f64>() / n;
        v += var;
        rv += var / ((r[i] as f64).powi(2) + 0.01);
    }
    (v / r.len() as f64, rv / r.len() as f64)
}

/// The per-scene seed variances of every (method, spp), summed over scenes.
#[derive(Default)]
pub struct VarianceSums {
    sums: BTreeMap<(usize, u32), Sum>,
}

#[derive(Default)]
struct Sum {
    variance: f64,
    relative: f64,
    scenes: usize,
}

impl VarianceSums {
    /// Add one scene: the outputs of method `m` at `spp` for every seed, and the reference.
    pub fn add(&mut self, m: usize, spp: u32, outs: &[Vec<f32>], reference: &[f32]) {
        let (v, rv) = seed_variance(outs, reference);
        let e = self.sums.entry((m, spp)).or_default();
        e.variance += v;
        e.relative += rv;
        e.scenes += 1;
    }

    /// Means over scenes, named by `methods`.
    pub fn means(self, methods: &[String]) -> Vec<Variance> {
        self.sums
            .into_iter()
            .map(|((m, spp), s)| Variance {
                method: methods[m].clone(),
                spp,
                variance: s.variance / s.scenes as f64,
                relative_variance: s.relative / s.scenes as f64,
            })
            .collect()
    }
}
