//! A copy of a dataset split whose noisy renders follow another renderer's feature conventions,
//! for measuring how a trained model holds up when the auxiliary buffers differ from the
//! built-in renderer's (docs/generalisation.md, "Feature conventions").
//!
//! `cargo run --release --example feature_conventions -- SRC_SPLIT DST_SPLIT VARIANT`
//!
//! Variants (only the noisy pixel files change, but for `colours-bgr`; `ref.exr` is linked, per-sample files are left out):
//! - `normals-rotated`: normals turned by a fixed rotation (90 degrees about x, then 30 about
//!   y), as camera-space normals differ from world-space ones;
//! - `normals-absent`, `depth-absent`, `albedo-absent`, `features-absent`: those buffers
//!   removed from the files (`features-absent` removes all three: colour only);
//! - `normals-zero`, `depth-zero`, `albedo-zero`, `features-zero`: the same buffers kept but
//!   zero, which is what a model trained with `train.feature_dropout` is given for an absent
//!   one (so a model trained without it can be measured on the same input);
//! - `albedo-specular-zero`: albedo set to 0 where the reference's radiance is at least 95%
//!   specular (mirrors, glass, metals), as renderers that report no albedo for delta and
//!   conductor lobes write it;
//! - `depth-planar`: depth scaled by the cosine of each pixel's angle to the image centre's
//!   ray (camera-plane z instead of ray distance, for a 40 degree field of view);
//! - `depth-background-1e10`: depth 1e10 where no sample hit a surface (the built-in renderer
//!   writes 0 there), as Blender writes its Z pass;
//! - `depth-flat`: depth 1 where the normal marks a surface hit (longer than 1/2), 0 elsewhere: a
//!   stand-in for an absent depth that keeps the background apart, unlike zeros;
//! - `depth-negative`: depth negated (camera-space z of a camera looking down -z);
//! - `colours-bgr`: R and B swapped in the colour, its components and the albedo, of the noisy
//!   renders and of the reference alike (the one variant that writes its own `ref.exr`): the
//!   same light transport in another palette, for a model's dependence on the built-in
//!   renderer's colours;
//! - `features-reference`: albedo, normal and depth taken from `ref.exr` (the converged
//!   features, as a prefilter that removed all their noise would give): what the features'
//!   own noise (motion blur, depth of field, glass, anti-aliasing) costs a model.
use anyhow::{bail, Context, Result};
use decompdn::data::colour_permutation::permute_frame;
use decompdn::data::feature_augment::{specular_mask, zero_albedo_where};
use decompdn::io::channels::Buffer;
use decompdn::io::dataset::Split;
use decompdn::io::frame::Frame;
use std::path::Path;

const VARIANTS: [&str; 16] = [
    "normals-rotated",
    "normals-absent",
    "depth-absent",
    "albedo-absent",
    "features-absent",
    "normals-zero",
    "depth-zero",
    "albedo-zero",
    "features-zero",
    "albedo-specular-zero",
    "depth-planar",
    "depth-background-1e10",
    "depth-negative",
    "depth-flat",
    "colours-bgr",
    "features-reference",
];

/// R and B swapped (`colours-bgr`).
const BGR: [usize; 3] = [2, 1, 0];

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [src, dst, variant] = args.as_slice() else {
        bail!(
            "usage: feature_conventions SRC_SPLIT DST_SPLIT VARIANT (one of {})",
            VARIANTS.join(", ")
        );
    };
    if !VARIANTS.contains(&variant.as_str()) {
        bail!("unknown variant {variant:?}; use one of {}", VARIANTS.join(", "));
    }
    let split = Split::open(Path::new(src))?;
    let mut files = 0;
    for scene in &split.scenes {
        let dir = Path::new(dst).join(&scene.name);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let reference = std::fs::canonicalize(&scene.reference).with_context(|| format!("resolving {}", scene.reference.display()))?;
        let link = dir.join("ref.exr");
        let (refer, _) = Frame::load(&scene.reference)?;
        if variant == "colours-bgr" {
            let mut swapped = refer.clone();
            permute_frame(&mut swapped, BGR);
            swapped.save(&link)?;
        } else if !link.exists() {
            std::os::unix::fs::symlink(&reference, &link).with_context(|| format!("linking {}", link.display()))?;
        }
        for noisy in &scene.noisy {
            let (mut frame, _) = Frame::load(&noisy.path)?;
            perturb(&mut frame, &refer, variant)
                .with_context(|| format!("{} (reference {})", noisy.path.display(), scene.reference.display()))?;
            frame.save(&dir.join(noisy.path.file_name().expect("a noisy render is a file")))?;
            files += 1;
        }
    }
    println!(
        "{files} noisy renders of {} scenes written to {dst} ({variant})",
        split.scenes.len()
    );
    Ok(())
}

