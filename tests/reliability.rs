//! Reliability on tiny data (issue 17): writes never destroy inputs, a run folder is the truth
//! for a resumed run, no dead-end run folders, SIGINT checkpoints, huge radiance never gives
//! NaN, best/ is written whole, and the smaller messages.

mod common;
use common::*;
use std::path::Path;

const KPAL: &str = "configs/cpu/kpal-c.toml";
const TINY: [&str; 4] = [
    "train.patch_size=16",
    "data.spp=[2, 4, 8]",
    "data.val_spp=4",
    "train.validate_every=2",
];

fn train(out: &Path, sets: &[&str], extra: &[&str]) -> (bool, String, String) {
    let mut all: Vec<&str> = TINY.to_vec();
    all.extend_from_slice(sets);
    train_tiny(KPAL, out, &all, extra)
}

/// A trained tiny KPAL-C run, made once per test binary.
fn trained() -> &'static Path {
    static RUN: std::sync::OnceLock<std::path::PathBuf> = std::sync::OnceLock::new();
    RUN.get_or_init(|| {
        let out = scratch("rel-run").join("run");
        let (ok, _, err) = train(&out, &["train.steps=4"], &[]);
        assert!(ok, "{err}");
        out
    })
}

fn noisy_input() -> std::path::PathBuf {
    tiny_dataset().join("test/001_objects/spp0004_seed00.exr")
}

#[test]
fn output_equal_to_an_input_is_refused_and_the_input_survives() {
    let d = scratch("rel-same");
    let input = d.join("a.exr");
    std::fs::copy(noisy_input(), &input).unwrap();
    let before = std::fs::read(&input).unwrap();
    let run = trained().to_str().unwrap();
    let i = input.to_str().unwrap();
    assert_fails(
        &["denoise", "--run", run, "--input", i, "--output", i],
        &["destroy the input", "a.exr"],
    );
    // Through a hard link too.
    let link = d.join("link.exr");
    std::fs::hard_link(&input, &link).unwrap();
    assert_fails(
        &["denoise", "--run", run, "--input", i, "--output", link.to_str().unwrap()],
        &["destroy the input"],
    );
    assert_eq!(std::fs::read(&input).unwrap(), before, "the input was changed");
    // A folder, and a name that is not .exr.
    assert_fails(
        &["denoise", "--run", run, "--input", i, "--output", d.to_str().unwrap()],
        &["is a folder"],
    );
    assert_fails(
        &["denoise", "--run", run, "--input", i, "--output", d.join("o.png").to_str().unwrap()],
        &[".exr", "--preview"],
    );
    assert!(!d.join("o.png").exists());
    // Bad tiling is refused even for a frame smaller than a tile.
    assert_fails(
        &[
            "denoise",
            "--run",
            run,
            "--input",
            i,
            "--output",
            d.join("o.exr").to_str().unwrap(),
            "--tile",
            "30",
        ],
        &["--tile 30"],
    );
}

#[test]
fn resume_takes_the_runs_own_config_and_refuses_changes() {
    let d = scratch("rel-resume");
    let out = d.join("run");
    let (ok, _, err) = train(&out, &["train.steps=6"], &["--until", "2"]);
    assert!(ok, "{err}");
    let stored = std::fs::read_to_string(out.join("config.toml")).unwrap();
    assert!(stored.contains("steps = 6"), "{stored}");
    // The original command without its --set would change steps: refused, run untouched.
    let o = out.to_str().unwrap();
    let data = tiny_dataset().to_str().unwrap();
    let err = assert_fails(
        &["train", "--config", KPAL, "--data", data, "--out", o, "--resume"],
        &["--resume continues the run", "train.steps"],
    );
    assert!(!err.contains("panicked"));
    assert_eq!(std::fs::read_to_string(out.join("config.toml")).unwrap(), stored);
    // --resume alone continues with the run's config (and its recorded dataset).
    let (ok, stdout, err) = run(&["train", "--out", o, "--resume"]);
    assert!(ok, "{err}");
    assert!(stdout.contains("6 steps"), "{stdout}");
    assert_eq!(std::fs::read_to_string(out.join("config.toml")).unwrap(), stored);
    // A safe change is taken and logged.
    let (ok, _, err) = run(&["train", "--out", o, "--resume", "--set", "train.validate_every=3"]);
    assert!(ok, "{err}");
    assert!(std::fs::read_to_string(out.join("changes.log"))
        .unwrap()
        .contains("train.validate_every: 2 -> 3"));
    // So is the inference default, which training does not read.
    let (ok, _, err) = run(&["train", "--out", o, "--resume", "--set", "inference.ensemble=8"]);
    assert!(ok, "{err}");
    assert!(std::fs::read_to_string(out.join("changes.log"))
        .unwrap()
        .contains("inference.ensemble:"));
    assert!(std::fs::read_to_string(out.join("config.toml"))
        .unwrap()
        .contains("[inference]\nensemble = 8"));
}

