//! One optimizer step: the batch as tensors, forward and backward on one device or several,
//! the loss with the variance penalty, the finite check, gradient clipping, Adam.

use crate::config::{Config, LossKind};
use crate::data::inputs::Render;
use crate::io::frame::Frame;
use crate::model::{l1_loss, relmse_loss, smape_loss, Denoiser, Inputs};
use anyhow::{bail, Result};
use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::prelude::*;
use burn::tensor::DType;

fn loss_fn(kind: LossKind, d: Tensor<4>, r: Tensor<4>) -> Tensor<1> {
    match kind {
        LossKind::Smape => smape_loss(d, r),
        LossKind::Relmse => relmse_loss(d, r),
        LossKind::L1 => l1_loss(d, r),
    }
}

/// Are all gradients of `model` in `grads` finite? On flex each f32 gradient is checked where
/// it lies (`ops::finite`: it is taken out of `grads` and put back, its data moved, not copied,
/// when it is contiguous and its only owner, as after the backward pass); elsewhere by Burn's
/// `abs().sum()`, which also fails a sum that overflows.
fn gradients_finite(model: &Denoiser, grads: &mut GradientsParams) -> bool {
    let mut check = FiniteGrads { grads, finite: true };
    model.visit(&mut check);
    check.finite
}

struct FiniteGrads<'a> {
    grads: &'a mut GradientsParams,
    finite: bool,
}
impl ModuleVisitor for FiniteGrads<'_> {
    fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
        if !self.finite {
            return;
        }
        let Some(g) = self.grads.remove::<D>(p.id) else {
            return;
        };
        let g = if crate::ops::is_flex_f32(&g) {
            let device = g.device();
            let data = g.into_data();
            let values = data.as_slice::<f32>().expect("internal: an f32 gradient's data");
            self.finite = crate::ops::finite::all_finite(values);
            Tensor::from_data(data, (&device, DType::F32))
        } else {
            let s: f32 = g.clone().abs().sum().into_scalar();
            self.finite = s.is_finite();
            g
        };
        self.grads.register(p.id, g);
    }
}

/// One device's share of a step's batch.
pub struct Part {
    pub inputs: Inputs,
    /// The reference colour `[b, 3, P, P]`.
    pub target: Tensor<4>,
    /// The reference albedo and normal `[b, 6, P, P]`, the feature prefilter's target (models
    /// with `model.feature_prefilter`; None otherwise).
    pub target_features: Option<Tensor<4>>,
    /// This part's share of the batch (the parts' weights sum to 1).
    pub weight: f64,
    pub device: Device,
}

/// One optimizer step over a batch given as parts, whose weights (each part's share of the
/// batch) sum to 1. The first part's device holds
/// the model; with several parts every other part runs on a replica (`fork`) and its gradients
/// come back to the model's device, where they are summed (Burn's `GradientsAccumulator`).
/// Since the loss is a mean over pixels and the parts are equal-sized image crops, the weighted
/// sum of the parts' losses is the loss of the whole batch: one part or several give the same
/// step up to float rounding (tested). Returns the new model and the configured loss of the
/// batch (without the variance penalty), or None when the step was skipped (non-finite).
pub fn train_step(
    model: Denoiser,
    optim: &mut burn::optim::ModuleOptimizer,
    parts: Vec<Part>,
    cfg: &Config,
    lr: f64,
    penalty_weight: f64,
) -> (Denoiser, Option<f32>) {
    let single = parts.len() == 1;
    let main = parts[0].device.clone();
    let mut acc = burn::optim::GradientsAccumulator::<Denoiser>::new();
    let mut total = 0f32;
    for Part {
        inputs,
        target,
        target_features,
        weight,
        device,
    } in parts
    {
        let replica = if single { model.clone() } else { model.clone().fork(&device) };
        let out = replica.forward(&inputs);
        let image_loss = loss_fn(cfg.train.loss, out.image.clone(), target).mul_scalar(weight);
        // The logged value is the configured loss alone, comparable across methods and steps;
        // the variance penalty (a regulariser of the first steps) is added for the gradient only.
        let loss_value: f32 = image_loss.clone().into_scalar();
        let mut loss = image_loss;
        if let (Some(f), Some(t)) = (out.prefiltered.clone(), target_features) {
            let w = cfg.train.prefilter_loss_weight;
            if w > 0.0 {
                loss = loss + l1_loss(f, t).mul_scalar(w * weight);
            }
        }
        if penalty_weight > 0.0 {
            if let Some(p) = replica.penalty(&out) {
                // A non-finite penalty makes the gradients non-finite: the check below skips it.
                loss = loss + p.mul_scalar(penalty_weight * weight);
            }
        }
        if !loss_value.is_finite() {
            return (model, None);
        }
        total += loss_value;
        let grads = GradientsParams::from_grads(loss.backward(), &replica);
        acc.accumulate(&model, if single { grads } else { grads.to_device(&main, &replica) });
    }
    let mut grads = acc.grads();
    if !gradients_finite(&model, &mut grads) {
        return (model, None);
    }
    let grads = clip_gradients(&model, grads, cfg.train.grad_clip_value, cfg.train.grad_clip_norm);
    (optim.step(lr, model, grads), Some(total))
}

