//! Renderers disagree on the albedo of specular surfaces. The built-in renderer writes the
//! tint of a mirror, metal or glass hit, close to 1 for clear glass and mirrors. That is what
//! Open Image Denoise asks for: the reflectivity, or 1 for perfect specular surfaces. Other
//! renderers report no albedo for delta and conductor lobes and write 0 there
//! (docs/generalisation.md, "Feature conventions").
//!
//! A model that divides by the albedo (`model.demodulate_albedo`) cannot take that 0: it
//! divides the radiance by `EPS` and spreads the result into the diffuse neighbours. So, as
//! part of the input transform ([`crate::data::transform`]), an albedo of 0 in every channel on
//! a surface hit is read as 1, OIDN's value for such surfaces. A pixel counts as a surface hit
//! when its normal has length above 1/2; the built-in renderer and OIDN's files write a zero
//! normal where the ray escapes, and there the albedo 0 is kept.
//!
//! Training references get the same reading (`data::sampler`), so a feature prefilter's target
//! follows the convention of its inputs.
//!
//! Inputs without this pattern do not change: the built-in renderer's frames have no such
//! pixel, because diffuse albedos are at least 0.015 and escaped rays have zero normals. A
//! frame whose albedo is 0 on *every* surface pixel is left alone too. That is how an absent
//! buffer is given to a model trained with `train.feature_dropout` (`data::inputs`), not a
//! convention.
//!
//! The cost: a truly black diffuse surface (albedo exactly 0) is also read as white. Its
//! radiance is then filtered as it is, not demodulated, which is harmless where it is near
//! black.

use crate::io::channels::Buffer;
use crate::io::frame::Frame;
use std::path::Path;

/// An albedo at or below this in every channel counts as 0. The loader clamps albedo to
/// [0, 1], and half-float files write small values exactly.
pub const ZERO: f32 = 1e-4;

/// What such an albedo is read as: white, OIDN's albedo for perfect specular surfaces.
pub const FILL: f32 = 1.0;

/// A normal longer than this marks a surface hit. A pixel whose samples all escaped has
/// length 0, one whose samples all hit has length 1, and a mix of the two falls between.
pub const HIT_NORMAL_LENGTH: f32 = 0.5;

/// Which pixels of a frame have albedo 0 on a surface hit, or `None` when the frame has no
/// albedo or normal buffer, or when every hit has albedo 0 (an absent albedo given as zeros).
pub fn zero_albedo_hits(frame: &Frame) -> Option<Vec<bool>> {
    let albedo = frame.get(Buffer::Albedo)?;
    let normal = frame.get(Buffer::Normal)?;
    let hw = frame.pixels();
    let channel = |buf: &[f32], c: usize, i: usize| buf[c * hw + i];
    let mut any_albedo_on_hits = false;
    let mask: Vec<bool> = (0..hw)
        .map(|i| {
            let n2: f32 = (0..3).map(|c| channel(normal, c, i).powi(2)).sum();
            if n2 <= HIT_NORMAL_LENGTH * HIT_NORMAL_LENGTH {
                return false;
            }
            let zero = (0..3).all(|c| channel(albedo, c, i) <= ZERO);
            any_albedo_on_hits |= !zero;
            zero
        })
        .collect();
    any_albedo_on_hits.then_some(mask)
}

/// Read albedo 0 on surface hits as [`FILL`] (the module's rule); returns the number of
/// pixels changed. Idempotent.
pub fn fill_specular_albedo(frame: &mut Frame) -> usize {
    let Some(mask) = zero_albedo_hits(frame) else {
        return 0;
    };
    let hw = frame.pixels();
    let albedo = frame.buffers.get_mut(&Buffer::Albedo).expect("zero_albedo_hits found an albedo");
    let mut filled = 0;
    for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
        for c in 0..3 {
            albedo[c * hw + i] = FILL;
        }
        filled += 1;
    }
    filled
}

