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
    let m = crate::model::seeded(&dev, 11, || PixelModel::new(&demodulated(MethodKind::Kpal, 1), &dev).unwrap());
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
        let m = crate::model::seeded(&dev, 12, || PixelModel::new(&demodulated(method, k), &dev).unwrap());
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
    let m = crate::model::seeded(&dev, 13, || PixelModel::new(&demodulated(MethodKind::Kpal, 1), &dev).unwrap());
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
    let m = crate::model::seeded(&dev, 14, || PixelModel::new(&demodulated(MethodKind::Kpal, 1), &dev).unwrap());
    let mut b = batch(1, 8, 8, &dev, false);
    b.color = b.color.require_grad();
    let grads = m.forward(&b).image.abs().mean().backward();
    let mut gm = GradMass::new(&grads);
    m.visit(&mut gm);
    assert!(gm.count > 0 && gm.zero == 0, "{} of {} weights got no gradient", gm.zero, gm.count);
    let g = b.color.grad(&grads).expect("the colour has a gradient");
    assert!(v(g).iter().all(|x| x.is_finite()));
}

fn blended() -> ModelConfig {
    ModelConfig {
        demodulation_blend: true,
        ..demodulated(MethodKind::Kpal, 1)
    }
}

/// `model.demodulation_blend`: the output is `plain + beta * (demodulated - plain)` with the
/// same kernels for both. With the head set to a constant beta, the blended model is the plain
/// model at beta = 0, the demodulated one at beta = 1 and their mean at 1/2 (the same weights
/// without the head).
#[test]
fn the_blend_weighs_demodulated_against_plain() {
    let dev = cpu();
    let m = crate::model::seeded(&dev, 15, || PixelModel::new(&blended(), &dev).unwrap());
    let b = batch(1, 8, 12, &dev, false);
    let mut bare = m.denoiser.clone();
    bare.take_blend_head();
    let demodulated = PixelModel {
        denoiser: bare.clone(),
        ..m.clone()
    };
    let plain = PixelModel {
        denoiser: bare,
        demodulate: false,
        ..m.clone()
    };
    let (d, p) = (v(demodulated.forward(&b).image), v(plain.forward(&b).image));
    assert!(worst_relative(&d, &p) > 1e-3, "a textured albedo must separate the two");
    let at = |logit: f32| {
        let blended = PixelModel {
            denoiser: m.denoiser.clone().constant_blend(logit),
            ..m.clone()
        };
        v(blended.forward(&b).image)
    };
    assert!(worst_relative(&at(40.0), &d) < 1e-5);
    assert!(worst_relative(&at(-40.0), &p) < 1e-5);
    let mean: Vec<f32> = d.iter().zip(&p).map(|(x, y)| 0.5 * (x + y)).collect();
    assert!(worst_relative(&at(0.0), &mean) < 1e-5);
}

/// The blend head gets a gradient, as does every other weight, and a new head starts at an
/// even blend (its bias 0).
#[test]
fn gradients_reach_the_blend_head() {
    let dev = cpu().autodiff();
    let m = crate::model::seeded(&dev, 16, || PixelModel::new(&blended(), &dev).unwrap());
    let head = m.denoiser.clone().take_blend_head();
    let bias = head.expect("a blend head").bias.expect("a bias").val();
    assert_eq!(v(bias.reshape([1, 1, 1, 1])), vec![0.0]);
    let b = batch(1, 8, 8, &dev, false);
    let grads = m.forward(&b).image.abs().mean().backward();
    let mut gm = GradMass::new(&grads);
    m.visit(&mut gm);
    assert!(gm.count > 0 && gm.zero == 0, "{} of {} weights got no gradient", gm.zero, gm.count);
    let mut without = GradMass::new(&grads);
    PixelModel {
        denoiser: {
            let mut d = m.denoiser.clone();
            d.take_blend_head();
            d
        },
        ..m.clone()
    }
    .visit(&mut without);
    assert!(without.count < gm.count, "the head's weights are counted");
}

/// Weights saved without a blend head load into a model with one (`NewParts::blend_head`,
/// what `train.init_from` uses), the head keeping its init; strictly, so a file of another
/// model is refused.
#[test]
fn weights_without_a_blend_head_load_into_a_blended_model() {
    let dev = cpu();
    let source = Denoiser::new_seeded(&demodulated(MethodKind::Kpal, 1), &dev, 17).unwrap();
    let dir = std::env::temp_dir().join(format!("decompdn-blend-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("model.bpk");
    source.save_weights(&path).unwrap();
    let fresh = Denoiser::new_seeded(&blended(), &dev, 18).unwrap();
    let new = NewParts {
        blend_head: true,
        ..NewParts::NONE
    };
    let loaded = fresh.clone().load_weights_adding(&path, new).unwrap();
    let b = batch(1, 8, 8, &dev, false);
    let (Denoiser::Pixel(src), Denoiser::Pixel(l)) = (&source, &loaded) else {
        panic!("pixel models")
    };
    let at_one = PixelModel {
        denoiser: l.denoiser.clone().constant_blend(40.0),
        ..l.clone()
    };
    let worst = worst_relative(&v(at_one.forward(&b).image), &v(src.forward(&b).image));
    assert!(worst < 1e-5, "the source's weights did not load: {worst}");
    assert!(fresh.load_weights(&path).is_err(), "a file without the head loads only as such");
    std::fs::remove_dir_all(&dir).ok();
}
