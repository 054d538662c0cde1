//! Numerical tests of the pixel models on the CPU backend (tolerances stated per test).

use super::kernels::{apply_kernels, combine_scales, down_avg};
use super::penalty::variance_penalty;
use super::tests_support::*;
use super::tree::Topology;
use super::*;
use crate::backend::cpu;
use crate::config::{MethodKind, ModelConfig, UserDecomposition};
use burn::tensor::activation::softmax;

/// Naive per-pixel loop with the same tap convention and replicated edges.
fn naive_apply(img: &[f32], wts: &[f32], c: usize, h: usize, w: usize, k: usize) -> Vec<f32> {
    let r = k as i64 / 2;
    let mut out = vec![0f32; c * h * w];
    for ch in 0..c {
        for y in 0..h as i64 {
            for x in 0..w as i64 {
                let mut acc = 0f32;
                for dy in -r..=r {
                    for dx in -r..=r {
                        let t = ((dy + r) * k as i64 + (dx + r)) as usize;
                        let sy = (y + dy).clamp(0, h as i64 - 1) as usize;
                        let sx = (x + dx).clamp(0, w as i64 - 1) as usize;
                        acc += wts[t * h * w + y as usize * w + x as usize] * img[ch * h * w + sy * w + sx];
                    }
                }
                out[ch * h * w + y as usize * w + x as usize] = acc;
            }
        }
    }
    out
}

#[test]
fn kernel_application_matches_naive_loop() {
    let dev = cpu();
    let (c, h, w, k) = (3, 7, 9, 5);
    let img = pseudo(c * h * w, 11);
    let wts = pseudo(k * k * h * w, 12);
    let got = v(apply_kernels(
        t4(img.clone(), [1, c, h, w], &dev),
        t4(wts.clone(), [1, k * k, h, w], &dev),
        k,
    ));
    let want = naive_apply(&img, &wts, c, h, w, k);
    for (a, b) in got.iter().zip(&want) {
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }
}

#[test]
fn delta_kernel_returns_input_and_softmax_kernels_sum_to_one() {
    let dev = cpu();
    let (h, w, k) = (8, 8, 5);
    let img = pseudo(3 * h * w, 5);
    let mut delta = vec![0f32; k * k * h * w];
    let centre = (k / 2) * k + k / 2;
    delta[centre * h * w..(centre + 1) * h * w].fill(1.0);
    let got = v(apply_kernels(
        t4(img.clone(), [1, 3, h, w], &dev),
        t4(delta, [1, k * k, h, w], &dev),
        k,
    ));
    assert!(got.iter().zip(&img).all(|(a, b)| (a - b).abs() < 1e-6));
    // The denoiser's kernels: softmax over taps sums to 1 at every pixel (tolerance 1e-5).
    let den = crate::model::seeded(&dev, 21, || kpal::KpalDenoiser::new(4, 4, k, 3, &dev));
    let out = den.forward(t4(img, [1, 3, h, w], &dev), t4(pseudo(4 * h * w, 6), [1, 4, h, w], &dev));
    assert_eq!(out.kernels.len(), 3);
    for kern in out.kernels {
        let sums = v(kern.sum_dim(1));
        assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5), "{sums:?}");
    }
}

#[test]
fn alpha_zero_gives_finest_scale() {
    let dev = cpu();
    let fine = t4(pseudo(3 * 8 * 8, 1), [1, 3, 8, 8], &dev);
    let mid = t4(pseudo(3 * 4 * 4, 2), [1, 3, 4, 4], &dev);
    let coarse = t4(pseudo(3 * 2 * 2, 3), [1, 3, 2, 2], &dev);
    let zeros = vec![Tensor::zeros([1, 1, 8, 8], &dev), Tensor::zeros([1, 1, 4, 4], &dev)];
    let out = combine_scales(vec![fine.clone(), mid.clone(), coarse.clone()], zeros);
    assert!(v(out).iter().zip(v(fine.clone())).all(|(a, b)| (a - b).abs() < 1e-6));
    // alpha = 1 swaps the low band: down(out) equals down(up(mid-level result)) = mid-level result.
    let ones = vec![Tensor::ones([1, 1, 8, 8], &dev), Tensor::zeros([1, 1, 4, 4], &dev)];
    let out = combine_scales(vec![fine, mid.clone(), coarse], ones);
    assert!(v(down_avg(out)).iter().zip(v(mid)).all(|(a, b)| (a - b).abs() < 1e-5));
}

