//! What `eval --out` writes besides results.json: each learned output as EXR, one strip per
//! scene (every row side by side, then the reference), and the plots.

use super::results::{EvalResults, Summary};
use super::{CLASSICAL, NOISY, OIDN, OIDN_PREFILTERED};
use crate::io::frame::Frame;
use crate::io::png::Rgb8;
use anyhow::Result;
use std::path::Path;

fn slug(name: &str) -> String {
    name.chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' })
        .collect()
}

/// `images/SCENE/METHOD_sppNNNN_seedNN.exr`: a learned method's output.
pub fn save_output(dir: &Path, method: &str, scene: &str, spp: u32, seed: u32, out: &[f32], w: usize, h: usize) -> Result<()> {
    let mut f = Frame::new(w, h);
    f.buffers.insert(crate::io::channels::Buffer::Color, out.to_vec());
    f.save(
        &dir.join("images")
            .join(scene)
            .join(format!("{}_spp{spp:04}_seed{seed:02}.exr", slug(method))),
    )
}

/// `images/SCENE_sppNNNN.png`: the seed-0 output of every row, then the reference, upscaled
/// to about 256 px high.
pub fn save_strip(dir: &Path, scene: &str, spp: u32, first_outputs: &[&[f32]], reference: &[f32], w: usize, h: usize) -> Result<()> {
    let k = (256 / w.max(h)).max(1);
    let n = first_outputs.len();
    let mut strip = Rgb8::new(w * k * (n + 1), h * k, [0, 0, 0]);
    for (m, out) in first_outputs.iter().enumerate() {
        strip.blit(&Rgb8::from_linear(out, w, h).upscale(k), m * w * k, 0);
    }
    strip.blit(&Rgb8::from_linear(reference, w, h).upscale(k), n * w * k, 0);
    strip.save(&dir.join("images").join(format!("{scene}_spp{spp:04}.png")))
}

/// The colour of a table row, the same in every plot: the reference rows (noisy input,
/// cross-bilateral, the two OIDN rows) have their own; runs take the rest in order.
pub fn color_for(method: &str, run_index: usize) -> [u8; 3] {
    match method {
        NOISY => crate::io::plot::COLORS[7],
        CLASSICAL => crate::io::plot::COLORS[5],
        OIDN => crate::io::plot::COLORS[6],
        OIDN_PREFILTERED => crate::io::plot::COLORS[4],
        // The runs' rows: eight colours none of the reference rows has, then again.
        _ => crate::io::plot::COLORS[[0, 1, 2, 3, 8, 9, 10, 11][run_index % 8]],
    }
}

pub fn write_plots(dir: &Path, res: &EvalResults) -> Result<()> {
    use crate::io::plot::{plot, Labels, Series};
    let pts = |m: &str, f: &dyn Fn(&Summary) -> f64| {
        res.summary
            .iter()
            .filter(|s| s.method == m)
            .map(|s| (s.spp as f64, f(s)))
            .collect::<Vec<_>>()
    };
    let draw = |file: &str, points: &[Vec<(f64, f64)>], labels: &Labels| {
        let series: Vec<Series> = points
            .iter()
            .enumerate()
            .map(|(i, p)| Series {
                points: p,
                color: color_for(&res.methods[i], i.saturating_sub(res.first_run)),
                label: &res.methods[i],
            })
            .collect();
        plot(&dir.join(file), &series, true, labels)
    };
    let smape: Vec<Vec<(f64, f64)>> = res.methods.iter().map(|m| pts(m, &|s| s.smape)).collect();
    draw(
        "smape_vs_spp.png",
        &smape,
        &Labels {
            title: "SMAPE vs spp",
            x: "samples per pixel (spp)",
            y: "SMAPE (mean over scenes and seeds)",
        },
    )?;
    if !res.variance.is_empty() {
        let var: Vec<Vec<(f64, f64)>> = res
            .methods
            .iter()
            .map(|m| {
                res.variance
                    .iter()
                    .filter(|v| &v.method == m)
                    .map(|v| (v.spp as f64, v.relative_variance))
                    .collect()
            })
            .collect();
        draw(
            "variance_vs_spp.png",
            &var,
            &Labels {
                title: "multi-seed relative variance",
                x: "samples per pixel (spp)",
                y: "relative variance across seeds",
            },
        )?;
    }
    Ok(())
}