fn perturb(frame: &mut Frame, reference: &Frame, variant: &str) -> Result<()> {
    let hw = frame.pixels();
    match variant {
        "normals-rotated" => {
            let n = frame.buffers.get_mut(&Buffer::Normal).context("no normal buffer to rotate")?;
            let (a, b) = (90f32.to_radians(), 30f32.to_radians());
            for p in 0..hw {
                let (x, y, z) = (n[p], n[hw + p], n[2 * hw + p]);
                // About x by a, then about y by b.
                let (y1, z1) = (y * a.cos() - z * a.sin(), y * a.sin() + z * a.cos());
                let (x2, z2) = (x * b.cos() + z1 * b.sin(), -x * b.sin() + z1 * b.cos());
                n[p] = x2;
                n[hw + p] = y1;
                n[2 * hw + p] = z2;
            }
        }
        "features-reference" => {
            for b in [Buffer::Albedo, Buffer::Normal, Buffer::Depth] {
                let clean = reference
                    .get(b)
                    .with_context(|| format!("the reference has no {} buffer", b.name()))?;
                frame.buffers.insert(b, clean.to_vec());
            }
        }
        "normals-absent" => drop_buffers(frame, &[Buffer::Normal]),
        "depth-absent" => drop_buffers(frame, &[Buffer::Depth]),
        "albedo-absent" => drop_buffers(frame, &[Buffer::Albedo]),
        "features-absent" => drop_buffers(frame, &[Buffer::Albedo, Buffer::Normal, Buffer::Depth]),
        "normals-zero" => zero_buffers(frame, &[Buffer::Normal]),
        "depth-zero" => zero_buffers(frame, &[Buffer::Depth]),
        "albedo-zero" => zero_buffers(frame, &[Buffer::Albedo]),
        "features-zero" => zero_buffers(frame, &[Buffer::Albedo, Buffer::Normal, Buffer::Depth]),
        "albedo-specular-zero" => {
            // The same rule as training's `train.specular_albedo_zero`.
            let mask = specular_mask(reference).context("the reference has no specular buffer")?;
            frame.get(Buffer::Albedo).context("no albedo buffer")?;
            zero_albedo_where(frame, &mask);
        }
        "depth-planar" => {
            let (w, h) = (frame.width, frame.height);
            let focal = 0.5 * w.max(h) as f32 / 20f32.to_radians().tan();
            let d = frame.buffers.get_mut(&Buffer::Depth).context("no depth buffer")?;
            for y in 0..h {
                for x in 0..w {
                    let (dx, dy) = (x as f32 + 0.5 - 0.5 * w as f32, y as f32 + 0.5 - 0.5 * h as f32);
                    d[y * w + x] *= focal / (focal * focal + dx * dx + dy * dy).sqrt();
                }
            }
        }
        "depth-background-1e10" => {
            let d = frame.buffers.get_mut(&Buffer::Depth).context("no depth buffer")?;
            d.iter_mut().filter(|v| **v == 0.0).for_each(|v| *v = 1e10);
        }
        "colours-bgr" => permute_frame(frame, BGR),
        "depth-flat" => {
            let n = frame.get(Buffer::Normal).context("no normal buffer")?.to_vec();
            let d = frame.buffers.get_mut(&Buffer::Depth).context("no depth buffer")?;
            for (p, v) in d.iter_mut().enumerate() {
                let len2 = n[p] * n[p] + n[hw + p] * n[hw + p] + n[2 * hw + p] * n[2 * hw + p];
                *v = if len2 > 0.25 { 1.0 } else { 0.0 };
            }
        }
        "depth-negative" => {
            let d = frame.buffers.get_mut(&Buffer::Depth).context("no depth buffer")?;
            d.iter_mut().for_each(|v| *v = -*v);
        }
        _ => unreachable!("checked against VARIANTS"),
    }
    Ok(())
}

fn drop_buffers(frame: &mut Frame, buffers: &[Buffer]) {
    for b in buffers {
        frame.buffers.remove(b);
    }
}

fn zero_buffers(frame: &mut Frame, buffers: &[Buffer]) {
    for b in buffers {
        if let Some(v) = frame.buffers.get_mut(b) {
            v.iter_mut().for_each(|x| *x = 0.0);
        }
    }
}
