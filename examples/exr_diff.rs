//! How far apart the colours of two EXR frames are: the largest absolute difference, the same
//! relative to the largest value of the first, and the mean relative difference per pixel
//! (|a - b| / (|a| + 1e-2)). For comparing a bf16 denoise against an fp32 one, for example:
//! `cargo run --release --example exr_diff -- a.exr b.exr`.
use anyhow::{bail, Context};
use decompdn::io::frame::Frame;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [a, b] = args.as_slice() else {
        bail!("usage: exr_diff A.exr B.exr")
    };
    let load = |p: &str| {
        Frame::load(std::path::Path::new(p))
            .with_context(|| format!("reading {p}"))
            .map(|(f, _)| f)
    };
    let (fa, fb) = (load(a)?, load(b)?);
    if (fa.width, fa.height) != (fb.width, fb.height) {
        bail!(
            "{a} is {}x{}, {b} is {}x{}: nothing to compare",
            fa.width,
            fa.height,
            fb.width,
            fb.height
        );
    }
    let (ca, cb) = (fa.color(), fb.color());
    let scale = ca.iter().fold(0f32, |m, v| m.max(v.abs()));
    let worst = ca.iter().zip(cb).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    let mean_rel = ca
        .iter()
        .zip(cb)
        .map(|(x, y)| ((x - y).abs() / (x.abs() + 1e-2)) as f64)
        .sum::<f64>()
        / ca.len() as f64;
    println!(
        "max |a - b| {worst:.3e} ({:.3e} of max |a| = {scale:.3}); mean relative difference {mean_rel:.3e}",
        worst / scale.max(f32::MIN_POSITIVE)
    );
    Ok(())
}
