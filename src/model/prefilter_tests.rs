//! Tests of the feature prefilter (`model::prefilter`) and of a model that has one.

use super::kernels::apply_kernels;
use super::prefilter::{reference_features, FeatureError, FeaturePrefilter, FILTERED, START_ALPHA, START_CENTRE};
use super::tests_support::*;
use super::*;
use crate::backend::cpu;
use crate::config::{MethodKind, PrefilterConfig, UserDecomposition};

fn prefilter_cfg(scales: usize) -> PrefilterConfig {
    PrefilterConfig {
        width: 4,
        kernel_size: 3,
        kernel_scales: scales,
    }
}

fn with_prefilter(method: MethodKind, k: usize) -> ModelConfig {
    ModelConfig {
        feature_prefilter: Some(prefilter_cfg(2)),
        ..cfg(method, k, UserDecomposition::None)
    }
}

/// Whatever its weights, the prefilter's output combines the features around each pixel with
/// weights that sum to 1: constant features come out unchanged, at every number of scales,
/// from the near-identity start and from random kernels with half-blended scales.
#[test]
fn constant_features_pass_unchanged() {
    let dev = cpu();
    for (scales, start) in (1..=3).flat_map(|s| [(s, (START_CENTRE, START_ALPHA)), (s, (0.0, 0.0))]) {
        let p = crate::model::seeded(&dev, scales as u64, || {
            FeaturePrefilter::starting_at(&prefilter_cfg(scales), start.0, start.1, &dev)
        });
        let mut b = batch(2, 8, 12, &dev, false);
        let plane = |v: [f32; 3]| {
            let data: Vec<f32> = (0..2).flat_map(|_| v.iter().flat_map(|x| std::iter::repeat_n(*x, 96))).collect();
            t4(data, [2, 3, 8, 12], &dev)
        };
        b.albedo = plane([0.2, 0.5, 0.9]);
        b.normal = plane([0.0, -0.6, 0.8]);
        let out = v(p.forward(&b));
        for (i, x) in out.iter().enumerate() {
            let want = [0.2, 0.5, 0.9, 0.0, -0.6, 0.8][(i / 96) % FILTERED];
            assert!(
                (x - want).abs() < 1e-5,
                "scales {scales}: channel {} is {x}, want {want}",
                (i / 96) % 6
            );
        }
    }
}

/// A new prefilter starts near the identity: on random features it moves them less than a
/// fifth of what a uniform kernel of its size does.
#[test]
fn a_new_prefilter_starts_near_the_identity() {
    let dev = cpu();
    let p = crate::model::seeded(&dev, 3, || FeaturePrefilter::new(&prefilter_cfg(2), &dev));
    let b = batch(1, 16, 16, &dev, false);
    let stack = Tensor::cat(vec![b.albedo.clone(), b.normal.clone()], 1);
    let uniform = apply_kernels(stack.clone(), Tensor::ones([1, 9, 16, 16], &dev).div_scalar(9.0), 3);
    let dist = |a: Tensor<4>| -> f32 { (a - stack.clone()).abs().mean().into_scalar() };
    let (moved, blurred) = (dist(p.forward(&b)), dist(uniform));
    assert!(
        moved < 0.2 * blurred,
        "a new prefilter moves the features {moved}, a uniform kernel {blurred}"
    );
    assert!(moved > 0.0, "the prefilter is not the identity");
}

/// The model denoises the prefiltered features: its image is that of the same model without
/// the prefilter given the prefilter's output, which the output carries.
#[test]
fn the_model_reads_the_prefiltered_features() {
    let dev = cpu();
    for (method, k) in [(MethodKind::Kpal, 1), (MethodKind::Ours, 2)] {
        let m = crate::model::seeded(&dev, 5, || PixelModel::new(&with_prefilter(method, k), &dev).unwrap());
        let b = batch(2, 8, 8, &dev, false);
        let out = m.forward(&b);
        let f = out.prefiltered.clone().expect("a model with a prefilter gives its output");
        assert_eq!(f.dims(), [2, FILTERED, 8, 8]);
        let bare = PixelModel {
            prefilter: None,
            ..m.clone()
        };
        let by_hand = bare.forward(&FeaturePrefilter::apply(&b, &f));
        assert!(by_hand.prefiltered.is_none());
        let (x, y) = (v(out.image), v(by_hand.image));
        let worst = x.iter().zip(&y).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
        assert!(worst < 1e-6, "{method:?}: {worst}");
        let plain = v(bare.forward(&b).image);
        let moved = plain.iter().zip(&x).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
        assert!(moved > 0.0, "{method:?}: the prefilter changed nothing");
    }
}