/// Examples as a part of `weight` on `device`: the model's inputs and the target colour (and,
/// with `features`, the target albedo and normal of the model's feature prefilter).
pub fn batch_part(model: &Denoiser, inputs: &[Render], targets: &[Frame], weight: f64, features: bool, device: &Device) -> Result<Part> {
    let p = targets[0].width;
    let refs: Vec<&Render> = inputs.iter().collect();
    let batch = model.inputs(&refs, device)?;
    let target_data: Vec<f32> = targets.iter().flat_map(|f| f.color().to_vec()).collect();
    let target = Tensor::from_data(TensorData::new(target_data, [targets.len(), 3, p, p]), device);
    let target_features = if features && model.has_prefilter() {
        let Some(t) = crate::model::prefilter::reference_features(targets, device) else {
            // `load_data` has checked every reference, naming the file.
            bail!("internal: a training reference lacks the albedo or normal its feature prefilter trains towards");
        };
        Some(t)
    } else {
        None
    };
    Ok(Part {
        inputs: batch,
        target,
        target_features,
        weight,
        device: device.clone(),
    })
}

/// Split `n` examples into `k` contiguous, nearly equal ranges (the first ones one larger).
pub fn split_even(n: usize, k: usize) -> Vec<std::ops::Range<usize>> {
    let (q, r) = (n / k, n % k);
    let mut start = 0;
    (0..k)
        .map(|i| {
            let len = q + usize::from(i < r);
            let range = start..start + len;
            start += len;
            range
        })
        .collect()
}

