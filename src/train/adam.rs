//! Adam (Kingma and Ba 2015) as training runs it: Burn's `Adam` with its default settings
//! (beta 0.9 / 0.999, epsilon 1e-5, no weight decay, no AMSGrad), each parameter's update
//! done as one parallel pass over its weights, gradient and two moments on the CPU backend.
//!
//! Burn's own step is thirteen element-wise tensor ops per parameter, each a separate
//! single-threaded pass with an output of its own: about a tenth of a cpu-width Ours-C4 training
//! step, and 3% of a paper-width one, on one of the two cores while the other waited
//! (docs/benchmarks.md). [`Fused`] does the same arithmetic on the same f32 values in the same
//! order, so its updates are Burn's bit for bit (tested), and keeps Burn's state type
//! ([`AdamState`]), so the `optim.bpk` of a run resumes under either. On other backends (wgpu,
//! cuda, tch) and for tensors that are not f32 it runs Burn's step itself.

use crate::ops::adam::{self, Hyper, Scalars};
use burn::optim::{Adam, AdamConfig, AdamState, AdaptiveMomentumState, LearningRate, ModuleOptimizer, Optimizer};
use burn::prelude::*;
use burn::tensor::{DType, TensorData};

/// The optimizer of every training run: [`Fused`] Adam, no per-parameter clipping (training
/// clips the gradients itself: `train::clip_gradients`).
pub fn optimizer() -> ModuleOptimizer {
    ModuleOptimizer::from(Fused::default())
}

/// Burn's defaults, `AdamConfig::new()`'s, which training has always used (its fields are
/// private; the tests hold the two to the same updates).
const BURN_DEFAULTS: Hyper = Hyper {
    beta_1: 0.9,
    beta_2: 0.999,
    epsilon: 1e-5,
};

/// Adam with the update fused into one pass per parameter (the module's doc).
#[derive(Clone)]
pub struct Fused {
    hyper: Hyper,
    /// Burn's Adam with the same settings, for the tensors the fused pass does not take.
    burn: Adam,
}

impl Default for Fused {
    fn default() -> Self {
        Fused {
            hyper: BURN_DEFAULTS,
            burn: AdamConfig::new().build(),
        }
    }
}

impl Optimizer for Fused {
    type State<const D: usize> = AdamState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<AdamState<D>>,
    ) -> (Tensor<D>, Option<AdamState<D>>) {
        let flex_f32 = crate::ops::is_flex_f32::<D>;
        let state_fits = state
            .as_ref()
            .is_none_or(|s| flex_f32(&s.momentum.moment_1) && flex_f32(&s.momentum.moment_2) && s.momentum.max_moment_2.is_none());
        if !(flex_f32(&tensor) && flex_f32(&grad) && state_fits && tensor.dims() == grad.dims()) {
            return self.burn.step(lr, tensor, grad, state);
        }
        let device = tensor.device();
        let shape = tensor.dims();
        // The step count as Burn keeps it: 1 on the first step, which has no state yet.
        let (time, moments) = match state {
            Some(s) => (
                s.momentum.time + 1,
                Some((s.momentum.moment_1.into_data(), s.momentum.moment_2.into_data())),
            ),
            None => (1, None),
        };
        let scalars = Scalars::new(self.hyper, time, lr);
        let mut weights = tensor.into_data();
        let grad = grad.into_data();
        let g = f32s(&grad);
        let first = moments.is_none();
        let zeros = || TensorData::new(vec![0f32; g.len()], shape);
        let (mut m1, mut m2) = moments.unwrap_or_else(|| (zeros(), zeros()));
        adam::update(f32s_mut(&mut weights), g, (f32s_mut(&mut m1), f32s_mut(&mut m2)), scalars, first);
        let on_device = |data: TensorData| Tensor::from_data(data, (&device, DType::F32));
        let momentum = AdaptiveMomentumState::new(time, on_device(m1), on_device(m2));
        (on_device(weights), Some(AdamState::new(momentum)))
    }

    fn to_device<const D: usize>(state: AdamState<D>, device: &Device) -> AdamState<D> {
        <Adam as Optimizer>::to_device(state, device)
    }
}

