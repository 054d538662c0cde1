//! The bf16 mode end to end (issue 19): a whole model's denoised frame against fp32, the
//! configuration key and flag, the emulated tile units (`DECOMPDN_EMULATE_AMX`), and the
//! fallback to fp32 where the CPU has neither AMX-BF16 nor AVX512-BF16 (forced with
//! `DECOMPDN_NO_BF16` on a CPU that has them). Where the CPU has neither, the bf16 paths run on
//! the emulation, so these tests check them on every machine. The kernels themselves are tested against the f32 passes in
//! `src/ops/bf16`. This file's tests share one process-wide precision: each one that selects
//! it holds [`PRECISION`] while it runs in it (and selects fp32 again when it passes).

mod common;
use common::*;
use decompdn::config::{Config, Precision};
use decompdn::data::inputs::Render;
use decompdn::io::channels::Buffer;
use decompdn::io::frame::Frame;
use decompdn::model::Denoiser;
use decompdn::ops::precision;

/// Held by each test while it selects a precision (the choice is one per process).
static PRECISION: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn synthetic(w: usize, h: usize, seed: u64) -> Render {
    let mut rng = decompdn::rng::Rng::new(seed);
    let mut f = Frame::new(w, h);
    for b in Buffer::ALL {
        f.buffers.insert(b, (0..b.channels() * w * h).map(|_| rng.f32()).collect());
    }
    Render::new(f, None)
}

/// Ours-C2 at width 32 (so that every U-Net level and the KPAL heads take the bf16 paths, the
/// direct and the im2col ones): the denoised image in bf16 within 1e-2 of fp32's largest value.
/// On the CPU's bf16 units where it has them (AMX or AVX512-BF16), and also, in a child process
/// (the process-wide choice is made once, from the environment), on the emulated units.
#[test]
fn denoised_frame_in_bf16_is_close_to_fp32() {
    if precision::bf16_available() {
        compare_denoised_frames();
    }
    in_an_emulation_child("denoised_frame_in_bf16_is_close_to_fp32", "compared on emulated tile units");
}

fn compare_denoised_frames() {
    let cfg = Config::load(std::path::Path::new("configs/cpu/ours-c2.toml"), &["model.width=32".into()]).unwrap();
    let dev = decompdn::backend::cpu();
    let model = Denoiser::new_seeded(&cfg.model, &dev, 3).unwrap();
    let render = synthetic(64, 48, 1);
    let _held = PRECISION.lock().unwrap_or_else(|e| e.into_inner());
    precision::select(Precision::Fp32);
    let fp32 = decompdn::infer::denoise_frame(&model, &render, &dev, None).unwrap().image;
    let (used, _) = precision::select(Precision::Bf16);
    assert_eq!(used, Precision::Bf16);
    let bf16 = decompdn::infer::denoise_frame(&model, &render, &dev, None).unwrap().image;
    precision::select(Precision::Fp32);
    let scale = fp32.iter().fold(0f32, |m, v| m.max(v.abs()));
    let worst = fp32.iter().zip(&bf16).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(scale > 0.0 && worst.is_finite());
    assert!(worst <= 1e-2 * scale, "bf16 differs from fp32 by {worst} (largest value {scale})");
    // bf16 is not fp32: some difference must show, or the bf16 kernels did not run.
    assert!(worst > 0.0, "bf16 output identical to fp32: the bf16 passes were not used");
    let unit = precision::bf16_unit_name();
    eprintln!("compared on {unit}: max difference {worst:.3e} of {scale:.3e}");
}

/// Two convolutions in a row as one op in bf16 (`ops::conv_chain`: the first's output kept as
/// bf16 pairs, the second's packed input; `src/ops/chain.rs`) give the bits of the two run as
/// separate bf16 ops: the output and, through autodiff, the gradients of the input, both
/// weights and both biases. A U-Net level's two (the second's ReLU) with a first convolution
/// that splits (67 -> 64), and a residual block's (none), each where the chain applies. On the
/// CPU's bf16 units where it has them, and in a child process on the emulated ones.
#[cfg(all(feature = "flex", target_arch = "x86_64"))]
#[test]
fn chained_convolutions_give_the_separate_ones_bits_in_bf16() {
    if precision::bf16_available() {
        compare_chained_convolutions();
    }
    in_an_emulation_child(
        "chained_convolutions_give_the_separate_ones_bits_in_bf16",
        "chained on emulated tile units",
    );
}

/// Runs test `name` again in a child process on the emulated tile units (`DECOMPDN_EMULATE_AMX`:
/// the process-wide unit is chosen once, from the environment), which must pass and print
/// `marker`; not from such a child, or where bf16 is turned off.
fn in_an_emulation_child(name: &str, marker: &str) {
    if std::env::var_os("DECOMPDN_EMULATE_AMX").is_some() || std::env::var_os("DECOMPDN_NO_BF16").is_some() {
        eprintln!("the emulation is this process's unit, or bf16 is turned off (DECOMPDN_NO_BF16): no child");
        return;
    }
    let o = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", name, "--nocapture", "--test-threads=1"])
        .env("DECOMPDN_EMULATE_AMX", "1")
        .env_remove("DECOMPDN_NO_BF16")
        .output()
        .unwrap();
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "on the emulated units:\n{out}\n{err}");
    assert!(out.contains("1 passed"), "the child ran no test:\n{out}");
    assert!(err.contains(marker), "the child did not run on the emulation:\n{err}");
}