/// Clip every gradient value to [-value, value], then scale all gradients so that their global
/// L2 norm is at most `norm` (S-LD's training code uses both: 0.25 and 0.001).
pub fn clip_gradients(model: &Denoiser, mut grads: GradientsParams, value: Option<f64>, norm: Option<f64>) -> GradientsParams {
    struct Clip<'a> {
        grads: &'a mut GradientsParams,
        value: Option<f32>,
        scale: Option<f32>,
        sum_sq: f64,
    }
    impl ModuleVisitor for Clip<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            if let Some(mut g) = self.grads.remove::<D>(p.id) {
                if let Some(v) = self.value {
                    g = g.clamp(-v, v);
                }
                if let Some(s) = self.scale {
                    g = g.mul_scalar(s);
                }
                let sq: f32 = g.clone().powi_scalar(2).sum().into_scalar();
                self.sum_sq += sq as f64;
                self.grads.register(p.id, g);
            }
        }
    }
    if value.is_none() && norm.is_none() {
        return grads;
    }
    let mut c = Clip {
        grads: &mut grads,
        value: value.map(|v| v as f32),
        scale: None,
        sum_sq: 0.0,
    };
    model.visit(&mut c);
    if let Some(n) = norm {
        let total = c.sum_sq.sqrt();
        if total > n {
            let mut s = Clip {
                grads: &mut grads,
                value: None,
                scale: Some((n / total) as f32),
                sum_sq: 0.0,
            };
            model.visit(&mut s);
        }
    }
    grads
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{MethodKind, ModelConfig};

    use crate::train::test_config as config;

    #[test]
    fn batch_splits_evenly() {
        assert_eq!(split_even(8, 2), vec![0..4, 4..8]);
        assert_eq!(split_even(5, 3), vec![0..2, 2..4, 4..5]);
        assert_eq!(split_even(1, 2), vec![0..1, 1..1]);
    }

    #[test]
    fn non_finite_loss_skips_the_step() {
        struct Collect(Vec<f32>);
        impl ModuleVisitor for Collect {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                self.0.extend(p.val().into_data().convert::<f32>().try_into_vec::<f32>().unwrap());
            }
        }
        let dev = crate::backend::cpu().autodiff();
        let cfg = config(&["model.method=\"kpal\"", "model.components=1"]);
        let model = Denoiser::new(&cfg.model, &dev).unwrap();
        let mut optim = crate::train::adam::optimizer();
        let mut f = crate::io::frame::Frame::new(8, 8);
        for b in crate::io::channels::Buffer::ALL {
            f.buffers.insert(b, vec![0.5; b.channels() * 64]);
        }
        let x = model.inputs(&[&crate::data::inputs::Render::pixels_only(f)], &dev).unwrap();
        let mut before = Collect(Vec::new());
        model.visit(&mut before);
        let nan: Tensor<4> = Tensor::ones([1, 3, 8, 8], &dev).mul_scalar(f32::NAN);
        let (model, loss) = train_step(
            model,
            &mut optim,
            vec![Part {
                inputs: x.clone(),
                target: nan,
                target_features: None,
                weight: 1.0,
                device: dev.clone(),
            }],
            &cfg,
            1e-2,
            0.0,
        );
        assert!(loss.is_none(), "NaN target: the step is skipped");
        let mut after = Collect(Vec::new());
        model.visit(&mut after);
        assert_eq!(before.0, after.0, "weights untouched");
        let (model, loss) = train_step(
            model,
            &mut optim,
            vec![Part {
                inputs: x,
                target: Tensor::ones([1, 3, 8, 8], &dev),
                target_features: None,
                weight: 1.0,
                device: dev.clone(),
            }],
            &cfg,
            1e-2,
            0.0,
        );
        assert!(loss.is_some_and(f32::is_finite));
        let mut stepped = Collect(Vec::new());
        model.visit(&mut stepped);
        assert_ne!(before.0, stepped.0, "a finite step changes the weights");
    }

    /// The check finds a NaN or an infinity in any one gradient, on flex (in place) and on Burn's
    /// ops (ndarray, in a build with that feature), and leaves every gradient as it was.
    #[test]
    fn finite_check_finds_one_bad_gradient_and_keeps_them_all() {
        fn check(dev: &Device) {
            let cfg = config(&["model.method=\"kpal\"", "model.components=1"]);
            let model = Denoiser::new(&cfg.model, dev).unwrap();
            let mut ids = Vec::new();
            struct Ids<'a>(&'a mut Vec<(burn::module::ParamId, Vec<usize>)>);
            impl ModuleVisitor for Ids<'_> {
                fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                    self.0.push((p.id, p.val().dims().to_vec()));
                }
            }
            model.visit(&mut Ids(&mut ids));
            let grads_with = |bad: Option<(usize, f32)>| {
                let mut grads = GradientsParams::new();
                for (k, (id, dims)) in ids.iter().enumerate() {
                    let n: usize = dims.iter().product();
                    let mut v: Vec<f32> = (0..n).map(|i| (i as f32 - 3.0) * 1e-3 * (k + 1) as f32).collect();
                    if let Some((_, x)) = bad.filter(|&(param, _)| param == k) {
                        v[n / 2] = x;
                    }
                    let data = TensorData::new(v, dims.clone());
                    match dims.len() {
                        1 => grads.register(*id, Tensor::<1>::from_data(data, dev)),
                        4 => grads.register(*id, Tensor::<4>::from_data(data, dev)),
                        d => panic!("a parameter of {d} dimensions"),
                    }
                }
                grads
            };
            let values = |grads: &GradientsParams| -> Vec<u32> {
                ids.iter()
                    .flat_map(|(id, dims)| {
                        let data = match dims.len() {
                            1 => grads.get::<1>(*id).unwrap().into_data(),
                            _ => grads.get::<4>(*id).unwrap().into_data(),
                        };
                        data.try_to_vec::<f32>().unwrap().into_iter().map(f32::to_bits)
                    })
                    .collect()
            };
            let mut good = grads_with(None);
            let before = values(&good);
            assert!(gradients_finite(&model, &mut good), "{dev:?}");
            assert_eq!(values(&good), before, "{dev:?}: the gradients as they were");
            for (k, x) in [(0, f32::NAN), (ids.len() / 2, f32::INFINITY), (ids.len() - 1, f32::NEG_INFINITY)] {
                let mut bad = grads_with(Some((k, x)));
                assert!(!gradients_finite(&model, &mut bad), "{dev:?}: {x} in parameter {k}");
            }
        }
        check(&crate::backend::cpu());
        #[cfg(feature = "ndarray")]
        check(&Device::ndarray());
    }

    #[test]
    fn gradient_clipping_by_value_and_norm() {
        struct Stats<'a>(&'a GradientsParams, f32, f64);
        impl ModuleVisitor for Stats<'_> {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                if let Some(g) = self.0.get::<D>(p.id) {
                    let m: f32 = g.clone().abs().max().into_scalar();
                    let s: f32 = g.powi_scalar(2).sum().into_scalar();
                    self.1 = self.1.max(m);
                    self.2 += s as f64;
                }
            }
        }
        let dev = crate::backend::cpu().autodiff();
        let cfg = ModelConfig {
            method: MethodKind::Kpal,
            components: 1,
            width: 4,
            ..Default::default()
        };
        let model = Denoiser::new(&cfg, &dev).unwrap();
        let grads_of = || {
            let r = crate::data::inputs::Render::pixels_only({
                let mut f = crate::io::frame::Frame::new(8, 8);
                for b in crate::io::channels::Buffer::ALL {
                    f.buffers.insert(b, (0..b.channels() * 64).map(|i| (i % 7) as f32 * 0.3).collect());
                }
                f
            });
            let x = model.inputs(&[&r], &dev).unwrap();
            let loss = smape_loss(model.forward(&x).image, Tensor::ones([1, 3, 8, 8], &dev));
            GradientsParams::from_grads(loss.backward(), &model)
        };
        let g = clip_gradients(&model, grads_of(), Some(1e-4), None);
        let mut s = Stats(&g, 0.0, 0.0);
        model.visit(&mut s);
        assert!(s.1 <= 1e-4 + 1e-9 && s.1 > 0.0, "max |g| {}", s.1);
        let g = clip_gradients(&model, grads_of(), None, Some(1e-3));
        let mut s = Stats(&g, 0.0, 0.0);
        model.visit(&mut s);
        assert!((s.2.sqrt() - 1e-3).abs() < 1e-6, "norm {}", s.2.sqrt());
    }

    /// The prefilter's loss, weighed by `train.prefilter_loss_weight`, moves the prefilter and
    /// nothing else: one step at weight 1 and one at weight 0 from the same model leave every
    /// other weight equal and the prefilter's different.
    #[test]
    fn the_prefilter_loss_moves_only_the_prefilter() {
        #[derive(Default)]
        struct Collect(Vec<f32>);
        impl ModuleVisitor for Collect {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                self.0.extend(p.val().into_data().convert::<f32>().try_into_vec::<f32>().unwrap());
            }
        }
        let dev = crate::backend::cpu().autodiff();
        let cfg_at = |w: &str| {
            config(&[
                "model.method=\"kpal\"",
                "model.components=1",
                "model.feature_prefilter={ width = 4, kernel_size = 3, kernel_scales = 1 }",
                &format!("train.prefilter_loss_weight={w}"),
            ])
        };
        // One model for both steps, so that the comparison rests on the step alone and not also
        // on two builds from one seed drawing the same weights.
        let start = Denoiser::new_seeded(&cfg_at("1").model, &dev, 3).unwrap();
        let step_at = |w: &str| {
            let cfg = cfg_at(w);
            let model = start.clone();
            let mut f = crate::io::frame::Frame::new(8, 8);
            for b in crate::io::channels::Buffer::ALL {
                f.buffers
                    .insert(b, (0..b.channels() * 64).map(|i| ((i * 7) % 11) as f32 / 11.0).collect());
            }
            let x = model.inputs(&[&crate::data::inputs::Render::pixels_only(f)], &dev).unwrap();
            let part = Part {
                inputs: x,
                target: Tensor::ones([1, 3, 8, 8], &dev),
                target_features: Some(Tensor::ones([1, 6, 8, 8], &dev).mul_scalar(0.25)),
                weight: 1.0,
                device: dev.clone(),
            };
            let mut optim = crate::train::adam::optimizer();
            let (model, loss) = train_step(model, &mut optim, vec![part], &cfg, 1e-2, 0.0);
            assert!(loss.is_some());
            let Denoiser::Pixel(m) = model else { unreachable!() };
            let (mut pre, mut all) = (Collect::default(), Collect::default());
            m.prefilter.as_ref().unwrap().visit(&mut pre);
            m.visit(&mut all);
            // The prefilter is the model's first field: its weights come first.
            assert_eq!(all.0[..pre.0.len()], pre.0[..]);
            let rest = all.0[pre.0.len()..].to_vec();
            (pre.0, rest)
        };
        let (pre1, rest1) = step_at("1");
        let (pre0, rest0) = step_at("0");
        assert_eq!(rest1, rest0, "the prefilter loss moved the rest of the model");
        assert_ne!(pre1, pre0, "the prefilter loss did not move the prefilter");
    }
}
