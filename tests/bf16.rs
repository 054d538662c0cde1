//! The bf16 mode end to end (issue 19): a whole model's denoised frame against fp32, the
//! configuration key and flag, and the fallback to fp32 where the CPU has no AMX-BF16 (forced
//! with `DECOMPDN_NO_AMX` on a CPU that has it). The kernels themselves are tested against the
//! f32 passes in `src/ops/bf16`. This file's tests share one process-wide precision: each one
//! that selects bf16 works only with the result it computes itself.

mod common;
use common::*;
use decompdn::config::{Config, Precision};
use decompdn::data::inputs::Render;
use decompdn::io::channels::Buffer;
use decompdn::io::frame::Frame;
use decompdn::model::Denoiser;
use decompdn::ops::precision;

fn synthetic(w: usize, h: usize, seed: u64) -> Render {
    let mut rng = decompdn::rng::Rng::new(seed);
    let mut f = Frame::new(w, h);
    for b in Buffer::ALL {
        f.buffers.insert(b, (0..b.channels() * w * h).map(|_| rng.f32()).collect());
    }
    Render { frame: f, samples: None }
}

/// Ours-C2 at width 32 (so that every U-Net level and the KPAL heads take the bf16 paths, the
/// direct and the im2col ones): the denoised image in bf16 within 1e-2 of fp32's largest value.
#[test]
fn denoised_frame_in_bf16_is_close_to_fp32() {
    if !precision::bf16_available() {
        eprintln!("no AMX-BF16 here: nothing to compare (bf16 runs as fp32)");
        return;
    }
    let cfg = Config::load(std::path::Path::new("configs/cpu/ours-c2.toml"), &["model.width=32".into()]).unwrap();
    let dev = decompdn::backend::cpu();
    let model = Denoiser::new_seeded(&cfg.model, &dev, 3).unwrap();
    let render = synthetic(64, 48, 1);
    precision::select(Precision::Fp32);
    let fp32 = decompdn::infer::denoise_frame(&model, &render, &dev, None).unwrap().image;
    let (used, notice) = precision::select(Precision::Bf16);
    assert_eq!((used, notice), (Precision::Bf16, None));
    let bf16 = decompdn::infer::denoise_frame(&model, &render, &dev, None).unwrap().image;
    precision::select(Precision::Fp32);
    let scale = fp32.iter().fold(0f32, |m, v| m.max(v.abs()));
    let worst = fp32.iter().zip(&bf16).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(scale > 0.0 && worst.is_finite());
    assert!(worst <= 1e-2 * scale, "bf16 differs from fp32 by {worst} (largest value {scale})");
    // bf16 is not fp32: some difference must show, or the bf16 kernels did not run.
    assert!(worst > 0.0, "bf16 output identical to fp32: the bf16 passes were not used");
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
    if precision::bf16_available() {
        assert!(err.contains("precision: bf16"), "{err}");
    }
    // Without the units (forced here): fp32, with a one-line notice, and the run still trains.
    let data = tiny_dataset().to_str().unwrap().to_string();
    let out = d.join("no-amx");
    let mut cmd = bin();
    cmd.env("DECOMPDN_NO_AMX", "1").args([
        "train",
        "--config",
        "configs/cpu/kpal-c.toml",
        "--data",
        &data,
        "--out",
        out.to_str().unwrap(),
    ]);
    for s in sets {
        cmd.args(["--set", s]);
    }
    let o = cmd.args(["--precision", "bf16"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("needs AMX-BF16") && err.contains("running fp32"), "{err}");
    assert!(out.join("last.json").exists());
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