#[test]
fn shapes_for_every_k() {
    let dev = cpu();
    for k in 1..=6 {
        let c = if k == 1 {
            cfg(MethodKind::Kpal, 1, UserDecomposition::None)
        } else {
            cfg(MethodKind::Ours, k, UserDecomposition::None)
        };
        let m = crate::model::seeded(&dev, 22, || PixelModel::new(&c, &dev).unwrap());
        let out = m.forward(&batch(2, 12, 8, &dev, false));
        assert_eq!(out.image.dims(), [2, 3, 12, 8], "K={k}");
        assert_eq!(out.leaves.len(), k);
        for l in &out.leaves {
            assert_eq!(l.denoised.dims(), [2, 3, 12, 8]);
        }
    }
    let m = crate::model::seeded(&dev, 23, || {
        PixelModel::new(&cfg(MethodKind::Kpal, 2, UserDecomposition::DiffuseSpecular), &dev).unwrap()
    });
    assert_eq!(m.forward(&batch(1, 8, 8, &dev, true)).leaves.len(), 2);
}

#[test]
fn odd_sizes_are_padded_and_cropped() {
    let dev = cpu();
    let m = Denoiser::new(&cfg(MethodKind::Ours, 3, UserDecomposition::None), &dev).unwrap();
    let mut f = crate::io::frame::Frame::new(13, 7);
    use crate::io::channels::Buffer;
    for b in [Buffer::Color, Buffer::Albedo, Buffer::Normal, Buffer::Depth] {
        f.buffers.insert(b, pseudo(b.channels() * 13 * 7, 3));
    }
    let out = crate::infer::denoise_frame(&m, &crate::data::inputs::Render::pixels_only(f), &dev, None).unwrap();
    assert_eq!((out.width, out.height), (13, 7));
    assert_eq!(out.image.len(), 3 * 13 * 7);
    assert_eq!(out.leaves.len(), 3);
}

#[test]
fn components_sum_to_input() {
    let dev = cpu();
    for k in [2, 3, 4, 6] {
        let m = crate::model::seeded(&dev, 24, || {
            PixelModel::new(&cfg(MethodKind::Ours, k, UserDecomposition::None), &dev).unwrap()
        });
        let b = batch(1, 8, 8, &dev, false);
        let out = m.forward(&b);
        let sum = out.leaves.iter().map(|l| l.noisy.clone()).reduce(|a, b| a + b).unwrap();
        let masks = out.leaves.iter().map(|l| l.mask.clone().unwrap()).reduce(|a, b| a + b).unwrap();
        assert!(
            v(sum)
                .iter()
                .zip(v(b.color.clone()))
                .all(|(a, b)| (a - b).abs() < 1e-5 * (1.0 + b.abs())),
            "K={k}"
        );
        assert!(v(masks).iter().all(|s| (s - 1.0).abs() < 1e-5), "K={k} masks sum to 1");
        // Each leaf's noisy component is its effective mask times the colour.
        for l in &out.leaves {
            let want = l.mask.clone().unwrap() * b.color.clone();
            assert!(v(l.noisy.clone()).iter().zip(v(want)).all(|(a, b)| (a - b).abs() < 1e-5));
        }
    }
}

