//! The decomposition's wiring and its variance penalty's gradient path (see decomposition.rs).

use super::tests_support::*;
use super::*;
use crate::backend::cpu;
use crate::config::{MethodKind, UserDecomposition};

/// K = 2 with the mask forced to 1: the right leaf is zero, and the output is the shared
/// denoiser's output on the whole colour with the left leaf's features (plus the denoised zero
/// right leaf, which is exactly zero since the kernels are normalised). Tolerance 1e-5.
#[test]
fn forced_mask_one_gives_the_denoiser_on_the_whole_colour() {
    let dev = cpu();
    let mut m = crate::model::seeded(&dev, 3, || {
        PixelModel::new(&cfg(MethodKind::Ours, 2, UserDecomposition::None), &dev).unwrap()
    });
    m.decomposers[0].force_mask_logit(40.0); // sigmoid(40) = 1 in f32
    let b = batch(1, 8, 8, &dev, false);
    let out = m.forward(&b);
    let right = v(out.leaves[1].noisy.clone());
    assert!(right.iter().all(|x| *x == 0.0), "right leaf must be zero");
    let mask = v(out.leaves[0].mask.clone().unwrap());
    assert!(mask.iter().all(|x| *x == 1.0));
    let f = m.encode(&b.color, &b);
    let split = m.decomposers[0].forward(b.color.clone(), f);
    let want = v(m.denoiser.forward(b.color.clone(), split.left.features).output);
    let got = v(out.image);
    for (a, w) in got.iter().zip(&want) {
        assert!((a - w).abs() < 1e-5 * (1.0 + w.abs()), "{a} vs {w}");
    }
}

/// The mask head starts at zero: every mask of a new model is exactly 0.5, where the penalty
/// has its minimum.
#[test]
fn new_masks_are_uniform() {
    let dev = cpu();
    let m = crate::model::seeded(&dev, 26, || {
        PixelModel::new(&cfg(MethodKind::Ours, 4, UserDecomposition::None), &dev).unwrap()
    });
    let out = m.forward(&batch(1, 8, 8, &dev, false));
    for l in &out.leaves {
        assert!(v(l.mask.clone().unwrap()).iter().all(|x| (*x - 0.25).abs() < 1e-7));
    }
    let p: f32 = m.penalty(&out).unwrap().into_scalar();
    assert_eq!(p, 0.0);
}

/// The penalty's gradient reaches the mask heads and nothing before them: not the
/// decomposition U-Nets, not the feature encoder (which it used to drive dead).
#[test]
fn penalty_gradient_stops_at_the_mask_heads() {
    let dev = cpu().autodiff();
    let mut m = crate::model::seeded(&dev, 5, || {
        PixelModel::new(&cfg(MethodKind::Ours, 2, UserDecomposition::None), &dev).unwrap()
    });
    // A non-uniform mask, so that the penalty has a gradient.
    m.decomposers[0].force_mask_logit(0.7);
    let b = batch(1, 8, 8, &dev, false);
    let out = m.forward(&b);
    let grads = m.penalty(&out).unwrap().mul_scalar(10.0).backward();
    let mass = |module: &dyn Fn(&mut GradMass)| {
        let mut gm = GradMass::new(&grads);
        module(&mut gm);
        gm.total
    };
    assert_eq!(mass(&|gm| m.encoder.visit(gm)), 0.0, "encoder");
    assert_eq!(mass(&|gm| m.decomposers[0].unet_visit(gm)), 0.0, "decomposition U-Net");
    assert!(mass(&|gm| m.decomposers[0].mask_head_visit(gm)) > 0.0, "mask head");
}

/// The zero-initialised mask head is trained: the loss's gradient reaches it at step 0.
#[test]
fn mask_head_learns_from_the_loss_at_init() {
    let dev = cpu().autodiff();
    let m = crate::model::seeded(&dev, 9, || {
        PixelModel::new(&cfg(MethodKind::Ours, 2, UserDecomposition::None), &dev).unwrap()
    });
    let b = batch(1, 8, 8, &dev, false);
    let out = m.forward(&b);
    let grads = smape_loss(out.image, b.color.clone().mul_scalar(0.5)).backward();
    let mut gm = GradMass::new(&grads);
    m.decomposers[0].mask_head_visit(&mut gm);
    assert_eq!(gm.count, 2, "weight and bias");
    assert!(
        gm.total > 0.0 && gm.zero == 0,
        "mask head gets no gradient: {} of {} zero",
        gm.zero,
        gm.count
    );
}

/// With `feature_skip` the children's features are the parent's plus a residual: the encoder
/// is one ReLU away from every leaf, and the loss's gradient reaches the encoder, every
/// decomposition module and the denoiser.
#[test]
fn feature_skip_keeps_the_feature_path() {
    let dev = cpu().autodiff();
    let mut c = cfg(MethodKind::Ours, 3, UserDecomposition::None);
    c.feature_skip = true;
    let m = crate::model::seeded(&dev, 2, || PixelModel::new(&c, &dev).unwrap());
    let b = batch(1, 8, 8, &dev, false);
    let out = m.forward(&b);
    assert_eq!(out.leaves.len(), 3);
    let grads = smape_loss(out.image, b.color.clone().mul_scalar(0.5)).backward();
    let mass = |module: &dyn Fn(&mut GradMass)| {
        let mut gm = GradMass::new(&grads);
        module(&mut gm);
        gm.total
    };
    assert!(mass(&|gm| m.encoder.visit(gm)) > 0.0, "encoder");
    for d in &m.decomposers {
        assert!(mass(&|gm| d.visit(gm)) > 0.0, "decomposition module");
    }
    assert!(mass(&|gm| m.denoiser.visit(gm)) > 0.0, "denoiser");
}

/// The SMAPE the networks are trained on is the SMAPE eval reports (same epsilon, same mean),
/// to 1e-6.
#[test]
fn smape_loss_equals_the_smape_metric() {
    let dev = cpu();
    let d = pseudo(2 * 3 * 5 * 7, 21).iter().map(|x| x * 3.0).collect::<Vec<_>>();
    let r = pseudo(2 * 3 * 5 * 7, 22).iter().map(|x| x * 2.0).collect::<Vec<_>>();
    let loss: f32 = smape_loss(t4(d.clone(), [2, 3, 5, 7], &dev), t4(r.clone(), [2, 3, 5, 7], &dev)).into_scalar();
    let metric = crate::metrics::smape(&d, &r);
    assert!((loss as f64 - metric).abs() < 1e-6, "loss {loss} vs metric {metric}");
}

/// `model.mask_gain` multiplies the mask logits: a head fixed at logit 0.5 gives
/// sigmoid(gain * 0.5), in the mask and in the penalty's mask alike. Tolerance 1e-6.
#[test]
fn mask_gain_scales_the_logits() {
    let dev = cpu();
    for gain in [1.0f64, 3.0] {
        let mut c = cfg(MethodKind::Ours, 2, UserDecomposition::None);
        c.mask_gain = gain;
        let mut m = crate::model::seeded(&dev, 27, || PixelModel::new(&c, &dev).unwrap());
        m.decomposers[0].force_mask_logit(0.5);
        let out = m.forward(&batch(1, 8, 8, &dev, false));
        let want = 1.0 / (1.0 + (-(gain as f32) * 0.5).exp());
        let l = &out.leaves[0];
        for mask in [l.mask.clone().unwrap(), l.penalty_mask.clone().unwrap()] {
            assert!(v(mask).iter().all(|x| (*x - want).abs() < 1e-6), "gain {gain}");
        }
    }
}
