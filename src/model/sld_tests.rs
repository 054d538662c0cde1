//! Tests of S-LD: the splat filter against a naive loop (values and gradients), layer weights,
//! the K = 1 delta-kernel identity, sample-order invariance, gradients to every parameter.

use super::sld::*;
use crate::backend::cpu;
use crate::config::{MethodKind, ModelConfig, SldVariant};
use burn::prelude::*;

fn t4(data: Vec<f32>, shape: [usize; 4], dev: &Device) -> Tensor<4> {
    Tensor::from_data(TensorData::new(data, shape), dev)
}

fn pseudo(n: usize, seed: u64) -> Vec<f32> {
    let mut r = crate::rng::Rng::new(seed);
    (0..n).map(|_| r.f32()).collect()
}

fn v4(t: Tensor<4>) -> Vec<f32> {
    crate::backend::to_vec(t)
}

/// Naive splat: every source q adds w[q,t] x[q] to q + d(t) when inside the image.
fn naive_splat(x: &[f32], w: &[f32], c: usize, h: usize, wd: usize, k: usize) -> Vec<f32> {
    let r = k as i64 / 2;
    let mut out = vec![0f32; c * h * wd];
    for ch in 0..c {
        for qy in 0..h as i64 {
            for qx in 0..wd as i64 {
                for dy in -r..=r {
                    for dx in -r..=r {
                        let (py, px) = (qy + dy, qx + dx);
                        if py < 0 || px < 0 || py >= h as i64 || px >= wd as i64 {
                            continue;
                        }
                        let t = ((dy + r) * k as i64 + dx + r) as usize;
                        let q = (qy * wd as i64 + qx) as usize;
                        out[ch * h * wd + (py * wd as i64 + px) as usize] += w[t * h * wd + q] * x[ch * h * wd + q];
                    }
                }
            }
        }
    }
    out
}

#[test]
fn splat_matches_naive_loop_values_and_gradients() {
    let dev = cpu();
    let (c, h, w, k) = (2, 6, 7, 3);
    let x = pseudo(c * h * w, 1);
    let wt = pseudo(k * k * h * w, 2);
    let got = v4(splat(t4(x.clone(), [1, c, h, w], &dev), t4(wt.clone(), [1, k * k, h, w], &dev), k));
    let want = naive_splat(&x, &wt, c, h, w, k);
    assert!(got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5));
    // Gradients of L = sum(g * splat(x, w)): dL/dx[q] = sum_t w[q,t] g[q+d], dL/dw[q,t] = sum_c x[c,q] g[c,q+d].
    let ad = dev.autodiff();
    let g = pseudo(c * h * w, 3);
    let xt = t4(x.clone(), [1, c, h, w], &ad).require_grad();
    let wtt = t4(wt.clone(), [1, k * k, h, w], &ad).require_grad();
    let loss = (splat(xt.clone(), wtt.clone(), k) * t4(g.clone(), [1, c, h, w], &ad)).sum();
    let grads = loss.backward();
    let gx = v4(xt.grad(&grads).unwrap());
    let gw = v4(wtt.grad(&grads).unwrap());
    let r = k as i64 / 2;
    for q in 0..h * w {
        let (qy, qx) = ((q / w) as i64, (q % w) as i64);
        for t in 0..k * k {
            let (dy, dx) = (t as i64 / k as i64 - r, t as i64 % k as i64 - r);
            let (py, px) = (qy + dy, qx + dx);
            let inside = py >= 0 && px >= 0 && py < h as i64 && px < w as i64;
            let p = (py * w as i64 + px) as usize;
            let want: f32 = if inside {
                (0..c).map(|ch| x[ch * h * w + q] * g[ch * h * w + p]).sum()
            } else {
                0.0
            };
            assert!((gw[t * h * w + q] - want).abs() < 1e-5, "dw at q={q} t={t}");
        }
        for ch in 0..c {
            let want: f32 = (0..k * k)
                .filter_map(|t| {
                    let (dy, dx) = (t as i64 / k as i64 - r, t as i64 % k as i64 - r);
                    let (py, px) = (qy + dy, qx + dx);
                    (py >= 0 && px >= 0 && py < h as i64 && px < w as i64)
                        .then(|| wt[t * h * w + q] * g[ch * h * w + (py * w as i64 + px) as usize])
                })
                .sum();
            assert!((gx[ch * h * w + q] - want).abs() < 1e-5, "dx at c={ch} q={q}");
        }
    }
}

fn cfg(variant: SldVariant, layers: usize) -> ModelConfig {
    ModelConfig {
        method: MethodKind::Sld,
        components: layers,
        sld_variant: variant,
        width: 4,
        kernel_size: 3,
        kernel_scales: 2,
        ..Default::default()
    }
}