/// The notice for a frame in which [`fill_specular_albedo`] changed `filled` of `pixels`.
pub fn notice(source: &Path, filled: usize, pixels: usize) -> String {
    format!(
        "notice: {}: albedo 0 on {filled} surface pixels ({:.2}% of the frame), as renderers that write no albedo for specular surfaces give it; read as {FILL} there, Open Image Denoise's albedo for perfect specular surfaces (docs/generalisation.md, \"Feature conventions\")",
        source.display(),
        100.0 * filled as f64 / pixels.max(1) as f64
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4x1 frame from per-pixel albedo (grey) and normal length (along z).
    fn frame(albedo: [f32; 4], normal: [f32; 4]) -> Frame {
        let mut f = Frame::new(4, 1);
        let planar = |v: [f32; 4], channels: [bool; 3]| -> Vec<f32> {
            channels.iter().flat_map(|on| v.map(|x| if *on { x } else { 0.0 })).collect()
        };
        f.buffers.insert(Buffer::Albedo, planar(albedo, [true; 3]));
        f.buffers.insert(Buffer::Normal, planar(normal, [false, false, true]));
        f
    }

    fn albedo_of(f: &Frame) -> Vec<f32> {
        f.get(Buffer::Albedo).unwrap()[..4].to_vec()
    }

    #[test]
    fn zero_albedo_on_hits_reads_as_white() {
        // Pixel 0: a diffuse hit; 1: albedo 0 on a hit (filled); 2: albedo 0 where the ray
        // escaped (kept); 3: a dark but non-zero albedo on a hit (kept).
        let mut f = frame([0.5, 0.0, 0.0, 0.02], [1.0, 1.0, 0.0, 1.0]);
        assert_eq!(fill_specular_albedo(&mut f), 1);
        assert_eq!(albedo_of(&f), vec![0.5, 1.0, 0.0, 0.02]);
        let g = f.get(Buffer::Albedo).unwrap();
        assert_eq!((g[4 + 1], g[8 + 1]), (1.0, 1.0), "every channel is filled");
        // Idempotent.
        assert_eq!(fill_specular_albedo(&mut f), 0);
    }

    #[test]
    fn the_threshold_and_a_half_hit_pixel() {
        // Pixel 0: albedo ZERO exactly (counts as 0); 1: just above it (kept); 2: a normal of
        // length 0.5 (half the samples escaped: not a hit); 3: a diffuse hit.
        let mut f = frame([ZERO, 2.0 * ZERO, 0.0, 0.5], [1.0, 1.0, 0.5, 1.0]);
        assert_eq!(fill_specular_albedo(&mut f), 1);
        assert_eq!(albedo_of(&f), vec![FILL, 2.0 * ZERO, 0.0, 0.5]);
    }

    #[test]
    fn an_absent_albedo_given_as_zeros_is_left_alone() {
        let mut f = frame([0.0; 4], [1.0, 1.0, 0.0, 1.0]);
        assert_eq!(zero_albedo_hits(&f), None);
        assert_eq!(fill_specular_albedo(&mut f), 0);
        assert_eq!(albedo_of(&f), vec![0.0; 4]);
    }

    #[test]
    fn a_render_reads_its_frame_and_samples_by_the_convention() {
        // The pixel frame and each per-sample frame are filled by the rule on their own;
        // the render keeps the pixel frame's count for the notices.
        let pixels = frame([0.5, 0.0, 0.0, 0.5], [1.0, 1.0, 0.0, 1.0]);
        let samples = vec![
            frame([0.5, 0.0, 0.0, 0.5], [1.0, 1.0, 0.0, 1.0]),
            frame([0.5, 0.0, 0.3, 0.0], [1.0, 0.0, 1.0, 1.0]),
        ];
        let r = crate::data::inputs::Render::new(pixels, Some(samples));
        assert_eq!(r.albedo_filled, 1);
        assert_eq!(albedo_of(&r.frame), vec![0.5, 1.0, 0.0, 0.5]);
        let s = r.samples.as_ref().unwrap();
        assert_eq!(albedo_of(&s[0]), vec![0.5, 1.0, 0.0, 0.5]);
        assert_eq!(albedo_of(&s[1]), vec![0.5, 0.0, 0.3, 1.0]);
        // Crops keep the whole frame's count.
        assert_eq!(r.crop(0, 0, 2, 1).albedo_filled, 1);
    }

    #[test]
    fn without_normals_nothing_counts_as_a_hit() {
        let mut f = frame([0.5, 0.0, 0.0, 0.5], [1.0; 4]);
        f.buffers.remove(&Buffer::Normal);
        assert_eq!(fill_specular_albedo(&mut f), 0);
        // And zero normals (an absent normal buffer given as zeros) are no hits either.
        let mut f = frame([0.5, 0.0, 0.0, 0.5], [0.0; 4]);
        assert_eq!(fill_specular_albedo(&mut f), 0);
    }
}