#[cfg(all(feature = "flex", target_arch = "x86_64"))]
fn compare_chained_convolutions() {
    use burn::prelude::*;
    use decompdn::model::blocks::conv3;
    use decompdn::ops::{chain_shape, conv_chain, ConvForward};
    let dev = Device::flex().autodiff();
    let pseudo = |dims: [usize; 4], seed: u64| -> Tensor<4> {
        let mut rng = decompdn::rng::Rng::new(seed);
        let v: Vec<f32> = (0..dims.iter().product::<usize>()).map(|_| rng.range(-1.0, 1.0)).collect();
        Tensor::from_data(burn::tensor::TensorData::new(v, dims), &dev)
    };
    fn bits<const D: usize>(t: Tensor<D>) -> Vec<u32> {
        t.into_data().try_into_vec::<f32>().unwrap().iter().map(|v| v.to_bits()).collect()
    }
    let _held = PRECISION.lock().unwrap_or_else(|e| e.into_inner());
    let (used, _) = precision::select(Precision::Bf16);
    assert_eq!(used, Precision::Bf16);
    for (cin, relu_b) in [(67, true), (64, false)] {
        let (a, b) = (conv3(cin, 64, &dev), conv3(64, 64, &dev));
        let x = pseudo([2, cin, 4, 32], cin as u64).require_grad();
        let s = chain_shape(&a, &b, &x, relu_b).expect("one op");
        assert!(precision::chained(&s.a, &s.b), "{cin} -> 64 -> 64 chains in bf16");
        let ours = conv_chain(&a, &b, x.clone(), relu_b);
        let mid = a.forward_fast_relu(x.clone());
        let two = if relu_b { b.forward_fast_relu(mid) } else { b.forward_fast(mid) };
        assert_eq!(bits(ours.clone()), bits(two.clone()), "{cin}: output");
        let g = pseudo(ours.dims(), 5);
        let (ga, gb) = ((ours * g.clone()).sum().backward(), (two * g).sum().backward());
        assert_eq!(bits(x.grad(&ga).unwrap()), bits(x.grad(&gb).unwrap()), "{cin}: dx");
        for (name, conv) in [("first", &a), ("second", &b)] {
            let w = conv.weight.val();
            assert_eq!(bits(w.grad(&ga).unwrap()), bits(w.grad(&gb).unwrap()), "{cin}: {name} weight");
            let bias = conv.bias.as_ref().unwrap().val();
            assert_eq!(bits(bias.grad(&ga).unwrap()), bits(bias.grad(&gb).unwrap()), "{cin}: {name} bias");
        }
    }
    precision::select(Precision::Fp32);
    eprintln!("chained on {}", precision::bf16_unit_name());
}

#[test]
fn precision_is_a_train_key_and_flag_with_a_fallback_notice() {
    let d = scratch("bf16-train");
    let sets = [
        "train.steps=2",
        "train.patch_size=8",
        "train.validate_every=2",
        "train.checkpoint_every=2",
    ];
    let (ok, _, err) = train_tiny("configs/cpu/kpal-c.toml", &d.join("amx"), &sets, &["--precision", "bf16"]);
    assert!(ok, "{err}");
    let written = std::fs::read_to_string(d.join("amx/config.toml")).unwrap();
    assert!(written.contains("precision = \"bf16\""), "{written}");
    if precision::bf16_available() && !precision::bf16_emulated() {
        assert!(err.contains("precision: bf16"), "{err}");
    }
    // `train --precision bf16` in a child process with `env` set and the other variable unset.
    let train_with = |name: &str, env: &str, unset: &str| {
        let out = d.join(name);
        let mut cmd = bin();
        cmd.env(env, "1")
            .env_remove(unset)
            .args(["train", "--config", "configs/cpu/kpal-c.toml", "--data"]);
        cmd.arg(tiny_dataset()).arg("--out").arg(&out);
        for s in sets {
            cmd.args(["--set", s]);
        }
        let o = cmd.args(["--precision", "bf16"]).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(o.status.success(), "{name}: {err}");
        assert!(out.join("last.json").exists(), "{name}: no last.json");
        err
    };
    // Without the units (forced here): fp32, with a one-line notice, and the run still trains.
    let err = train_with("no-bf16", "DECOMPDN_NO_BF16", "DECOMPDN_EMULATE_AMX");
    assert!(err.contains("needs AMX-BF16") && err.contains("running fp32"), "{err}");
    // On the emulated units (any CPU): bf16 with its notice, and the run trains.
    let err = train_with("emulated", "DECOMPDN_EMULATE_AMX", "DECOMPDN_NO_BF16");
    assert!(err.contains("bf16 on emulated tile units"), "{err}");
    let log = std::fs::read_to_string(d.join("emulated/log.csv")).unwrap();
    let last = log.lines().last().unwrap();
    assert!(last.starts_with("2,") && !last.contains("NaN"), "emulated bf16 training: {log}");
}

#[test]
fn bad_precision_is_named() {
    assert_fails(
        &["config", "--config", "configs/cpu/kpal-c.toml", "--set", "train.precision=\"fp16\""],
        &["precision", "fp32", "bf16"],
    );
    assert_fails(
        &["denoise", "--precision", "fp16", "--input", "x.exr", "--output", "y.exr"],
        &["fp16", "fp32"],
    );
}
