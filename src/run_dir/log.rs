//! `log.csv` of a run: one row per logged interval (step, configured training loss without
//! the variance penalty averaged over the interval, validation SMAPE where validated, learning
//! rate, penalty weight, wall-clock seconds).

use super::write_atomic;
use anyhow::Result;
use std::io::Write;
use std::path::Path;

#[derive(Debug, Clone)]
pub struct LogRow {
    pub step: usize,
    pub train_loss: f64,
    pub val_smape: Option<f64>,
    pub lr: f64,
    pub penalty_weight: f64,
    pub elapsed_s: f64,
}

const LOG_HEADER: &str = "step,train_loss,val_smape,lr,penalty_weight,elapsed_s";

/// Read an existing log, dropping rows after `upto` (written after the checkpoint we resume).
pub fn read_log(path: &Path, upto: usize) -> Result<Vec<LogRow>> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(Vec::new());
    };
    let mut rows = Vec::new();
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != 6 {
            continue;
        }
        let step: usize = f[0].parse().unwrap_or(usize::MAX);
        if step > upto {
            continue;
        }
        rows.push(LogRow {
            step,
            train_loss: f[1].parse().unwrap_or(f64::NAN),
            val_smape: f[2].parse().ok(),
            lr: f[3].parse().unwrap_or(f64::NAN),
            penalty_weight: f[4].parse().unwrap_or(f64::NAN),
            elapsed_s: f[5].parse().unwrap_or(f64::NAN),
        });
    }
    Ok(rows)
}

pub fn write_log(path: &Path, rows: &[LogRow]) -> Result<()> {
    let mut s = Vec::new();
    writeln!(s, "{LOG_HEADER}")?;
    for r in rows {
        writeln!(
            s,
            "{},{:.6},{},{:.3e},{},{:.2}",
            r.step,
            r.train_loss,
            r.val_smape.map(|v| format!("{v:.6}")).unwrap_or_default(),
            r.lr,
            r.penalty_weight,
            r.elapsed_s
        )?;
    }
    write_atomic(path, &s)
}

/// Moving average of the last `window` finite values, one point per logged row.
pub fn smooth(rows: &[LogRow], window: usize) -> Vec<(f64, f64)> {
    let window = window.max(1);
    (0..rows.len())
        .filter_map(|i| {
            let lo = (i + 1).saturating_sub(window);
            let w: Vec<f64> = rows[lo..=i].iter().map(|r| r.train_loss).filter(|v| v.is_finite()).collect();
            (!w.is_empty()).then(|| (rows[i].step as f64, w.iter().sum::<f64>() / w.len() as f64))
        })
        .collect()
}
