//! The formats of `eval`: tables (plain or Markdown), CSV records, JSON.

use super::results::EvalResults;
use anyhow::Result;
use std::fmt::Write;

/// A table cell: the value, or "n/a" where there is none (every record excluded).
fn cell(v: f64, prec: usize) -> String {
    if v.is_finite() {
        format!("{v:.prec$}")
    } else {
        "n/a".to_string()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    Table,
    Md,
    Csv,
    Json,
}

/// Render the results in a format.
pub fn format(res: &EvalResults, fmt: Format) -> Result<String> {
    let mut s = String::new();
    match fmt {
        Format::Json => s = serde_json::to_string_pretty(res)?,
        Format::Csv => csv(&mut s, res)?,
        Format::Table | Format::Md => {
            let t = Tables {
                res,
                md: fmt == Format::Md,
                width: res.methods.iter().map(|m| m.len()).max().unwrap_or(6).max(8),
            };
            t.metrics(&mut s)?;
            t.timing(&mut s)?;
            t.variance(&mut s)?;
            let scenes = t.per_scene(&mut s)?;
            t.footer(&mut s, scenes)?;
        }
    }
    Ok(s)
}

fn csv(s: &mut String, res: &EvalResults) -> std::fmt::Result {
    writeln!(s, "method,scene,spp,seed,smape,relmse,psnr,degenerate")?;
    for r in &res.records {
        writeln!(
            s,
            "{},{},{},{},{:.6},{:.6},{:.4},{}",
            r.method,
            r.scene,
            r.spp,
            r.seed,
            r.smape,
            r.relmse,
            r.psnr,
            r.degenerate.as_deref().unwrap_or("")
        )?;
    }
    Ok(())
}

/// The tables of one result set, plain (`md` false, columns padded to `width`) or Markdown.
struct Tables<'a> {
    res: &'a EvalResults,
    md: bool,
    width: usize,
}

