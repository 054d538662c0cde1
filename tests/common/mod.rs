//! Helpers for the CLI tests: the built binary, and tiny data made by the project itself.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_decompdn"))
}

/// Run the binary; returns (success, stdout, stderr).
pub fn run(args: &[&str]) -> (bool, String, String) {
    let out: Output = bin().args(args).output().expect("run decompdn");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

/// Assert a clean failure: non-zero exit, no panic, message containing every `needles`.
pub fn assert_fails(args: &[&str], needles: &[&str]) -> String {
    let (ok, _, err) = run(args);
    assert!(!ok, "expected failure: {args:?}");
    assert!(!err.contains("panicked"), "panic for {args:?}: {err}");
    for n in needles {
        assert!(err.contains(n), "message for {args:?} lacks {n:?}: {err}");
    }
    err
}

/// A fresh scratch folder under target/tmp.
pub fn scratch(name: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    std::fs::create_dir_all(&p).unwrap();
    p
}

/// The `--preset tiny` dataset, rendered once per test binary.
pub fn tiny_dataset() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = scratch("tiny-data").join("data");
        decompdn::render::render_dataset(&dir, &decompdn::render::RenderSpec::tiny(), true).unwrap();
        dir
    })
}

/// Copy a folder tree.
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()))
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

/// Run `decompdn train --config CONFIG --data <tiny> --out OUT --set S ...` (plus `extra`
/// arguments); returns (success, stdout, stderr).
pub fn train_tiny(config: &str, out: &Path, sets: &[&str], extra: &[&str]) -> (bool, String, String) {
    let data = tiny_dataset().to_str().unwrap().to_string();
    let out = out.to_str().unwrap().to_string();
    let mut args: Vec<&str> = vec!["train", "--config", config, "--data", &data, "--out", &out];
    for s in sets {
        args.extend(["--set", s]);
    }
    args.extend_from_slice(extra);
    run(&args)
}
