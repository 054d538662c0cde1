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
use decompdn::model::prefilter::FeatureError;
use decompdn::run_dir::open::{Checkpoint, TrainedRun};
use std::collections::BTreeMap;
use std::path::Path;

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
    // (family, spp) -> the errors of its frames
    let mut errors: BTreeMap<(String, u32), Vec<FeatureError>> = BTreeMap::new();
    for scene in &split.scenes {
        let (reference, _) = Frame::load(&scene.reference)?;
        for b in [Buffer::Albedo, Buffer::Normal] {
            reference.require(b, &scene.reference)?;
        }
        for n in scene.noisy.iter().filter(|n| n.seed == 0 && spp.contains(&n.spp)) {
            let mut warnings = Vec::new();
            let render = Render::load(&n.path, None, &mut warnings)?;
            for b in [Buffer::Albedo, Buffer::Normal] {
                render.frame.require(b, &n.path)?;
            }
            let out = decompdn::infer::denoise_frame(&run.model, &render, &device, None)?;
            let p = out.prefiltered.expect("a model with a prefilter gives its features");
            let e = FeatureError::of(&render.frame, &p, &reference).expect("both frames have albedo and normal");
            for key in [(family(&scene.name).to_string(), n.spp), ("all".to_string(), n.spp)] {
                errors.entry(key).or_default().push(e);
            }
        }
    }
    println!("mean absolute error against ref.exr (seed 0), as rendered -> prefiltered");
    println!("{:<20} {:>4} {:>8} {:>21} {:>21}", "family", "spp", "frames", "albedo", "normal");
    for ((fam, s), all) in &errors {
        let e = FeatureError::mean(all).expect("one frame or more");
        println!(
            "{fam:<20} {s:>4} {:>8} {:>9.4} -> {:<9.4} {:>9.4} -> {:<9.4}",
            all.len(),
            e.albedo[0],
            e.albedo[1],
            e.normal[0],
            e.normal[1]
        );
    }
    Ok(())
}