impl Tables<'_> {
    /// A table's title and its header row of spp levels.
    fn header(&self, s: &mut String, title: &str) -> std::fmt::Result {
        let (res, width) = (self.res, self.width);
        writeln!(s, "\n{title}")?;
        if self.md {
            writeln!(
                s,
                "| method | {} |",
                res.spp.iter().map(|p| format!("{p} spp")).collect::<Vec<_>>().join(" | ")
            )?;
            writeln!(s, "|---|{}", "---:|".repeat(res.spp.len()))
        } else {
            writeln!(
                s,
                "{:<width$} {}",
                "method",
                res.spp.iter().map(|p| format!("{:>10}", format!("{p} spp"))).collect::<String>()
            )
        }
    }

    /// One row: the method and a value per spp level.
    fn row(&self, s: &mut String, name: &str, vals: Vec<f64>, prec: usize) -> std::fmt::Result {
        let width = self.width;
        if self.md {
            writeln!(
                s,
                "| {name} | {} |",
                vals.iter().map(|v| cell(*v, prec)).collect::<Vec<_>>().join(" | ")
            )
        } else {
            writeln!(
                s,
                "{name:<width$} {}",
                vals.iter().map(|v| format!("{:>10}", cell(*v, prec))).collect::<String>()
            )
        }
    }

    /// SMAPE, relMSE and PSNR per method and spp.
    fn metrics(&self, s: &mut String) -> std::fmt::Result {
        let res = self.res;
        let get = |m: &str, p: u32| res.summary.iter().find(|x| x.method == m && x.spp == p).unwrap();
        for (title, f, prec) in [
            ("SMAPE (lower is better)", 0usize, 4usize),
            ("relMSE (lower is better)", 1, 4),
            ("PSNR dB (higher is better)", 2, 2),
        ] {
            self.header(s, title)?;
            for m in &res.methods {
                let vals = res.spp.iter().map(|&p| {
                    let x = get(m, p);
                    [x.smape, x.relmse, x.psnr][f]
                });
                self.row(s, m, vals.collect(), prec)?;
            }
        }
        Ok(())
    }

    /// Time per megapixel (one number per row, over every frame of this run), and which OIDN.
    fn timing(&self, s: &mut String) -> std::fmt::Result {
        let (res, md, width) = (self.res, self.md, self.width);
        writeln!(
            s,
            "\nTime per megapixel on this machine (s/MP, every frame of this run){}",
            if md { "" } else { ":" }
        )?;
        if md {
            writeln!(s, "| method | s/MP |\n|---|---:|")?;
        }
        for t in &res.timing {
            if md {
                writeln!(s, "| {} | {:.3} |", t.method, t.seconds_per_megapixel)?;
            } else {
                writeln!(s, "{:<width$} {:>10.3}", t.method, t.seconds_per_megapixel)?;
            }
        }
        if let Some(o) = &res.oidn {
            writeln!(
                s,
                "\nOIDN rows: {o}, CPU device, hdr on; prefiltered: albedo and normal denoised by their own RT filters, then cleanAux."
            )?;
        }
        Ok(())
    }

    /// The multi-seed relative variance, when there are several seeds.
    fn variance(&self, s: &mut String) -> std::fmt::Result {
        let res = self.res;
        if res.variance.is_empty() {
            return Ok(());
        }
        self.header(
            s,
            &format!("Multi-seed relative variance across {} seeds (lower is more stable)", res.seeds),
        )?;
        for m in &res.methods {
            let vals = res.spp.iter().map(|&p| {
                res.variance
                    .iter()
                    .find(|v| &v.method == m && v.spp == p)
                    .map(|v| v.relative_variance)
                    .unwrap_or(f64::NAN)
            });
            self.row(s, m, vals.collect(), 6)?;
        }
        Ok(())
    }

    /// Per-scene SMAPE, averaged over seeds; returns the number of scenes.
    fn per_scene(&self, s: &mut String) -> Result<usize, std::fmt::Error> {
        let res = self.res;
        let mut scenes: Vec<String> = res.records.iter().map(|r| r.scene.clone()).collect();
        scenes.sort();
        scenes.dedup();
        for scene in &scenes {
            self.header(s, &format!("SMAPE on {scene}"))?;
            for m in &res.methods {
                let vals = res.spp.iter().map(|&p| {
                    let sel: Vec<f64> = res
                        .records
                        .iter()
                        .filter(|r| &r.method == m && r.spp == p && &r.scene == scene)
                        .map(|r| r.smape)
                        .collect();
                    sel.iter().sum::<f64>() / sel.len().max(1) as f64
                });
                self.row(s, m, vals.collect(), 4)?;
            }
        }
        Ok(scenes.len())
    }

    /// The definitions, what the means are over, and every degenerate output.
    fn footer(&self, s: &mut String, scenes: usize) -> std::fmt::Result {
        let (res, md) = (self.res, self.md);
        writeln!(s)?;
        for (k, v) in &res.definitions {
            writeln!(s, "{}{k}: {v}", if md { "- " } else { "" })?;
        }
        writeln!(
            s,
            "{}means over {} scene(s) x {} seed(s); checkpoint: {}; degenerate outputs: {} ({})",
            if md { "- " } else { "" },
            scenes,
            res.seeds,
            res.checkpoint,
            res.degenerate.len(),
            if res.exclude_degenerate {
                "excluded from the means"
            } else {
                "included in the means; --exclude-degenerate drops them"
            }
        )?;
        if res.exposure != 1.0 {
            writeln!(
                s,
                "{}radiance of every noisy render and reference multiplied by {} (--exposure)",
                if md { "- " } else { "" },
                res.exposure
            )?;
        }
        if res.ensembles.iter().any(|&n| n != 1) {
            writeln!(
                s,
                "{}\"ensemble of N\": the run's output is the per-pixel median of its outputs on N symmetries of each frame (flips, transposes; --ensemble, or the run's inference.ensemble)",
                if md { "- " } else { "" },
            )?;
        }
        for d in &res.degenerate {
            writeln!(
                s,
                "{}degenerate: {} {} spp {} seed {}: {}",
                if md { "- " } else { "  " },
                d.method,
                d.scene,
                d.spp,
                d.seed,
                d.degenerate.as_deref().unwrap_or("")
            )?;
        }
        Ok(())
    }
}