#[test]
fn variance_penalty_by_hand() {
    let dev = cpu();
    let px = |vals: [f32; 2]| t4(vec![vals[0], vals[0], vals[0], vals[1], vals[1], vals[1]], [1, 3, 1, 2], &dev);
    // K = 4 (no scaling): pixel 0 masks (0.1, 0.2, 0.3, 0.4), pixel 1 all 0.25.
    // mean 0.25; squared deviations 0.0225+0.0025+0.0025+0.0225 = 0.05 per channel at pixel 0.
    // R = (3 * 0.05) / (2 pixels * 3 channels * 4 leaves) = 0.00625
    let masks = vec![px([0.1, 0.25]), px([0.2, 0.25]), px([0.3, 0.25]), px([0.4, 0.25])];
    let r: f32 = variance_penalty(&masks, &Topology::new(4)).into_scalar();
    assert!((r - 0.00625).abs() < 1e-7, "{r}");
    // K = 3: leaves 3 (depth 1), 4, 5 (depth 2, scaled by 2).
    // pixel 0: masks (0.5, 0.25, 0.25) -> scaled (0.5, 0.5, 0.5): deviation 0.
    // pixel 1: masks (0.4, 0.2, 0.4) -> scaled (0.4, 0.4, 0.8): mean 0.5333..,
    //   deviations^2 = 0.017777.. + 0.017777.. + 0.071111.. = 0.106666..
    // R = 3 * 0.106666.. / (2 * 3 * 3) = 0.0177777..
    let masks = vec![px([0.5, 0.4]), px([0.25, 0.2]), px([0.25, 0.4])];
    let r: f32 = variance_penalty(&masks, &Topology::new(3)).into_scalar();
    assert!((r - 0.32 / 18.0).abs() < 1e-6, "{r}");
}

/// Sum of |grad| over a module's parameters.
#[test]
fn gradients_reach_every_module() {
    let dev = cpu().autodiff();
    let m = crate::model::seeded(&dev, 7, || {
        PixelModel::new(
            &ModelConfig {
                width: 8,
                ..cfg(MethodKind::Ours, 4, UserDecomposition::None)
            },
            &dev,
        )
        .unwrap()
    });
    let b = batch(1, 8, 8, &dev, false);
    let out = m.forward(&b);
    let target = b.color.clone().mul_scalar(0.5);
    let loss = smape_loss(out.image.clone(), target) + m.penalty(&out).unwrap().mul_scalar(10.0);
    let grads = loss.backward();
    let check = |name: &str, module: &dyn Fn(&mut GradMass)| {
        let mut gm = GradMass::new(&grads);
        module(&mut gm);
        assert!(gm.count > 0 && gm.total > 0.0, "{name}: no gradient");
        // A ReLU unit can be dead at a random init, which zeroes its weights' gradient exactly;
        // with width 8 that is rare, so at most 10% of a module's tensors may have none.
        assert!(
            gm.zero * 10 <= gm.count,
            "{name}: {} of {} parameter tensors have zero gradient",
            gm.zero,
            gm.count
        );
    };
    check("encoder", &|gm| m.encoder.visit(gm));
    for (i, d) in m.decomposers.iter().enumerate() {
        check(&format!("decomposition module {}", i + 1), &|gm| d.visit(gm));
    }
    check("denoiser", &|gm| m.denoiser.visit(gm));
    assert_eq!(m.decomposers.len(), 3);
}

#[test]
fn softmax_helper_is_over_taps() {
    // Guards the convention used by the kernel heads: softmax along dim 1 (taps).
    let dev = cpu();
    let x = t4(pseudo(9 * 4, 1), [1, 9, 2, 2], &dev);
    let s = v(softmax(x, 1).sum_dim(1));
    assert!(s.iter().all(|v| (v - 1.0).abs() < 1e-6));
}

