//! Run folders written by an earlier main (tests/fixtures/run-e15d2e6, made before the
//! redesign of issue 18) still denoise to the same image and still resume.

mod common;
use common::*;
use std::path::{Path, PathBuf};

const FIXTURE: &str = "tests/fixtures/run-e15d2e6";

/// A copy of the fixture run `name` (in a scratch folder of its own for test `test`) whose
/// config names the test's tiny dataset.
fn old_run(test: &str, name: &str) -> PathBuf {
    let dst = scratch(&format!("old-{test}-{name}")).join(name);
    copy_dir(&Path::new(FIXTURE).join(name), &dst);
    let cfg = dst.join("config.toml");
    let text = std::fs::read_to_string(&cfg).unwrap();
    let data = tiny_dataset().to_str().unwrap().replace('\\', "/");
    assert!(text.contains("path = \"/tmp/fixgen/data\""), "fixture config: {text}");
    std::fs::write(&cfg, text.replace("/tmp/fixgen/data", &data)).unwrap();
    dst
}

fn read_color(path: &Path) -> Vec<f32> {
    let (f, _) = decompdn::io::frame::Frame::load(path).unwrap();
    f.color().to_vec()
}

#[test]
fn old_runs_denoise_to_the_same_image() {
    for name in ["kpal-c", "ours-c2", "sld-c2", "sld-c2-original"] {
        let dir = old_run("denoise", name);
        let out = dir.parent().unwrap().join("out.exr");
        let input = Path::new(FIXTURE).join("input.exr");
        let (ok, _, err) = run(&[
            "denoise",
            "--run",
            dir.to_str().unwrap(),
            "--input",
            input.to_str().unwrap(),
            "--output",
            out.to_str().unwrap(),
        ]);
        assert!(ok, "{name}: {err}");
        let (got, want) = (
            read_color(&out),
            read_color(&Path::new(FIXTURE).join(format!("{name}.denoised.exr"))),
        );
        assert_eq!(got.len(), want.len());
        let worst = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs() / (b.abs() + 1e-3))
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "{name}: denoised image moved by {worst} (relative)");
    }
}

#[test]
fn old_runs_resume() {
    for name in ["kpal-c", "ours-c2", "sld-c2", "sld-c2-original"] {
        let dir = old_run("resume", name);
        let (ok, _, err) = run(&["train", "--out", dir.to_str().unwrap(), "--resume"]);
        assert!(ok, "{name}: {err}");
        assert!(err.contains("resuming") && err.contains("at step 2"), "{name}: {err}");
        let state = decompdn::run_dir::read_state(&dir.join("last.json")).unwrap();
        assert_eq!(state.step, 4, "{name}: {state:?}");
    }
}
