//! Training augmentations of the auxiliary features, for models that must hold up on other
//! renderers' buffers (docs/generalisation.md, "Feature conventions"):
//! - **normal rotation** (`train.rotate_normals`): each example's normals turned by one
//!   uniformly random rotation. Renderers disagree on the frame normals are written in (world
//!   space with y or z up, camera space), and a model trained on one frame's absolute
//!   directions loses quality in another; a rotated example keeps the normals' differences
//!   across the image (the edges they mark) and drops their direction.
//! - **feature dropout** (`train.feature_dropout = p`): each of albedo, normal and depth
//!   replaced by zeros with probability `p`, independently, so that the model also learns to
//!   denoise without them (an absent buffer is given as zeros at inference).
//!
//! - **albedo 0 on specular surfaces** (`train.specular_albedo_zero = p`): with probability
//!   `p` an example's albedo is zeroed where the reference is specular ([`specular_mask`]), as
//!   renderers that report no albedo for delta and conductor lobes write it; a model that
//!   divides by the albedo (`model.demodulate_albedo`) otherwise never sees such an edge.
//!
//! They draw from their own random stream, so a run with none sees exactly the crops it saw
//! before they existed.

use crate::config::TrainConfig;
use crate::data::inputs::{Render, FEATURES};
use crate::io::channels::Buffer;
use crate::io::frame::Frame;
use crate::rng::{hash, Rng};