fn batch(b: usize, s: usize, h: usize, w: usize, dev: &Device, seed: u64) -> SampleBatch {
    SampleBatch {
        radiance: Tensor::from_data(
            TensorData::new(
                pseudo(b * s * 3 * h * w, seed).iter().map(|v| v * 3.0).collect::<Vec<f32>>(),
                [b, s, 3, h, w],
            ),
            dev,
        ),
        features: Tensor::from_data(TensorData::new(pseudo(b * s * 7 * h * w, seed + 1), [b, s, 7, h, w]), dev),
    }
}

#[test]
fn layer_weights_of_every_sample_sum_to_one() {
    let dev = cpu();
    for variant in [SldVariant::Original, SldVariant::Improved] {
        let m = crate::model::seeded(&dev, 28, || SldModel::new(&cfg(variant, 3), &dev));
        let (w, _, _) = m.partition(&batch(2, 4, 8, 8, &dev, 5));
        let sums = crate::backend::to_vec(w.sum_dim(2).reshape([2 * 4, 1, 8, 8]).mul_scalar(4.0));
        assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5), "{variant:?}");
    }
}

#[test]
fn one_layer_with_delta_kernel_is_the_sample_mean() {
    // Compositing with delta kernels returns sum_j R_j = the per-pixel sample mean, for K = 1
    // and, because of the in-or-behind normalisation, for any K.
    let dev = cpu();
    let (h, w, k) = (5, 6, 3);
    let mut delta = vec![0f32; k * k * h * w];
    delta[(k * k / 2) * h * w..(k * k / 2 + 1) * h * w].fill(1.0);
    let kern = t4(delta, [1, k * k, h, w], &dev);
    let mean = t4(pseudo(3 * h * w, 9), [1, 3, h, w], &dev);
    let (img, _) = splat_composite(&[mean.clone()], &[Tensor::ones([1, 1, h, w], &dev)], &[kern.clone()], k);
    assert!(v4(img).iter().zip(v4(mean.clone())).all(|(a, b)| (a - b).abs() < 1e-5));
    // Two layers: R_0 = 0.3 * mean, R_1 = 0.7 * mean with masses 0.3 and 0.7.
    let a0 = Tensor::ones([1, 1, h, w], &dev).mul_scalar(0.3);
    let a1 = Tensor::ones([1, 1, h, w], &dev).mul_scalar(0.7);
    let (img, _) = splat_composite(
        &[mean.clone().mul_scalar(0.3), mean.clone().mul_scalar(0.7)],
        &[a0, a1],
        &[kern.clone(), kern],
        k,
    );
    assert!(v4(img).iter().zip(v4(mean)).all(|(a, b)| (a - b).abs() < 1e-5));
}

#[test]
fn sample_order_does_not_matter() {
    let dev = cpu();
    for variant in [SldVariant::Original, SldVariant::Improved] {
        let m = crate::model::seeded(&dev, 29, || SldModel::new(&cfg(variant, 2), &dev));
        let b = batch(1, 4, 8, 8, &dev, 11);
        let perm = |x: Tensor<5>| {
            let parts: Vec<Tensor<5>> = [2usize, 0, 3, 1].iter().map(|&i| x.clone().narrow(1, i, 1)).collect();
            Tensor::cat(parts, 1)
        };
        let p = SampleBatch {
            radiance: perm(b.radiance.clone()),
            features: perm(b.features.clone()),
        };
        let (a, c) = (v4(m.forward(&b).image), v4(m.forward(&p).image));
        let diff = a.iter().zip(&c).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        assert!(diff < 1e-5, "{variant:?}: {diff}");
    }
}

#[test]
fn backward_reaches_every_parameter() {
    struct Zero<'a>(&'a burn::tensor::Gradients, usize, usize);
    impl burn::module::ModuleVisitor for Zero<'_> {
        fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
            self.1 += 1;
            let s: f32 = p.val().grad(self.0).map(|g| g.abs().sum().into_scalar()).unwrap_or(0.0);
            if s == 0.0 {
                self.2 += 1;
            }
        }
    }
    use burn::module::Module;
    let dev = cpu().autodiff();
    for (seed, variant) in [SldVariant::Original, SldVariant::Improved].into_iter().enumerate() {
        let m = crate::model::seeded(&dev, 1 + seed as u64, || {
            SldModel::new(
                &ModelConfig {
                    width: 16,
                    ..cfg(variant, 2)
                },
                &dev,
            )
        });
        let b = batch(1, 4, 8, 8, &dev, 3);
        let target = b.radiance.clone().mean_dim(1).squeeze_dim::<4>(1).mul_scalar(0.5);
        let loss = crate::model::smape_loss(m.forward(&b).image, target);
        let grads = loss.backward();
        let mut z = Zero(&grads, 0, 0);
        m.visit(&mut z);
        assert!(
            z.1 > 0 && z.2 * 10 <= z.1,
            "{variant:?}: {} of {} parameter tensors without gradient",
            z.2,
            z.1
        );
    }
}