fn f32s(data: &TensorData) -> &[f32] {
    data.as_slice::<f32>().expect("internal: Adam's fused pass on f32 data")
}

fn f32s_mut(data: &mut TensorData) -> &mut [f32] {
    data.as_mut_slice::<f32>().expect("internal: Adam's fused pass on f32 data")
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::{Module, ModuleVisitor, Param};
    use burn::nn::{Linear, LinearConfig};
    use burn::optim::GradientsParams;

    /// Every weight of a module, as bits.
    fn bits<M: Module>(m: &M) -> Vec<u32> {
        struct Collect(Vec<u32>);
        impl ModuleVisitor for Collect {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                self.0
                    .extend(p.val().into_data().try_to_vec::<f32>().unwrap().iter().map(|v| v.to_bits()));
            }
        }
        let mut c = Collect(Vec::new());
        m.visit(&mut c);
        c.0
    }

    /// A layer of 48,000 weights (more than a task's `ops::adam::CHUNK`, so the parallel pass) and a
    /// bias of 160 (one pass), and a few steps of a loss on it with gradients of every size.
    fn steps(mut model: Linear, optim: &mut ModuleOptimizer, range: std::ops::Range<usize>) -> Linear {
        let dev = crate::backend::cpu().autodiff();
        for step in range {
            let x: Vec<f32> = (0..4 * 300).map(|i| ((i * 37 + step * 11) % 101) as f32 / 50.0 - 1.0).collect();
            let x = Tensor::<2>::from_data(TensorData::new(x, [4, 300]), &dev);
            let y = model.forward(x);
            let loss = (y.clone() * y).sum().mul_scalar(1e-3) + model.bias.as_ref().unwrap().val().sum();
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            model = optim.step(1e-3 * (step + 1) as f64, model, grads);
        }
        model
    }

    fn layer() -> Linear {
        let dev = crate::backend::cpu().autodiff();
        crate::model::seeded(&dev, 3, || LinearConfig::new(300, 160).init(&dev))
    }

    /// The fused steps give Burn's Adam's weights bit for bit, on the first step and after it,
    /// on the parallel and the one-pass sizes (their moments: the next test).
    #[test]
    fn fused_steps_are_burns() {
        assert!(crate::ops::is_flex_f32(&layer().weight.val()), "the test needs the flex device");
        let (mut burn, mut fused) = (AdamConfig::new().init(), optimizer());
        let (a, b) = (steps(layer(), &mut burn, 0..1), steps(layer(), &mut fused, 0..1));
        assert_eq!(bits(&a), bits(&b), "after the first step");
        let (a, b) = (steps(a, &mut burn, 1..4), steps(b, &mut fused, 1..4));
        assert_eq!(bits(&a), bits(&b), "after four steps");
        assert_ne!(bits(&a), bits(&layer()), "the steps moved the weights");
    }

    /// A run's optimizer state resumes under either, through the record `optim.bpk` holds:
    /// Burn's state continued by the fused steps gives what Burn's own would have, and the other
    /// way round (so the two keep the same moments and step count).
    #[test]
    fn states_resume_across_the_two() {
        let (mut burn, mut fused) = (AdamConfig::new().init(), optimizer());
        let (a, b) = (steps(layer(), &mut burn, 0..2), steps(layer(), &mut fused, 0..2));
        let (mut burn_from_fused, mut fused_from_burn) = (
            AdamConfig::new().init().load_record(fused.to_record()),
            optimizer().load_record(burn.to_record()),
        );
        let burn_next = steps(a.clone(), &mut burn, 2..4);
        assert_eq!(
            bits(&steps(a, &mut fused_from_burn, 2..4)),
            bits(&burn_next),
            "Burn's state, fused steps"
        );
        assert_eq!(
            bits(&steps(b, &mut burn_from_fused, 2..4)),
            bits(&burn_next),
            "the fused state, Burn's steps"
        );
    }
}