#[test]
fn a_failed_start_leaves_no_dead_end() {
    let d = scratch("rel-dead");
    let out = d.join("run");
    // Patch larger than the 16 px images: fails after the folder exists.
    let (ok, _, err) = train(&out, &["train.steps=2", "train.patch_size=64"], &[]);
    assert!(!ok && err.contains("patch_size"), "{err}");
    assert!(out.join("config.toml").exists());
    // --resume says to start afresh; starting again works.
    assert_fails(
        &["train", "--out", out.to_str().unwrap(), "--resume"],
        &["no checkpoint to resume", "without --resume"],
    );
    let (ok, _, err) = train(&out, &["train.steps=2"], &[]);
    assert!(ok, "{err}");
    assert!(err.contains("starting afresh"), "{err}");
    // A folder with trained state is still refused.
    let (ok, _, err) = train(&out, &["train.steps=2"], &[]);
    assert!(!ok && err.contains("holds trained state"), "{err}");
}

#[test]
fn sigint_writes_a_checkpoint_and_says_how_to_resume() {
    let d = scratch("rel-sigint");
    let out = d.join("run");
    let data = tiny_dataset().to_str().unwrap().to_string();
    let mut cmd = bin();
    cmd.args(["train", "--config", KPAL, "--data", &data, "--out", out.to_str().unwrap()]);
    for s in TINY.iter().chain(&["train.steps=100000", "train.checkpoint_every=100000"]) {
        cmd.args(["--set", s]);
    }
    let child = cmd
        .stderr(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Wait until training runs (the log appears), then interrupt.
    let t = std::time::Instant::now();
    while !out.join("log.csv").exists() && t.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    std::thread::sleep(std::time::Duration::from_millis(300));
    let status = std::process::Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let res = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(!res.status.success(), "SIGINT must exit non-zero");
    assert!(err.contains("interrupted at step") && err.contains("--resume"), "{err}");
    let state = decompdn::run_dir::read_state(&out.join("last.json")).unwrap();
    assert!(state.step > 0 && state.stopped.as_deref() == Some("interrupted"), "{state:?}");
}

#[test]
fn a_time_budget_stops_at_a_checkpoint() {
    let d = scratch("rel-budget");
    let out = d.join("run");
    let (ok, stdout, err) = train(&out, &["train.steps=100000"], &["--max-minutes", "0.02"]);
    assert!(ok, "{err}");
    assert!(stdout.contains("stopped: time budget"), "{stdout}");
    let state = decompdn::run_dir::read_state(&out.join("last.json")).unwrap();
    assert!(state.planned_steps.is_some() && state.step < 100000, "{state:?}");
    assert!(state.elapsed_s < 0.02 * 60.0 * 3.0, "{state:?}");
}

#[test]
fn a_cpu_time_budget_stops_and_has_best_weights() {
    let d = scratch("rel-cpu-budget");
    let out = d.join("run");
    // validate_every far beyond the budget: the run validates when the time runs out instead.
    let (ok, stdout, err) = train(
        &out,
        &["train.steps=100000", "train.budget_clock=\"cpu\"", "train.validate_every=50000"],
        &["--max-minutes", "0.02"],
    );
    assert!(ok, "{err}");
    assert!(stdout.contains("stopped: time budget"), "{stdout}");
    let state = decompdn::run_dir::read_state(&out.join("last.json")).unwrap();
    assert!(state.step < 100000 && state.cpu_s >= 0.02 * 60.0, "{state:?}");
    assert!(state.best_val.is_some() && out.join("best/model.bpk").exists(), "{state:?}");
    let cfg = std::fs::read_to_string(out.join("config.toml")).unwrap();
    assert!(cfg.contains("budget_clock = \"cpu\""), "{cfg}");
    assert_fails(
        &[
            "train",
            "--config",
            KPAL,
            "--out",
            d.join("bad").to_str().unwrap(),
            "--set",
            "train.budget_clock=\"gpu\"",
        ],
        &["budget_clock"],
    );
}

#[test]
fn huge_radiance_gives_a_finite_output_and_a_warning() {
    let d = scratch("rel-huge");
    let (mut f, _) = decompdn::io::frame::Frame::load(&noisy_input()).unwrap();
    let c = f.buffers.get_mut(&decompdn::io::channels::Buffer::Color).unwrap();
    c.iter_mut().for_each(|v| *v = 1e38);
    c[0] = 3e38;
    let input = d.join("huge.exr");
    f.save(&input).unwrap();
    let output = d.join("out.exr");
    let (ok, _, err) = run(&[
        "denoise",
        "--run",
        trained().to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        output.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(err.contains("clamped"), "{err}");
    let (out, _) = decompdn::io::frame::Frame::load(&output).unwrap();
    assert!(
        out.color()
            .iter()
            .all(|v| v.is_finite() && *v <= decompdn::io::frame::MAX_RADIANCE * 1.01),
        "non-finite or overflowing output"
    );
}

#[test]
fn best_is_a_whole_folder_that_says_what_it_holds() {
    let run = trained();
    let best: decompdn::run_dir::TrainState = serde_json::from_str(&std::fs::read_to_string(run.join("best.json")).unwrap()).unwrap();
    assert_eq!(best.dir, "best");
    let inner: decompdn::run_dir::TrainState =
        serde_json::from_str(&std::fs::read_to_string(run.join("best/state.json")).unwrap()).unwrap();
    assert_eq!(inner, best);
    for f in ["best/model.bpk", "best/optim.bpk"] {
        assert!(run.join(f).exists(), "{f}");
    }
    assert!(!run.join("best.tmp").exists() && !run.join("best.old").exists());
}

#[test]
fn smaller_messages() {
    let d = scratch("rel-small");
    let run_dir = trained().to_str().unwrap();
    // A damaged model.bpk suggests the other checkpoint.
    let broken = d.join("broken");
    copy_dir(trained(), &broken);
    std::fs::write(broken.join("best/model.bpk"), b"not a burnpack").unwrap();
    let i = noisy_input();
    assert_fails(
        &[
            "denoise",
            "--run",
            broken.to_str().unwrap(),
            "--input",
            i.to_str().unwrap(),
            "--output",
            d.join("o.exr").to_str().unwrap(),
        ],
        &["--checkpoint last"],
    );
    // eval given a dataset root suggests its test split.
    assert_fails(
        &["eval", "--data", tiny_dataset().to_str().unwrap(), "--run", run_dir],
        &["dataset root", "test"],
    );
    // The same run twice.
    assert_fails(
        &[
            "eval",
            "--data",
            tiny_dataset().join("test").to_str().unwrap(),
            "--run",
            run_dir,
            "--run",
            run_dir,
        ],
        &["given twice"],
    );
    // data.val_spp the data lacks names data.val_spp.
    let (ok, _, err) = train(&d.join("v"), &["train.steps=2", "data.val_spp=64"], &[]);
    assert!(!ok && err.contains("data.val_spp"), "{err}");
    // A new schedule kind via --set replaces the old kind's keys.
    let (ok, out, err) = run(&[
        "config",
        "--config",
        KPAL,
        "--set",
        "train.schedule.kind=halve",
        "--set",
        "train.schedule.every=5",
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("kind = \"halve\"") && out.contains("every = 5"), "{out}");
    // A hidden folder in a split is not a scene; a text file named .exr is reported unreadable.
    let data = d.join("data");
    copy_dir(tiny_dataset(), &data);
    std::fs::create_dir_all(data.join("test/.ipynb_checkpoints")).unwrap();
    std::fs::write(data.join("test/001_objects/spp0002_seed01.exr"), b"hello").unwrap();
    let (ok, out, err) = run(&["inspect", data.join("test").to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(!out.contains(".ipynb"), "{out}");
    assert!(out.contains("NOT READABLE") && out.contains("spp0002_seed01.exr"), "{out}");
}

#[test]
fn an_input_data_window_offset_is_kept() {
    let d = scratch("rel-window");
    let (f, _) = decompdn::io::frame::Frame::load(&noisy_input()).unwrap();
    let mut g = f.clone();
    g.origin = (7, -3);
    let input = d.join("offset.exr");
    g.save(&input).unwrap();
    let output = d.join("out.exr");
    let (ok, _, err) = run(&[
        "denoise",
        "--run",
        trained().to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        output.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let (out, _) = decompdn::io::frame::Frame::load(&output).unwrap();
    assert_eq!(out.origin, (7, -3));
}