/// Both losses train the prefilter: the image loss through the model, the feature loss on its
/// own output; the feature loss leaves the rest of the model alone.
#[test]
fn gradients_reach_the_prefilter_from_both_losses() {
    let dev = cpu().autodiff();
    let m = crate::model::seeded(&dev, 9, || PixelModel::new(&with_prefilter(MethodKind::Kpal, 1), &dev).unwrap());
    let b = batch(1, 8, 8, &dev, false);
    let mass = |grads: &burn::tensor::Gradients, module: &dyn Fn(&mut GradMass)| {
        let mut gm = GradMass::new(grads);
        module(&mut gm);
        gm.total
    };
    let image = smape_loss(m.forward(&b).image, b.color.clone().mul_scalar(0.5)).backward();
    assert!(mass(&image, &|gm| m.prefilter.as_ref().unwrap().visit(gm)) > 0.0, "image loss");
    let target = Tensor::cat(vec![b.albedo.clone(), b.normal.clone()], 1).mul_scalar(0.5);
    let features = l1_loss(m.forward(&b).prefiltered.unwrap(), target).backward();
    assert!(mass(&features, &|gm| m.prefilter.as_ref().unwrap().visit(gm)) > 0.0, "feature loss");
    assert_eq!(
        mass(&features, &|gm| m.denoiser.visit(gm)),
        0.0,
        "the feature loss reached the denoiser"
    );
}

/// A few steps of the feature loss alone bring noisy features towards clean ones.
#[test]
fn the_feature_loss_trains_the_prefilter_to_denoise() {
    use burn::optim::{AdamConfig, GradientsParams};
    let dev = cpu().autodiff();
    let mut p = crate::model::seeded(&dev, 2, || FeaturePrefilter::new(&prefilter_cfg(1), &dev));
    let mut optim = AdamConfig::new().init();
    let clean = batch(2, 16, 16, &dev, false);
    // Smooth clean features (a ramp per channel), noisy ones = clean + noise.
    let ramp: Vec<f32> = (0..2 * 3 * 256).map(|i| ((i % 16) as f32 / 16.0) * 0.8 + 0.1).collect();
    let smooth = t4(ramp, [2, 3, 16, 16], &dev);
    let noise = t4(
        pseudo(2 * 3 * 256, 17).iter().map(|x| (x - 0.5) * 0.4).collect(),
        [2, 3, 16, 16],
        &dev,
    );
    let noisy = PixelBatch {
        albedo: smooth.clone() + noise.clone(),
        normal: smooth.clone() - noise,
        ..clean
    };
    let target = Tensor::cat(vec![smooth.clone(), smooth], 1);
    let loss_of = |p: &FeaturePrefilter| -> f32 { l1_loss(p.forward(&noisy), target.clone()).into_scalar() };
    let before = loss_of(&p);
    for _ in 0..30 {
        let loss = l1_loss(p.forward(&noisy), target.clone());
        let grads = GradientsParams::from_grads(loss.backward(), &p);
        p = optim.step(1e-2, p, grads);
    }
    let after = loss_of(&p);
    assert!(after < 0.7 * before, "feature L1 {before} -> {after}");
}

/// The training target: the references' albedo and normal, stacked; None without them.
#[test]
fn reference_features_stack_albedo_and_normal() {
    let dev = cpu();
    let mut f = crate::io::frame::Frame::new(2, 1);
    f.buffers
        .insert(crate::io::channels::Buffer::Albedo, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    f.buffers
        .insert(crate::io::channels::Buffer::Normal, vec![7.0, 8.0, 9.0, 10.0, 11.0, 12.0]);
    let t = reference_features(std::slice::from_ref(&f), &dev).unwrap();
    assert_eq!(t.dims(), [1, 6, 1, 2]);
    assert_eq!(v(t), (1..=12).map(|x| x as f32).collect::<Vec<_>>());
    f.buffers.remove(&crate::io::channels::Buffer::Normal);
    assert!(reference_features(&[f], &dev).is_none());
}

/// The feature errors by hand: two pixels, albedo and normal, rendered and prefiltered.
#[test]
fn feature_errors_by_hand() {
    use crate::io::channels::Buffer;
    let frame = |albedo: Vec<f32>, normal: Vec<f32>| {
        let mut f = crate::io::frame::Frame::new(2, 1);
        f.buffers.insert(Buffer::Albedo, albedo);
        f.buffers.insert(Buffer::Normal, normal);
        f
    };
    let reference = frame(vec![0.5; 6], vec![0.0; 6]);
    let rendered = frame(vec![0.5, 0.5, 0.5, 0.5, 0.5, 1.1], vec![0.3; 6]);
    // Prefiltered: albedo off by 0.06 in one value, normal by 0.1 everywhere.
    let mut prefiltered = vec![0.5, 0.5, 0.5, 0.5, 0.5, 0.56];
    prefiltered.extend([0.1; 6]);
    let e = FeatureError::of(&rendered, &prefiltered, &reference).unwrap();
    let close = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).abs() < 1e-6 && (a[1] - b[1]).abs() < 1e-6;
    assert!(close(e.albedo, [0.1, 0.01]), "{e:?}");
    assert!(close(e.normal, [0.3, 0.1]), "{e:?}");
    let twice = FeatureError::mean(&[e, FeatureError::default()]).unwrap();
    assert!(close(twice.albedo, [0.05, 0.005]) && close(twice.normal, [0.15, 0.05]), "{twice:?}");
    assert!(FeatureError::mean(&[]).is_none());
    assert!(FeatureError::of(
        &frame(vec![0.5; 6], vec![0.0; 6]),
        &prefiltered,
        &crate::io::frame::Frame::new(2, 1)
    )
    .is_none());
    assert_eq!(e.summary(), "albedo 0.1000 -> 0.0100, normal 0.3000 -> 0.1000");
}
