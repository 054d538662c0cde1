//! The rows of an evaluation: the reference rows (the noisy input, the cross-bilateral filter,
//! and with `--oidn` the two Open Image Denoise rows), then the trained runs, which the
//! degenerate rule applies to.

use super::{EvalArgs, CLASSICAL, NOISY, OIDN, OIDN_PREFILTERED};
use crate::data::inputs::{absent_features, check_buffers, fill_absent_features, Render};
use crate::infer::classical::CrossBilateral;
use crate::infer::ensemble::{denoise_ensemble, Ensemble};
use crate::infer::oidn::Oidn;
use crate::run_dir::TrainedRun;
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// What makes one row's outputs.
enum Row {
    Noisy,
    Classical,
    Oidn {
        prefilter: bool,
    },
    /// Index into `Rows::runs`, and the symmetries its outputs are combined over.
    Run(usize, Ensemble),
}

pub struct Rows {
    /// Table names, one per row.
    pub names: Vec<String>,
    rows: Vec<Row>,
    runs: Vec<TrainedRun>,
    classical: CrossBilateral,
    pub oidn: Option<Oidn>,
}

impl Rows {
    /// The reference rows and the runs of `args` (each given once).
    pub fn open(args: &EvalArgs) -> Result<Rows> {
        let mut runs = Vec::new();
        let mut seen: Vec<PathBuf> = Vec::new();
        for r in &args.runs {
            let canon = std::fs::canonicalize(r).unwrap_or_else(|_| r.clone());
            if seen.contains(&canon) {
                bail!("--run {} is given twice; give each run once", r.display());
            }
            seen.push(canon);
            runs.push(TrainedRun::open(r, args.checkpoint, &args.device)?);
        }
        let oidn = if args.oidn {
            Some(Oidn::load(args.oidn_lib.as_deref())?)
        } else {
            None
        };
        let mut names = vec![NOISY.to_string(), CLASSICAL.to_string()];
        let mut rows = vec![Row::Noisy, Row::Classical];
        if oidn.is_some() {
            names.extend([OIDN.to_string(), OIDN_PREFILTERED.to_string()]);
            rows.extend([Row::Oidn { prefilter: false }, Row::Oidn { prefilter: true }]);
        }
        // Each run once per ensemble size (`--ensemble`, else its config's inference.ensemble),
        // the sizes of one run side by side.
        let run_names = super::unique_names(&runs.iter().map(|r| (r.name.clone(), r.dir.clone())).collect::<Vec<_>>());
        for (i, name) in run_names.into_iter().enumerate() {
            let own = [Ensemble::configured(&runs[i].config.inference)];
            for &e in args.ensembles.as_deref().unwrap_or(&own) {
                names.push(match e.size() {
                    1 => name.clone(),
                    n => format!("{name}, ensemble of {n}"),
                });
                rows.push(Row::Run(i, e));
            }
        }
        Ok(Rows {
            names,
            rows,
            runs,
            classical: CrossBilateral::default(),
            oidn,
        })
    }

    /// Index of the first trained run (the rows before it are references).
    pub fn first_run(&self) -> usize {
        self.rows.iter().position(|r| matches!(r, Row::Run(..))).unwrap_or(self.rows.len())
    }

    /// The symmetries each row's outputs are averaged over (1 for the reference rows).
    pub fn ensembles(&self) -> Vec<usize> {
        self.rows
            .iter()
            .map(|r| match r {
                Row::Run(_, e) => e.size(),
                _ => 1,
            })
            .collect()
    }

    /// Whether the row is a trained run (the degenerate rule applies to it).
    pub fn is_learned(&self, m: usize) -> bool {
        matches!(self.rows[m], Row::Run(..))
    }

    /// Whether any run is sample-based (the inputs must carry their per-sample files).
    pub fn need_samples(&self) -> bool {
        self.runs.iter().any(|r| r.model.is_sample_based())
    }

    /// Row `m`'s output on `input` (read from `source`, named in errors).
    pub fn denoise(&self, m: usize, input: &Render, source: &Path, args: &EvalArgs) -> Result<Vec<f32>> {
        let noisy = &input.frame;
        match self.rows[m] {
            Row::Noisy => Ok(noisy.color().to_vec()),
            Row::Classical => Ok(self.classical.apply(noisy)),
            Row::Oidn { prefilter } => self
                .oidn
                .as_ref()
                .expect("OIDN rows exist only with the library")
                .denoise_frame(noisy, prefilter),
            Row::Run(i, ensemble) => {
                let run = &self.runs[i];
                let absent = !absent_features(noisy).is_empty();
                let filled;
                let input = if run.accepts_absent_features() && absent {
                    // Pixel methods only (S-LD has no feature dropout): the samples are not read.
                    let mut frame = noisy.clone();
                    fill_absent_features(&mut frame);
                    filled = Render {
                        frame,
                        samples: None,
                        exposure: input.exposure,
                        albedo_filled: input.albedo_filled,
                    };
                    &filled
                } else {
                    input
                };
                check_buffers(&input.frame, run.config.model.user_decomposition, source).with_context(|| {
                    if absent {
                        format!(
                            "{} ({}) was trained with every feature buffer (no train.feature_dropout) and needs them all",
                            run.dir.display(),
                            run.name
                        )
                    } else {
                        format!("{} ({}) reads that buffer", run.dir.display(), run.name)
                    }
                })?;
                Ok(denoise_ensemble(&run.model, input, &args.device, args.tiling, ensemble)?.image)
            }
        }
    }
}
