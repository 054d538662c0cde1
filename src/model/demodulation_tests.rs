//! Tests of albedo demodulation (`model.demodulate_albedo`, `model::demodulation`).

use super::demodulation::EPS;
use super::tests_support::*;
use super::*;
use crate::backend::cpu;
use crate::config::{MethodKind, UserDecomposition};

fn demodulated(method: MethodKind, k: usize) -> ModelConfig {
    ModelConfig {
        demodulate_albedo: true,
        normalize_exposure: true,
        ..cfg(method, k, UserDecomposition::None)
    }
}

fn worst_relative(x: &[f32], y: &[f32]) -> f32 {
    x.iter().zip(y).map(|(p, q)| (p - q).abs() / (1e-3 + q.abs())).fold(0f32, f32::max)
}

/// A textured surface under a constant irradiance, `c = (a + EPS) * L`, comes out of a
/// demodulated KPAL-C unchanged whatever its (random) kernels, since they then filter the
/// constant L; the same weights without demodulation blur the texture.
#[test]
fn texture_under_constant_light_comes_back_exactly() {
    let dev = cpu();
    dev.seed(11);
    let m = PixelModel::new(&demodulated(MethodKind::Kpal, 1), &dev).unwrap();
    let (h, w) = (12, 16);
    let mut b = batch(2, h, w, &dev, false);
    let light = [0.7f32, 1.3, 2.0];
    let albedo = v(b.albedo.clone());
    let color: Vec<f32> = albedo
        .iter()
        .enumerate()
        .map(|(i, a)| (a + EPS) * light[(i / (h * w)) % 3])
        .collect();
    b.color = t4(color.clone(), [2, 3, h, w], &dev);
    let out = v(m.forward(&b).image);
    let worst = worst_relative(&out, &color);
    assert!(worst < 1e-4, "the demodulated model changed the texture by {worst}");
    let plain = PixelModel { demodulate: false, ..m };
    let blurred = worst_relative(&v(plain.forward(&b).image), &color);
    assert!(
        blurred > 1e-2,
        "without demodulation the kernels should blur the texture: {blurred}"
    );
}

/// Where the albedo is the same everywhere, dividing by it and multiplying back changes
/// nothing: the demodulated model equals the plain one with the same weights (KPAL-C and
/// Ours-C2), so the kernels are predicted from the same input with and without.
#[test]
fn a_uniform_albedo_changes_nothing() {
    let dev = cpu();
    for (method, k) in [(MethodKind::Kpal, 1), (MethodKind::Ours, 2)] {
        dev.seed(12);
        let m = PixelModel::new(&demodulated(method, k), &dev).unwrap();
        let mut b = batch(1, 8, 12, &dev, false);
        b.albedo = Tensor::ones([1, 3, 8, 12], &dev).mul_scalar(0.4);
        let x = v(m.forward(&b).image);
        let plain = PixelModel {
            demodulate: false,
            ..m.clone()
        };
        let y = v(plain.forward(&b).image);
        let worst = worst_relative(&x, &y);
        assert!(worst < 1e-5, "{method:?}: {worst}");
        // A textured albedo does change the output.
        let b = batch(1, 8, 12, &dev, false);
        let moved = worst_relative(&v(m.forward(&b).image), &v(plain.forward(&b).image));
        assert!(moved > 1e-3, "{method:?}: demodulation by a textured albedo changed nothing");
    }
}

/// An albedo of 0 (escaped rays; an absent albedo given as zeros) or slightly below (a
/// prefilter's affine combination) keeps the output finite, and at 0 the output is the plain
/// model's.
#[test]
fn zero_and_negative_albedo_stay_finite() {
    let dev = cpu();
    dev.seed(13);
    let m = PixelModel::new(&demodulated(MethodKind::Kpal, 1), &dev).unwrap();
    let plain = PixelModel {
        demodulate: false,
        ..m.clone()
    };
    let mut b = batch(1, 8, 8, &dev, false);
    b.albedo = Tensor::zeros([1, 3, 8, 8], &dev);
    let x = v(m.forward(&b).image);
    assert!(worst_relative(&x, &v(plain.forward(&b).image)) < 1e-5);
    b.albedo = Tensor::ones([1, 3, 8, 8], &dev).mul_scalar(-0.05);
    assert!(v(m.forward(&b).image).iter().all(|x| x.is_finite()));
}

/// Gradients reach every weight of the denoiser through the demodulated filtering, and the
/// input colour's gradient is finite.
#[test]
fn gradients_flow_through_demodulation() {
    let dev = cpu().autodiff();
    dev.seed(14);
    let m = PixelModel::new(&demodulated(MethodKind::Kpal, 1), &dev).unwrap();
    let mut b = batch(1, 8, 8, &dev, false);
    b.color = b.color.require_grad();
    let grads = m.forward(&b).image.abs().mean().backward();
    let mut gm = GradMass::new(&grads);
    m.visit(&mut gm);
    assert!(gm.count > 0 && gm.zero == 0, "{} of {} weights got no gradient", gm.zero, gm.count);
    let g = b.color.grad(&grads).expect("the colour has a gradient");
    assert!(v(g).iter().all(|x| x.is_finite()));
}