/// A uniformly random rotation matrix (Shoemake's uniform unit quaternion).
pub fn random_rotation(rng: &mut Rng) -> [[f32; 3]; 3] {
    let (u1, u2, u3) = (rng.f32(), rng.f32(), rng.f32());
    let tau = 2.0 * std::f32::consts::PI;
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let (x, y, z, w) = (
        a * (tau * u2).sin(),
        a * (tau * u2).cos(),
        b * (tau * u3).sin(),
        b * (tau * u3).cos(),
    );
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// Multiply every normal of a `[3, H, W]` plane by `m`.
pub fn rotate_normals(plane: &mut [f32], m: &[[f32; 3]; 3]) {
    let hw = plane.len() / 3;
    for p in 0..hw {
        let n = [plane[p], plane[hw + p], plane[2 * hw + p]];
        for (c, row) in m.iter().enumerate() {
            plane[c * hw + p] = row[0] * n[0] + row[1] * n[1] + row[2] * n[2];
        }
    }
}

/// Apply `f` to buffer `b` of every frame.
fn each_plane(frames: &mut [&mut Frame], b: Buffer, f: impl Fn(&mut Vec<f32>)) {
    for frame in frames.iter_mut() {
        if let Some(v) = frame.buffers.get_mut(&b) {
            f(v);
        }
    }
}

/// The share of a pixel's radiance that must be specular for [`specular_mask`]: 95%.
pub const SPECULAR_SHARE: f32 = 0.95;

/// The pixels of `reference` whose specular radiance is at least [`SPECULAR_SHARE`] of its
/// colour (summed over the channels; pixels with no radiance are not specular), or `None`
/// when it has no specular buffer.
pub fn specular_mask(reference: &Frame) -> Option<Vec<bool>> {
    let spec = reference.get(Buffer::Specular)?;
    let color = reference.color();
    let hw = reference.pixels();
    let sum = |v: &[f32], p: usize| v[p] + v[hw + p] + v[2 * hw + p];
    Some(
        (0..hw)
            .map(|p| sum(color, p) > 0.0 && sum(spec, p) >= SPECULAR_SHARE * sum(color, p))
            .collect(),
    )
}

/// Zero the albedo of `frame` where `mask` is set.
pub fn zero_albedo_where(frame: &mut Frame, mask: &[bool]) {
    if let Some(a) = frame.buffers.get_mut(&Buffer::Albedo) {
        let hw = mask.len();
        for (p, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
            for c in 0..3 {
                a[c * hw + p] = 0.0;
            }
        }
    }
}

/// Augment the features of example `i` of `step`'s batch as `cfg` asks (nothing by default):
/// the render's pixels and every sample alike. `specular`: the [`specular_mask`] of the
/// example's reference crop, which `train.specular_albedo_zero` needs.
pub fn augment_features(r: &mut Render, cfg: &TrainConfig, step: usize, i: usize, specular: Option<&[bool]>) {
    let mut frames: Vec<&mut Frame> = std::iter::once(&mut r.frame).chain(r.samples.iter_mut().flatten()).collect();
    augment_frames(&mut frames, cfg, step, i, specular);
}

/// The same augmentation of the reference crop of example `i` (the feature prefilter's
/// target): the rotation, the dropped buffers and the zeroed albedo its input got.
pub fn augment_reference_features(reference: &mut Frame, cfg: &TrainConfig, step: usize, i: usize, specular: Option<&[bool]>) {
    augment_frames(&mut [reference], cfg, step, i, specular);
}

fn augment_frames(frames: &mut [&mut Frame], cfg: &TrainConfig, step: usize, i: usize, specular: Option<&[bool]>) {
    let mut rng = Rng::new(hash(&[cfg.seed, step as u64, i as u64, 0xFEA7]));
    if cfg.rotate_normals {
        let m = random_rotation(&mut rng);
        each_plane(frames, Buffer::Normal, |v| rotate_normals(v, &m));
    }
    if cfg.feature_dropout > 0.0 {
        for b in FEATURES {
            if rng.chance(cfg.feature_dropout as f32) {
                each_plane(frames, b, |v| v.iter_mut().for_each(|x| *x = 0.0));
            }
        }
    }
    if cfg.specular_albedo_zero > 0.0 && rng.chance(cfg.specular_albedo_zero as f32) {
        let mask = specular.expect("train.specular_albedo_zero: the sampler passes the reference's specular mask");
        for f in frames.iter_mut() {
            zero_albedo_where(f, mask);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_rotations_are_orthonormal_and_spread() {
        let mut rng = Rng::new(7);
        let mut mean_z = [0f64; 3];
        let n = 4000;
        for _ in 0..n {
            let m = random_rotation(&mut rng);
            for i in 0..3 {
                for j in 0..3 {
                    let dot: f32 = (0..3).map(|k| m[i][k] * m[j][k]).sum();
                    assert!((dot - if i == j { 1.0 } else { 0.0 }).abs() < 1e-5, "rows {i},{j}: {dot}");
                }
            }
            let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
                + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
            assert!((det - 1.0).abs() < 1e-5, "a rotation, not a reflection: det {det}");
            // Where the z axis goes: uniform on the sphere, so each coordinate has mean 0.
            for (c, z) in mean_z.iter_mut().enumerate() {
                *z += m[c][2] as f64 / n as f64;
            }
        }
        assert!(mean_z.iter().all(|z| z.abs() < 0.05), "rotated z axis is biased: {mean_z:?}");
    }

    #[test]
    fn rotation_by_hand_and_lengths_kept() {
        // 90 degrees about z: x -> y, y -> -x.
        let m = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
        // Two pixels: (1, 0, 0) and (0.6, 0, 0.8).
        let mut plane = vec![1.0, 0.6, 0.0, 0.0, 0.0, 0.8];
        rotate_normals(&mut plane, &m);
        assert_eq!(plane, vec![0.0, 0.0, 1.0, 0.6, 0.0, 0.8]);
    }

    fn render() -> Render {
        let mut f = Frame::new(4, 2);
        for (b, v) in [
            (Buffer::Color, 0.5),
            (Buffer::Albedo, 0.7),
            (Buffer::Normal, 0.577),
            (Buffer::Depth, 0.3),
        ] {
            f.buffers.insert(b, vec![v; b.channels() * 8]);
        }
        Render::new(f, None)
    }

    #[test]
    fn off_by_default_and_deterministic() {
        let cfg = TrainConfig::default();
        let mut r = render();
        augment_features(&mut r, &cfg, 3, 1, None);
        assert_eq!(r.frame, render().frame, "no augmentation unless configured");
        let cfg = TrainConfig {
            rotate_normals: true,
            feature_dropout: 0.5,
            ..TrainConfig::default()
        };
        let (mut a, mut b) = (render(), render());
        augment_features(&mut a, &cfg, 3, 1, None);
        augment_features(&mut b, &cfg, 3, 1, None);
        assert_eq!(a.frame, b.frame, "the same (seed, step, example) gives the same augmentation");
        assert_eq!(a.frame.get(Buffer::Color), render().frame.get(Buffer::Color), "colour untouched");
    }

    #[test]
    fn dropout_zeroes_each_feature_at_its_rate_and_rotation_keeps_lengths() {
        let cfg = TrainConfig {
            rotate_normals: true,
            feature_dropout: 0.25,
            ..TrainConfig::default()
        };
        let mut dropped = [0usize; 3];
        let n = 2000;
        for i in 0..n {
            let mut r = render();
            augment_features(&mut r, &cfg, 0, i, None);
            for (k, b) in FEATURES.iter().enumerate() {
                let v = r.frame.get(*b).unwrap();
                if v.iter().all(|x| *x == 0.0) {
                    dropped[k] += 1;
                } else if *b == Buffer::Normal {
                    let len = (v[0] * v[0] + v[8] * v[8] + v[16] * v[16]).sqrt();
                    assert!((len - 0.577f32 * 3f32.sqrt()).abs() < 1e-4, "length {len}");
                } else {
                    assert!(v.iter().all(|x| *x != 0.0), "{} partly zeroed", b.name());
                }
            }
        }
        for (k, d) in dropped.iter().enumerate() {
            let rate = *d as f64 / n as f64;
            assert!((rate - 0.25).abs() < 0.04, "{}: dropped at rate {rate}", FEATURES[k].name());
        }
    }

    /// The reference crop of an example gets its input's augmentation: the same rotation of
    /// the normals and the same buffers dropped, for every example of a batch.
    #[test]
    fn the_reference_gets_its_inputs_augmentation() {
        let cfg = TrainConfig {
            rotate_normals: true,
            feature_dropout: 0.3,
            ..TrainConfig::default()
        };
        let mut some_dropped = false;
        for i in 0..40 {
            let mut input = render();
            let mut reference = render().frame;
            augment_features(&mut input, &cfg, 5, i, None);
            augment_reference_features(&mut reference, &cfg, 5, i, None);
            for b in FEATURES {
                assert_eq!(input.frame.get(b), reference.get(b), "example {i}: {}", b.name());
                some_dropped |= reference.get(b).unwrap().iter().all(|x| *x == 0.0);
            }
            assert_ne!(
                reference.get(Buffer::Normal),
                render().frame.get(Buffer::Normal),
                "example {i}: not rotated"
            );
            assert_eq!(reference.get(Buffer::Color), render().frame.get(Buffer::Color));
        }
        assert!(some_dropped, "dropout never drew in 40 examples");
    }

    /// A pixel is specular where the specular radiance is at least 95% of the colour, summed
    /// over the channels: by hand on four pixels (one black).
    #[test]
    fn specular_mask_by_hand() {
        let mut f = Frame::new(4, 1);
        // Colour per pixel (the same in every channel): 1, 1, 2, 0; specular: 0.95, 0.9, 2, 0.
        let color = [1.0, 1.0, 2.0, 0.0];
        let spec = [0.95, 0.9, 2.0, 0.0];
        f.buffers.insert(Buffer::Color, color.repeat(3));
        assert_eq!(specular_mask(&f), None, "no specular buffer, no mask");
        f.buffers.insert(Buffer::Specular, spec.repeat(3));
        assert_eq!(specular_mask(&f), Some(vec![true, false, true, false]));
    }

    /// `train.specular_albedo_zero`: in about its share of the examples the albedo is 0
    /// exactly where the mask is set, elsewhere it is untouched; the other buffers never
    /// change, and the reference crop gets what its input got.
    #[test]
    fn specular_albedo_zero_at_its_rate_where_the_mask_is() {
        let cfg = TrainConfig {
            specular_albedo_zero: 0.3,
            ..TrainConfig::default()
        };
        let mask: Vec<bool> = (0..8).map(|p| p % 3 == 0).collect();
        let mut zeroed = 0;
        let n = 2000;
        for i in 0..n {
            let mut r = render();
            let mut reference = render().frame;
            augment_features(&mut r, &cfg, 2, i, Some(&mask));
            augment_reference_features(&mut reference, &cfg, 2, i, Some(&mask));
            let a = r.frame.get(Buffer::Albedo).unwrap();
            assert_eq!(Some(a), reference.get(Buffer::Albedo), "example {i}");
            let hit = a[0] == 0.0;
            zeroed += hit as usize;
            for c in 0..3 {
                for (p, m) in mask.iter().enumerate() {
                    let want = if hit && *m { 0.0 } else { 0.7 };
                    assert_eq!(a[c * 8 + p], want, "example {i}, channel {c}, pixel {p}");
                }
            }
            for b in [Buffer::Color, Buffer::Normal, Buffer::Depth] {
                assert_eq!(r.frame.get(b), render().frame.get(b), "{}", b.name());
            }
        }
        let rate = zeroed as f64 / n as f64;
        assert!((rate - 0.3).abs() < 0.04, "zeroed at rate {rate}");
    }
}
