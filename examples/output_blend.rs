//! SMAPE of a per-pixel blend of two methods' denoised outputs, from the EXRs `eval --out`
//! writes: `output_blend EVAL_OUT/images DATA_SPLIT "METHOD A" "METHOD B"` prints, per scene
//! family and spp, the SMAPE of w*A + (1-w)*B for w = 1, 0.75, 0.5, 0.25, 0 (the file-name
//! stems of the methods, as in the images folder, e.g. `KPAL-C__kpal-c___ensemble_of_8`).
use anyhow::{bail, Context, Result};
use decompdn::io::frame::Frame;
use decompdn::metrics::smape;
use std::collections::BTreeMap;
use std::path::Path;

const WEIGHTS: [f32; 5] = [1.0, 0.75, 0.5, 0.25, 0.0];

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [images, split, a, b] = args.as_slice() else {
        bail!("usage: output_blend EVAL_OUT/images DATA_SPLIT METHOD_A METHOD_B");
    };
    // (family, spp) -> per-weight sums and a count.
    let mut acc: BTreeMap<(String, u32), ([f64; 5], usize)> = BTreeMap::new();
    for scene in std::fs::read_dir(images)?.flatten().filter(|e| e.path().is_dir()) {
        let name = scene.file_name().to_string_lossy().to_string();
        let family = name.split_once('_').map(|(_, f)| f.to_string()).unwrap_or(name.clone());
        let (reference, _) = Frame::load(&Path::new(split).join(&name).join("ref.exr"))?;
        for entry in std::fs::read_dir(scene.path())?.flatten() {
            let file = entry.file_name().to_string_lossy().to_string();
            let Some(rest) = file.strip_prefix(&format!("{a}_")) else {
                continue;
            };
            if !rest.starts_with("spp") {
                continue;
            }
            let spp: u32 = rest[3..7].parse().with_context(|| format!("spp of {file}"))?;
            let (fa, _) = Frame::load(&entry.path())?;
            let (fb, _) = Frame::load(&scene.path().join(format!("{b}_{rest}")))?;
            let slot = acc.entry((family.clone(), spp)).or_insert(([0.0; 5], 0));
            for (k, w) in WEIGHTS.iter().enumerate() {
                let d: Vec<f32> = fa.color().iter().zip(fb.color()).map(|(x, y)| w * x + (1.0 - w) * y).collect();
                slot.0[k] += smape(&d, reference.color());
            }
            slot.1 += 1;
        }
    }
    println!("family spp n  w=1 (A)  0.75  0.5  0.25  w=0 (B)");
    let mut all: BTreeMap<u32, ([f64; 5], usize)> = BTreeMap::new();
    for ((family, spp), (sums, n)) in &acc {
        let row: Vec<String> = sums.iter().map(|s| format!("{:.4}", s / *n as f64)).collect();
        println!("{family} {spp} {n} {}", row.join(" "));
        let t = all.entry(*spp).or_insert(([0.0; 5], 0));
        (0..5).for_each(|k| t.0[k] += sums[k]);
        t.1 += n;
    }
    for (spp, (sums, n)) in &all {
        let row: Vec<String> = sums.iter().map(|s| format!("{:.4}", s / *n as f64)).collect();
        println!("ALL {spp} {n} {}", row.join(" "));
    }
    Ok(())
}
