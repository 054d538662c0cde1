//! Albedo demodulation (`model.demodulate_albedo`), as kernel-predicting denoisers do for
//! their diffuse branch (Bako et al. 2017): the kernels filter `c / (a + EPS)`, and the result
//! is multiplied by `a + EPS`. Where the radiance is the albedo times a smooth irradiance the
//! kernels then average a smooth signal, and texture finer than their footprint comes back from
//! the albedo. Every step is linear in the radiance, so a sum of demodulated components is the
//! demodulated sum, and exposure scaling commutes with it.
//!
//! Where the albedo is noisy (motion blur, depth of field, at low spp) the albedo multiplied
//! back brings its noise into the output. `model.demodulation_blend` lets the model choose per
//! pixel: the same kernels filter the component as it is too, and a predicted weight beta gives
//! `plain + beta * (demodulated - plain)` (`KpalDenoiser::forward_demodulated`). Both are the
//! identity under a centre-tap kernel, so the blend is too.

use burn::prelude::*;

/// Added to the albedo so that the division stays finite where it is 0 (escaped rays, black
/// surfaces, an absent albedo given as zeros): there demodulation is the identity up to the
/// scale `EPS`, which the remodulation undoes.
pub const EPS: f32 = 0.01;

/// What the radiance is divided by before filtering and multiplied by after: the albedo
/// `[B, 3, H, W]`, clamped at 0 (a prefilter's affine combination can dip below), plus [`EPS`].
pub fn divisor(albedo: &Tensor<4>) -> Tensor<4> {
    albedo.clone().clamp_min(0.0).add_scalar(EPS)
}
