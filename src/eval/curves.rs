//! `decompdn curves`: training and validation loss of several runs in one plot (the
//! supplemental's Figure 2 compares Ours-C4 and S-LD-C4 this way), read from each run's
//! `log.csv`. The training loss is a moving average over `smooth` logged rows, as the
//! supplemental smooths its curves; validation SMAPE is drawn as logged.

use crate::io::plot::{plot, Labels, Series, COLORS};
use crate::run_dir::log::smooth;
use crate::run_dir::read_log;
use anyhow::{bail, Result};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// One run's curves.
pub struct Curves {
    pub name: String,
    pub train: Vec<(f64, f64)>,
    pub val: Vec<(f64, f64)>,
}

pub fn load(run: &Path, window: usize) -> Result<Curves> {
    let log = run.join("log.csv");
    if !log.is_file() {
        bail!("{}: no log.csv here; pass a run folder that `decompdn train` wrote", run.display());
    }
    let rows = read_log(&log, usize::MAX)?;
    if rows.is_empty() {
        bail!(
            "{}: no logged steps yet (the first row is written after `log_every` steps)",
            log.display()
        );
    }
    let name = run
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| run.display().to_string());
    Ok(Curves {
        name,
        train: smooth(&rows, window),
        val: rows.iter().filter_map(|r| r.val_smape.map(|v| (r.step as f64, v))).collect(),
    })
}

/// Plot every run's curves into `out` (PNG) and return a summary table (markdown).
pub fn curves(runs: &[PathBuf], out: &Path, window: usize) -> Result<String> {
    let all: Vec<Curves> = runs.iter().map(|r| load(r, window)).collect::<Result<_>>()?;
    let labels: Vec<(String, String)> = all
        .iter()
        .map(|c| (format!("{} train", c.name), format!("{} val", c.name)))
        .collect();
    let mut series = Vec::new();
    for (i, (c, (lt, lv))) in all.iter().zip(&labels).enumerate() {
        series.push(Series {
            points: &c.train,
            color: COLORS[(2 * i) % COLORS.len()],
            label: lt,
        });
        series.push(Series {
            points: &c.val,
            color: COLORS[(2 * i + 1) % COLORS.len()],
            label: lv,
        });
    }
    plot(
        out,
        &series,
        false,
        &Labels {
            title: "training loss (smoothed) and validation SMAPE",
            x: "training step",
            y: "SMAPE (log scale)",
        },
    )?;
    let mut s = String::new();
    writeln!(
        s,
        "| run | steps | final train loss (smoothed over {window} rows) | best val SMAPE | at step | final val SMAPE |"
    )?;
    writeln!(s, "|---|---|---|---|---|---|")?;
    for c in &all {
        let last_step = c.train.last().map(|p| p.0).unwrap_or(0.0);
        let last_train = c.train.last().map(|p| format!("{:.4}", p.1)).unwrap_or_else(|| "-".into());
        let best = c.val.iter().copied().min_by(|a, b| a.1.total_cmp(&b.1)); // the first minimum
        let (best_v, best_at) = best
            .map(|b| (format!("{:.4}", b.1), format!("{}", b.0)))
            .unwrap_or(("-".into(), "-".into()));
        let fin = c.val.last().map(|p| format!("{:.4}", p.1)).unwrap_or_else(|| "-".into());
        writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} |",
            c.name, last_step, last_train, best_v, best_at, fin
        )?;
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run_dir::LogRow;

    fn row(step: usize, loss: f64) -> LogRow {
        LogRow {
            step,
            train_loss: loss,
            val_smape: None,
            lr: 1e-3,
            penalty_weight: 0.0,
            elapsed_s: 0.0,
        }
    }

    #[test]
    fn moving_average_by_hand() {
        let rows = [row(1, 1.0), row(2, 3.0), row(3, f64::NAN), row(4, 5.0)];
        let s = smooth(&rows, 2);
        // (1), (1+3)/2, (3 + NaN skipped)/1, (NaN skipped + 5)/1
        assert_eq!(s, vec![(1.0, 1.0), (2.0, 2.0), (3.0, 3.0), (4.0, 5.0)]);
        assert_eq!(smooth(&rows, 1)[1], (2.0, 3.0));
    }
}
