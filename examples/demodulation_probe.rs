//! Whether filtering the colour divided by the albedo (and multiplying the albedo back) helps a
//! filter with a small footprint on this data: the cross-bilateral filter of `eval`, on the
//! colour as rendered against on the albedo-demodulated colour, SMAPE against `ref.exr` per
//! scene family and sample count, over every seed (docs/generalisation.md, "The denoiser, not
//! the features").
//!
//! `cargo run --release --example demodulation_probe -- SPLIT [SPP,SPP,...]`
//!
//! Demodulated: `c' = c / (a + EPS)` per channel, filtered with the same weights, times
//! `a + EPS` (the frame's own albedo, noisy where the render's is).
use anyhow::{bail, Context, Result};
use decompdn::infer::classical::CrossBilateral;
use decompdn::io::channels::Buffer;
use decompdn::io::dataset::Split;
use decompdn::io::frame::Frame;
use decompdn::metrics::smape;
use std::collections::BTreeMap;
use std::path::Path;

/// Keeps the division finite where the albedo is 0 (escaped rays, black surfaces).
const EPS: f32 = 0.01;

/// A scene's family: its name after the number (`003_motion-grid` -> `motion-grid`).
fn family(scene: &str) -> &str {
    scene.split_once('_').map_or(scene, |(_, f)| f)
}

/// The cross-bilateral filter applied to `c / (a + EPS)`, remodulated by `a + EPS`.
fn demodulated(filter: &CrossBilateral, frame: &Frame, albedo: &[f32]) -> Vec<f32> {
    let mut f = frame.clone();
    let c = f.buffers.get_mut(&Buffer::Color).expect("a Frame always has color");
    c.iter_mut().zip(albedo).for_each(|(c, a)| *c /= a + EPS);
    let mut out = filter.apply(&f);
    out.iter_mut().zip(albedo).for_each(|(o, a)| *o *= a + EPS);
    out
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (split, spp) = match args.as_slice() {
        [s] => (s, vec![2, 8, 32]),
        [s, l] => {
            let spp: Result<Vec<u32>, _> = l.split(',').map(str::parse).collect();
            (s, spp.with_context(|| format!("{l:?}: give sample counts as 2,8,32"))?)
        }
        _ => bail!("usage: demodulation_probe SPLIT [SPP,SPP,...]"),
    };
    let split = Split::open(Path::new(split))?;
    let filter = CrossBilateral::default();
    // (family, spp) -> [as rendered, demodulated] SMAPE of its frames
    let mut scores: BTreeMap<(String, u32), Vec<[f64; 2]>> = BTreeMap::new();
    for scene in &split.scenes {
        let (reference, _) = Frame::load(&scene.reference)?;
        for n in scene.noisy.iter().filter(|n| spp.contains(&n.spp)) {
            let (frame, _) = Frame::load(&n.path)?;
            let albedo = frame.require(Buffer::Albedo, &n.path)?.to_vec();
            let plain = smape(&filter.apply(&frame), reference.color());
            let demod = smape(&demodulated(&filter, &frame, &albedo), reference.color());
            for key in [(family(&scene.name).to_string(), n.spp), ("all".to_string(), n.spp)] {
                scores.entry(key).or_default().push([plain, demod]);
            }
        }
    }
    println!("cross-bilateral SMAPE against ref.exr: colour as rendered, albedo-demodulated colour");
    println!(
        "{:<20} {:>4} {:>8} {:>12} {:>12}",
        "family", "spp", "frames", "as rendered", "demodulated"
    );
    for ((fam, s), all) in &scores {
        let mean = |i: usize| all.iter().map(|x| x[i]).sum::<f64>() / all.len() as f64;
        println!("{fam:<20} {s:>4} {:>8} {:>12.4} {:>12.4}", all.len(), mean(0), mean(1));
    }
    Ok(())
}
