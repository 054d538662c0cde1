//! Helpers shared by the model tests.
#![allow(dead_code)]

use super::*;
use crate::config::{MethodKind, ModelConfig, UserDecomposition};

pub fn t4(data: Vec<f32>, shape: [usize; 4], dev: &Device) -> Tensor<4> {
    Tensor::from_data(TensorData::new(data, shape), dev)
}

pub fn v(t: Tensor<4>) -> Vec<f32> {
    crate::backend::to_vec(t)
}

pub fn pseudo(n: usize, seed: u32) -> Vec<f32> {
    let mut r = crate::rng::Rng::new(seed as u64);
    (0..n).map(|_| r.f32()).collect()
}

pub fn cfg(method: MethodKind, k: usize, user: UserDecomposition) -> ModelConfig {
    ModelConfig {
        method,
        components: k,
        user_decomposition: user,
        width: 4,
        kernel_size: 3,
        kernel_scales: 3,
        ..Default::default()
    }
}

pub fn batch(b: usize, h: usize, w: usize, dev: &Device, with_components: bool) -> PixelBatch {
    let color = t4(pseudo(b * 3 * h * w, 1).iter().map(|x| x * 4.0).collect(), [b, 3, h, w], dev);
    let split = t4(pseudo(b * 3 * h * w, 9), [b, 3, h, w], dev);
    PixelBatch {
        components: with_components.then(|| [color.clone() * split.clone(), color.clone() - color.clone() * split]),
        color,
        albedo: t4(pseudo(b * 3 * h * w, 2), [b, 3, h, w], dev),
        normal: t4(pseudo(b * 3 * h * w, 3).iter().map(|x| x * 2.0 - 1.0).collect(), [b, 3, h, w], dev),
        depth: t4(pseudo(b * h * w, 4), [b, 1, h, w], dev),
        exposure: Tensor::ones([b, 1, 1, 1], dev),
    }
}

pub struct GradMass<'a> {
    pub grads: &'a burn::tensor::Gradients,
    pub total: f64,
    pub count: usize,
    pub zero: usize,
}

impl<'a> GradMass<'a> {
    pub fn new(grads: &'a burn::tensor::Gradients) -> Self {
        GradMass {
            grads,
            total: 0.0,
            count: 0,
            zero: 0,
        }
    }
}

impl burn::module::ModuleVisitor for GradMass<'_> {
    fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
        self.count += 1;
        match p.val().grad(self.grads) {
            Some(g) => {
                let s: f32 = g.abs().sum().into_scalar();
                if s == 0.0 {
                    self.zero += 1;
                }
                self.total += s as f64;
            }
            None => self.zero += 1,
        }
    }
}
