//! The shipped models of models/: each loads and denoises a tiny frame to finite values, and
//! `denoise` without --run uses the default shipped model (KPAL-C, the best of models/EVAL.md),
//! or for an input without some feature buffers the first stand-in whose needs it meets.

mod common;
use common::*;

const SHIPPED: [&str; 5] = ["ours-c4", "ours-c2", "kpal-c", "kpal-c-albedo", "kpal-c-dropout"];

#[test]
fn every_shipped_model_denoises_a_tiny_frame() {
    let d = scratch("shipped");
    let input = tiny_dataset().join("test/001_objects/spp0004_seed00.exr");
    for name in SHIPPED {
        let dir = std::path::Path::new("models").join(name);
        for f in ["config.toml", "best.json", "best/model.bpk", "MODEL.md"] {
            assert!(dir.join(f).exists(), "{name}: {f} missing");
        }
        let size = std::fs::metadata(dir.join("best/model.bpk")).unwrap().len();
        assert!(size < 10 << 20, "{name}: {size} bytes is too large for git");
        let out = d.join(format!("{name}.exr"));
        let (ok, _, err) = run(&[
            "denoise",
            "--model",
            name,
            "--input",
            input.to_str().unwrap(),
            "--output",
            out.to_str().unwrap(),
        ]);
        assert!(ok, "{name}: {err}");
        let (f, _) = decompdn::io::frame::Frame::load(&out).unwrap();
        assert!(f.color().iter().all(|v| v.is_finite()), "{name}: non-finite output");
    }
}

/// `decompdn denoise` of `input` into `output`, with `--model NAME` when given.
fn denoise(model: Option<&str>, input: &std::path::Path, output: &std::path::Path) -> (bool, String, String) {
    let mut args = vec!["denoise", "--input", input.to_str().unwrap(), "--output", output.to_str().unwrap()];
    if let Some(m) = model {
        args.extend(["--model", m]);
    }
    run(&args)
}

#[test]
fn denoise_without_a_run_uses_the_default_shipped_model() {
    let d = scratch("default-model");
    let input = tiny_dataset().join("test/001_objects/spp0004_seed00.exr");
    let (a, b) = (d.join("default.exr"), d.join("named.exr"));
    let (ok, _, err) = denoise(None, &input, &a);
    assert!(ok, "{err}");
    let (ok, _, err) = denoise(Some(decompdn::run_dir::shipped::DEFAULT), &input, &b);
    assert!(ok, "{err}");
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let (ok, _, err) = denoise(Some("nope"), &input, &a);
    for needle in ["no shipped model \"nope\"", "kpal-c", "ours-c2", "ours-c4"] {
        assert!(!ok && err.contains(needle), "{needle}: {err}");
    }
}

#[test]
fn denoise_without_a_run_gives_a_partial_input_to_the_stand_in_it_meets() {
    use decompdn::io::channels::Buffer;
    use decompdn::run_dir::shipped::{DEFAULT, STAND_INS, WITHOUT_FEATURES};
    let d = scratch("default-partial");
    let with_albedo = STAND_INS.iter().find(|s| s.needs_albedo).unwrap().name;
    // Without depth the albedo stand-in denoises; without albedo (and depth), the dropout model.
    for (absent, want) in [
        (vec![Buffer::Depth], with_albedo),
        (vec![Buffer::Depth, Buffer::Albedo], WITHOUT_FEATURES),
    ] {
        let (mut f, _) = decompdn::io::frame::Frame::load(&tiny_dataset().join("test/001_objects/spp0004_seed00.exr")).unwrap();
        for b in &absent {
            f.buffers.remove(b);
        }
        let input = d.join(format!("partial_{}.exr", absent.len()));
        f.save(&input).unwrap();
        let (a, b) = (d.join("default.exr"), d.join("named.exr"));
        let (ok, _, err) = denoise(None, &input, &a);
        assert!(ok, "{err}");
        assert!(
            err.contains(&format!("models/{want} (")) && err.contains("instead"),
            "{want}: {err}"
        );
        let (ok, _, err) = denoise(Some(want), &input, &b);
        assert!(ok, "{err}");
        assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap(), "{want}");
        // Named explicitly, the default model does not give way: it needs the buffers.
        let (ok, _, err) = denoise(Some(DEFAULT), &input, &a);
        assert!(!ok && err.contains("feature_dropout"), "{err}");
        assert!(absent.len() > 1 || err.contains("depth"), "{err}");
    }
}
