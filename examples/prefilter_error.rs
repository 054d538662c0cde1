//! How far a run's feature prefilter (`model.feature_prefilter`) brings the noisy albedo and
//! normal towards the reference's: the mean absolute error of each against `ref.exr`, as
//! rendered and as prefiltered, per scene family and sample count, over seed 0 of every scene
//! (docs/generalisation.md, "A learned feature prefilter").
//!
//! `cargo run --release --example prefilter_error -- RUN SPLIT [SPP,SPP,...]`
use anyhow::{bail, Context, Result};
use decompdn::data::inputs::Render;
use decompdn::io::channels::Buffer;
use decompdn::io::dataset::Split;
use decompdn::io::frame::Frame;
use decompdn::run_dir::open::{Checkpoint, TrainedRun};
use std::collections::BTreeMap;
use std::path::Path;

/// Mean |a - b| over a plane.
fn mae(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs() as f64).sum::<f64>() / a.len() as f64
}

/// A scene's family: its name after the number (`003_motion-grid` -> `motion-grid`).
fn family(scene: &str) -> &str {
    scene.split_once('_').map_or(scene, |(_, f)| f)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (run, split, spp) = match args.as_slice() {
        [r, s] => (r, s, vec![2, 8, 32]),
        [r, s, l] => {
            let spp: Result<Vec<u32>, _> = l.split(',').map(str::parse).collect();
            (r, s, spp.with_context(|| format!("{l:?}: give sample counts as 2,8,32"))?)
        }
        _ => bail!("usage: prefilter_error RUN SPLIT [SPP,SPP,...]"),
    };
    let device = decompdn::backend::cpu();
    let run = TrainedRun::open(Path::new(run), Checkpoint::Best, &device)?;
    if !run.model.has_prefilter() {
        bail!(
            "{}: its model has no feature prefilter (model.feature_prefilter)",
            run.dir.display()
        );
    }
    let split = Split::open(Path::new(split))?;
    // (family, spp) -> sums of [albedo noisy, albedo prefiltered, normal noisy, normal prefiltered], count
    let mut sums: BTreeMap<(String, u32), ([f64; 4], usize)> = BTreeMap::new();
    for scene in &split.scenes {
        let (reference, _) = Frame::load(&scene.reference)?;
        for n in scene.noisy.iter().filter(|n| n.seed == 0 && spp.contains(&n.spp)) {
            let mut warnings = Vec::new();
            let render = Render::load(&n.path, None, &mut warnings)?;
            let out = decompdn::infer::denoise_frame(&run.model, &render, &device, None)?;
            let p = out.prefiltered.expect("a model with a prefilter gives its features");
            let hw = out.width * out.height;
            let mut e = [0f64; 4];
            for (k, (b, range)) in [(Buffer::Albedo, 0..3 * hw), (Buffer::Normal, 3 * hw..6 * hw)]
                .into_iter()
                .enumerate()
            {
                let want = reference.require(b, &scene.reference)?;
                e[2 * k] = mae(render.frame.require(b, &n.path)?, want);
                e[2 * k + 1] = mae(&p[range], want);
            }
            for key in [(family(&scene.name).to_string(), n.spp), ("all".to_string(), n.spp)] {
                let entry = sums.entry(key).or_insert(([0.0; 4], 0));
                entry.0.iter_mut().zip(e).for_each(|(s, v)| *s += v);
                entry.1 += 1;
            }
        }
    }
    println!("mean absolute error against ref.exr (seed 0), as rendered -> prefiltered");
    println!("{:<20} {:>4} {:>8} {:>21} {:>21}", "family", "spp", "frames", "albedo", "normal");
    for ((fam, s), (e, n)) in &sums {
        let m = |i: usize| e[i] / *n as f64;
        println!(
            "{fam:<20} {s:>4} {n:>8} {:>9.4} -> {:<9.4} {:>9.4} -> {:<9.4}",
            m(0),
            m(1),
            m(2),
            m(3)
        );
    }
    Ok(())
}