#[test]
fn ours_on_user_components_splits_each_component() {
    // Ours-DS-C3: the tree runs on diffuse and on specular; 6 leaves, 3 per user component,
    // whose noisy components sum to that user component and together to the colour.
    let dev = cpu();
    let m = crate::model::seeded(&dev, 25, || {
        PixelModel::new(&cfg(MethodKind::Ours, 3, UserDecomposition::DiffuseSpecular), &dev).unwrap()
    });
    let b = batch(1, 8, 8, &dev, true);
    let out = m.forward(&b);
    assert_eq!(out.leaves.len(), 6);
    let [d, sp] = b.components.clone().unwrap();
    for (leaves, want) in [(&out.leaves[..3], d), (&out.leaves[3..], sp)] {
        let sum = leaves.iter().map(|l| l.noisy.clone()).reduce(|a, b| a + b).unwrap();
        assert!(v(sum).iter().zip(v(want)).all(|(a, b)| (a - b).abs() < 1e-5 * (1.0 + b.abs())));
    }
    let total = out.leaves.iter().map(|l| l.noisy.clone()).reduce(|a, b| a + b).unwrap();
    assert!(v(total)
        .iter()
        .zip(v(b.color.clone()))
        .all(|(a, b)| (a - b).abs() < 1e-4 * (1.0 + b.abs())));
    let p: f32 = m.penalty(&out).expect("a penalty for learned masks").into_scalar();
    assert!(p.is_finite() && p >= 0.0);
}

/// Every parameter gradient, flattened, in visiting order.
#[cfg(feature = "wgpu")]
struct GradCollect<'a> {
    grads: &'a burn::tensor::Gradients,
    all: Vec<f32>,
}

#[cfg(feature = "wgpu")]
impl burn::module::ModuleVisitor for GradCollect<'_> {
    fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
        // A parameter the loss does not reach has no gradient: count it as zeros (on both backends).
        match p.val().grad(self.grads) {
            Some(g) => self.all.extend(g.into_data().convert::<f32>().try_into_vec::<f32>().unwrap()),
            None => self.all.extend(std::iter::repeat_n(0.0, p.val().shape().num_elements())),
        }
    }
}

/// The GPU backend (wgpu; Mesa's software Vulkan driver lavapipe in CI) computes the same
/// Ours-C2 forward pass and parameter gradients as the CPU backend. Needs `--features wgpu` and
/// a Vulkan adapter; CI installs mesa-vulkan-drivers.
#[cfg(feature = "wgpu")]
#[test]
fn wgpu_matches_cpu_forward_and_backward() {
    let cpu_dev = cpu().autodiff();
    let gpu_dev = crate::backend::device(crate::backend::BackendChoice::Wgpu).unwrap().autodiff();
    let m = crate::model::seeded(&cpu_dev, 3, || {
        PixelModel::new(
            &ModelConfig {
                width: 4,
                ..cfg(MethodKind::Ours, 2, UserDecomposition::None)
            },
            &cpu_dev,
        )
        .unwrap()
    });
    let run = |m: &PixelModel, dev: &Device| -> (Vec<f32>, Vec<f32>) {
        let b = batch(2, 16, 16, dev, false);
        let out = m.forward(&b);
        let loss = smape_loss(out.image.clone(), b.color.clone().mul_scalar(0.5)) + m.penalty(&out).unwrap();
        let grads = loss.backward();
        let mut gc = GradCollect {
            grads: &grads,
            all: Vec::new(),
        };
        m.visit(&mut gc);
        (v(out.image), gc.all)
    };
    let (y_cpu, g_cpu) = run(&m, &cpu_dev);
    let (y_gpu, g_gpu) = run(&m.clone().fork(&gpu_dev), &gpu_dev);
    let max_rel = |a: &[f32], b: &[f32]| {
        assert_eq!(a.len(), b.len());
        let scale = a.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-12);
        a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
    };
    let (dy, dg) = (max_rel(&y_cpu, &y_gpu), max_rel(&g_cpu, &g_gpu));
    println!("wgpu vs cpu: output {dy:.2e}, gradients {dg:.2e} (max abs difference / max abs value)");
    assert!(dy < 1e-4, "outputs differ: {dy}");
    assert!(dg < 1e-3, "gradients differ: {dg}");
}

