//! `decompdn inspect`: what is in an EXR file or a dataset folder.

use crate::io::channels::Buffer;
use crate::io::dataset::{Dataset, Split};
use crate::io::exr::{read_exr, ExrChannels};
use anyhow::Result;
use std::fmt::Write;
use std::path::Path;

pub fn inspect(path: &Path) -> Result<String> {
    if path.is_dir() {
        // A dataset root, or a single split folder.
        if path.join("train").is_dir() || path.join("val").is_dir() || path.join("test").is_dir() {
            return inspect_dataset(path);
        }
        let split = Split::open(path)?;
        let mut out = String::new();
        describe_split(&mut out, &split)?;
        return Ok(out);
    }
    inspect_file(path)
}

pub fn inspect_file(path: &Path) -> Result<String> {
    let exr = read_exr(path)?;
    let mut out = String::new();
    writeln!(
        out,
        "{}: {}x{}, {} channels",
        path.display(),
        exr.width,
        exr.height,
        exr.channels.len()
    )?;
    writeln!(
        out,
        "{:<16} {:>12} {:>12} {:>12} {:>8} {:>8}",
        "channel", "min", "max", "mean", "NaN", "Inf"
    )?;
    for (name, v) in &exr.channels {
        let (mut min, mut max, mut sum, mut n, mut nan, mut inf) = (f32::INFINITY, f32::NEG_INFINITY, 0f64, 0usize, 0, 0);
        for &x in v {
            if x.is_nan() {
                nan += 1;
            } else if x.is_infinite() {
                inf += 1;
            } else {
                min = min.min(x);
                max = max.max(x);
                sum += x as f64;
                n += 1;
            }
        }
        let mean = if n > 0 { sum / n as f64 } else { f64::NAN };
        writeln!(out, "{name:<16} {min:>12.5} {max:>12.5} {mean:>12.5} {nan:>8} {inf:>8}")?;
    }
    let present = buffers_present(&exr);
    writeln!(
        out,
        "decompdn buffers found: {}",
        if present.is_empty() {
            "none".to_string()
        } else {
            present.join(", ")
        }
    )?;
    Ok(out)
}

fn inspect_dataset(root: &Path) -> Result<String> {
    let ds = Dataset::open(root)?;
    let mut out = String::new();
    writeln!(out, "dataset {}", root.display())?;
    if let Ok(meta) = std::fs::read_to_string(root.join("dataset.toml")) {
        if let Some(line) = meta.lines().find(|l| l.starts_with("generator")) {
            writeln!(out, "  {line}")?;
        }
    }
    for split in &ds.splits {
        describe_split(&mut out, split)?;
    }
    Ok(out)
}

fn describe_split(out: &mut String, split: &Split) -> Result<()> {
    let mut spp: Vec<u32> = split.scenes.iter().flat_map(|s| s.spp_levels()).collect();
    spp.sort();
    spp.dedup();
    let mut seeds: Vec<u32> = split.scenes.iter().flat_map(|s| s.noisy.iter().map(|n| n.seed)).collect();
    seeds.sort();
    seeds.dedup();
    let with_samples = split.scenes.iter().filter(|s| s.noisy.iter().any(|n| n.samples.is_some())).count();
    writeln!(
        out,
        "split {}: {} scenes; spp levels {:?}; seeds {:?}; per-sample files in {} scenes",
        split.name,
        split.scenes.len(),
        spp,
        seeds,
        with_samples
    )?;
    // Buffers: read the header channels of the first scene's first noisy render and reference.
    if let Some(scene) = split.scenes.first() {
        for (what, file) in [
            ("reference", Some(&scene.reference)),
            ("noisy", scene.noisy.first().map(|n| &n.path)),
        ] {
            let Some(file) = file else { continue };
            let exr = read_exr(file)?;
            let present = buffers_present(&exr);
            writeln!(
                out,
                "  {what} buffers ({}): {} [{}x{}]",
                file.file_name().unwrap().to_string_lossy(),
                present.join(", "),
                exr.width,
                exr.height
            )?;
        }
    }
    let mut bad_total = 0;
    for scene in &split.scenes {
        let files =
            std::iter::once(&scene.reference).chain(scene.noisy.iter().flat_map(|n| std::iter::once(&n.path).chain(n.samples.as_ref())));
        let bad: Vec<String> = files
            .filter(|f| crate::io::exr::check_header(f).is_err())
            .map(|f| f.file_name().unwrap_or_default().to_string_lossy().to_string())
            .collect();
        bad_total += bad.len();
        if bad.is_empty() {
            writeln!(out, "  {}: {} noisy renders", scene.name, scene.noisy.len())?;
        } else {
            writeln!(
                out,
                "  {}: {} noisy renders; NOT READABLE as OpenEXR: {}",
                scene.name,
                scene.noisy.len() - bad.iter().filter(|b| *b != "ref.exr" && !b.ends_with(".samples.exr")).count(),
                bad.join(", ")
            )?;
        }
    }
    if bad_total > 0 {
        writeln!(
            out,
            "split {}: {bad_total} files are not readable OpenEXR (re-render or replace them)",
            split.name
        )?;
    }
    Ok(())
}

/// The decompdn buffers whose channels are all in the file.
fn buffers_present(exr: &ExrChannels) -> Vec<&'static str> {
    Buffer::ALL
        .iter()
        .filter(|b| b.channel_names().iter().all(|c| exr.channels.contains_key(*c)))
        .map(|b| b.name())
        .collect()
}
