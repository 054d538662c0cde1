//! Scoring one output against its reference, and the degenerate rule (supplemental §4): a
//! learned method's output is degenerate when it has a non-finite pixel or a SMAPE above the
//! noisy input's on the same image.

use super::results::Record;
use crate::metrics;

/// Why an output of a learned method is degenerate, or None.
pub fn degenerate(out: &[f32], smape: f64, noisy_smape: f64) -> Option<String> {
    if out.iter().any(|v| !v.is_finite()) {
        Some("non-finite pixels".to_string())
    } else if smape > noisy_smape {
        Some(format!("SMAPE {smape:.4} above the noisy input's {noisy_smape:.4}"))
    } else {
        None
    }
}

/// Which image a record scores.
pub struct Image<'a> {
    pub scene: &'a str,
    pub spp: u32,
    pub seed: u32,
    pub reference: &'a [f32],
    /// SMAPE of the noisy input on this image (the degenerate rule's bound).
    pub noisy_smape: f64,
}

/// The record of `method`'s output on `image`; the degenerate rule applies when `learned`.
pub fn record(method: &str, learned: bool, out: &[f32], image: &Image) -> Record {
    let smape = metrics::smape(out, image.reference);
    Record {
        method: method.to_string(),
        scene: image.scene.to_string(),
        spp: image.spp,
        seed: image.seed,
        smape,
        relmse: metrics::relmse(out, image.reference),
        psnr: metrics::psnr(out, image.reference),
        degenerate: if learned { degenerate(out, smape, image.noisy_smape) } else { None },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn degenerate_rule() {
        assert_eq!(degenerate(&[0.5, 0.2], 0.05, 0.1), None);
        assert!(degenerate(&[0.5, f32::NAN], 0.05, 0.1).unwrap().contains("non-finite"));
        assert!(degenerate(&[0.5, 0.2], 0.2, 0.1).unwrap().contains("above the noisy input"));
        let r = [1.0f32, 1.0];
        let img = Image {
            scene: "s",
            spp: 4,
            seed: 0,
            reference: &r,
            noisy_smape: 0.0,
        };
        // A reference row is never degenerate, even when worse than the noisy input.
        assert_eq!(record("Cross-bilateral", false, &[2.0, 2.0], &img).degenerate, None);
        assert!(record("KPAL-C", true, &[2.0, 2.0], &img).degenerate.is_some());
    }
}