/// A frame of pseudo-random buffers, its colour spread over two decades of brightness.
fn hdr_frame(w: usize, h: usize) -> crate::io::frame::Frame {
    use crate::io::channels::Buffer;
    let mut f = crate::io::frame::Frame::new(w, h);
    for b in [Buffer::Color, Buffer::Albedo, Buffer::Normal, Buffer::Depth] {
        let v = pseudo(b.channels() * w * h, 5);
        let v = if b == Buffer::Color {
            v.iter().map(|x| 10f32.powf(4.0 * x - 2.0)).collect()
        } else {
            v
        };
        f.buffers.insert(b, v);
    }
    f
}

/// With `normalize_exposure`, a frame k times brighter gives an output exactly k times
/// brighter (for every pixel method, with and without the firefly clamp); without it, the
/// log-colour input makes the output depend on the brightness.
#[test]
fn normalised_exposure_makes_the_models_scale_equivariant() {
    let dev = cpu();
    let render = crate::data::inputs::Render::pixels_only(hdr_frame(16, 12));
    let rel = |a: &[f32], b: &[f32]| {
        let num: f32 = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
        num / b.iter().map(|y| y.abs()).fold(0.0, f32::max)
    };
    for (method, k, clamp) in [
        (MethodKind::Kpal, 1, None),
        (MethodKind::Ours, 3, None),
        (MethodKind::Kpal, 1, Some(4.0)),
    ] {
        let mut c = cfg(method, k, UserDecomposition::None);
        c.firefly_clamp = clamp;
        for (normalize, equivariant) in [(true, true), (false, false)] {
            c.normalize_exposure = normalize;
            let m = Denoiser::new_seeded(&c, &dev, 7).unwrap();
            let base = crate::infer::denoise_frame(&m, &render, &dev, None).unwrap().image;
            for scale in [0.01f32, 100.0] {
                let out = crate::infer::denoise_frame(&m, &render.scaled_radiance(scale), &dev, None)
                    .unwrap()
                    .image;
                let want: Vec<f32> = base.iter().map(|x| x * scale).collect();
                let e = rel(&out, &want);
                if equivariant {
                    assert!(e < 1e-5, "{method:?} clamp {clamp:?} x{scale}: relative difference {e}");
                } else {
                    assert!(
                        e > 1e-3,
                        "{method:?} without normalisation x{scale}: unexpectedly equivariant ({e})"
                    );
                }
            }
        }
    }
}

/// A seeded build gives the same weights while another thread builds models, counts a U-Net's
/// FLOPs and builds a part alone: the backend's random generator is one per process, and these
/// paths draw under the initialisation lock (`flops::unet` once drew at its forward, outside).
#[test]
fn seeded_builds_repeat_while_other_threads_draw() {
    use std::sync::atomic::{AtomicBool, Ordering};
    struct Values(Vec<f32>);
    impl burn::module::ModuleVisitor for Values {
        fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
            self.0.extend(p.val().into_data().convert::<f32>().try_into_vec::<f32>().unwrap());
        }
    }
    let dev = cpu();
    let c = ModelConfig {
        width: 4,
        ..cfg(MethodKind::Ours, 2, UserDecomposition::None)
    };
    let weights = || {
        let mut w = Values(Vec::new());
        Denoiser::new_seeded(&c, &dev, 41).unwrap().visit(&mut w);
        w.0
    };
    let first = weights();
    /// Stops the other thread however the loop below ends (a failed assertion included).
    struct Stop<'a>(&'a AtomicBool);
    impl Drop for Stop<'_> {
        fn drop(&mut self) {
            self.0.store(true, Ordering::Relaxed);
        }
    }
    let stop = AtomicBool::new(false);
    std::thread::scope(|s| {
        s.spawn(|| {
            while !stop.load(Ordering::Relaxed) {
                Denoiser::new(&c, &dev).unwrap();
                crate::model::flops::unet(3, 2, 8, 1);
                crate::model::built(|| kpal::KpalDenoiser::new(4, 4, 3, 2, &dev));
            }
        });
        let _stop = Stop(&stop);
        for round in 0..30 {
            assert!(weights() == first, "round {round}: a seeded build's weights moved");
        }
    });
}
