//! The training log's plot (the log itself is part of the run folder: `run_dir::log`).

use crate::run_dir::log::smooth;
use crate::run_dir::LogRow;
use anyhow::Result;
use std::path::Path;

/// Training loss (blue, moving average over 5 rows) and validation SMAPE (orange) vs step.
pub fn plot_log(path: &Path, rows: &[LogRow]) -> Result<()> {
    let train = smooth(rows, 5);
    let val: Vec<(f64, f64)> = rows.iter().filter_map(|r| r.val_smape.map(|v| (r.step as f64, v))).collect();
    use crate::io::plot::{plot, Labels, Series, COLORS};
    plot(
        path,
        &[
            Series {
                points: &train,
                color: COLORS[0],
                label: "train loss",
            },
            Series {
                points: &val,
                color: COLORS[1],
                label: "val SMAPE",
            },
        ],
        false,
        &Labels {
            title: "training and validation loss",
            x: "training step",
            y: "SMAPE (log scale)",
        },
    )
}
