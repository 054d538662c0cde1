//! Training tests on tiny data: every cpu config runs, resume is exact, SIGKILL is survivable.

mod common;
use common::*;
use decompdn::config::Config;
use decompdn::run_dir::read_state;
use decompdn::train::{train, TrainArgs};
use std::path::{Path, PathBuf};

/// Overrides that shrink any config to tiny data (16 px images with spp 2, 4, 8).
const TINY: [&str; 4] = [
    "train.patch_size=16",
    "data.spp=[2, 4, 8]",
    "data.val_spp=4",
    "train.validate_every=1",
];

fn cpu_configs() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir("configs/cpu")
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    v.sort();
    v
}

#[test]
fn every_cpu_config_trains_two_steps() {
    let d = scratch("every");
    let configs = cpu_configs();
    assert!(configs.len() >= 14, "{configs:?}");
    for c in configs {
        let out = d.join(c.file_stem().unwrap());
        let mut args = vec![
            "train",
            "--config",
            c.to_str().unwrap(),
            "--data",
            tiny_dataset().to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--set",
            "train.steps=2",
        ];
        for t in TINY {
            args.extend(["--set", t]);
        }
        // Sample-based configs need per-sample files: the tiny set has them at 4 spp.
        if c.file_stem().unwrap().to_string_lossy().starts_with("sld") {
            args.extend(["--set", "data.spp=[4]"]);
        }
        let (ok, stdout, err) = run(&args);
        assert!(ok, "{}: {err}", c.display());
        assert!(stdout.contains("2 steps"), "{stdout}");
        for f in [
            "config.toml",
            "last.json",
            "best.json",
            "best/model.bpk",
            "best/optim.bpk",
            "log.csv",
            "loss.png",
        ] {
            assert!(out.join(f).exists(), "{}: no {f}", c.display());
        }
        let log = std::fs::read_to_string(out.join("log.csv")).unwrap();
        assert!(log.starts_with("step,train_loss,val_smape,lr,penalty_weight,elapsed_s"));
        assert_eq!(log.lines().count(), 3, "{log}");
    }
}

fn tiny_config(steps: usize) -> Config {
    let mut sets: Vec<String> = TINY.iter().map(|s| s.to_string()).collect();
    sets.push(format!("train.steps={steps}"));
    sets.push("train.checkpoint_every=2".into());
    sets.push("model.width=4".into());
    Config::load(Path::new("configs/cpu/ours-c3.toml"), &sets).unwrap()
}

fn args(cfg: Config, out: &Path, resume: bool, until: Option<usize>) -> TrainArgs {
    TrainArgs {
        config: cfg,
        data: Some(tiny_dataset().to_path_buf()),
        out: out.to_path_buf(),
        resume,
        until,
        device: decompdn::backend::cpu(),
        extra_devices: Vec::new(),
        quiet: true,
    }
}

/// All parameters of a saved model, in visiting order.
fn weights(run: &Path) -> Vec<f32> {
    struct Collect(Vec<f32>);
    impl burn::module::ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<burn::prelude::Tensor<D>>) {
            self.0.extend(p.val().into_data().convert::<f32>().try_into_vec::<f32>().unwrap());
        }
    }
    use burn::module::Module;
    let state = read_state(&run.join("last.json")).unwrap();
    let cfg = Config::load(&run.join("config.toml"), &[]).unwrap();
    let dev = decompdn::backend::cpu();
    let m = decompdn::model::Denoiser::new(&cfg.model, &dev)
        .unwrap()
        .load_weights(&run.join(&state.dir).join("model.bpk"))
        .unwrap();
    let mut c = Collect(Vec::new());
    m.visit(&mut c);
    c.0
}

#[test]
fn resume_is_exact() {
    let d = scratch("resume");
    let n = 6;
    train(args(tiny_config(n), &d.join("whole"), false, None)).unwrap();
    let r = train(args(tiny_config(n), &d.join("halves"), false, Some(n / 2))).unwrap();
    assert_eq!(r.steps, n / 2);
    // A second run in the same folder without --resume is refused.
    let e = train(args(tiny_config(n), &d.join("halves"), false, None)).err().expect("refused");
    assert!(format!("{e:#}").contains("--resume"));
    let r = train(args(tiny_config(n), &d.join("halves"), true, None)).unwrap();
    assert_eq!(r.steps, n);
    let (a, b) = (weights(&d.join("whole")), weights(&d.join("halves")));
    assert_eq!(a.len(), b.len());
    let max = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    assert!(max < 1e-6, "weights differ by {max}");
    // The logs agree too (same steps, same losses).
    let la = std::fs::read_to_string(d.join("whole/log.csv")).unwrap();
    let lb = std::fs::read_to_string(d.join("halves/log.csv")).unwrap();
    let col = |s: &str| {
        s.lines()
            .map(|l| l.split(',').take(2).collect::<Vec<_>>().join(","))
            .collect::<Vec<_>>()
    };
    assert_eq!(col(&la), col(&lb));
}

#[test]
fn sigkill_then_resume() {
    let d = scratch("kill");
    let out = d.join("run");
    let mut args: Vec<String> = [
        "train",
        "--config",
        "configs/cpu/kpal-c.toml",
        "--data",
        tiny_dataset().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--set",
        "train.steps=100000",
        "--set",
        "train.checkpoint_every=3",
        "--set",
        "model.width=4",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    for t in TINY {
        args.extend(["--set".to_string(), t.replace("validate_every=1", "validate_every=5")]);
    }
    let mut child = bin().args(&args).stderr(std::process::Stdio::null()).spawn().unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    // Wait for a few checkpoints, then kill at an arbitrary moment.
    while std::time::Instant::now() < deadline {
        if let Ok(s) = read_state(&out.join("last.json")) {
            if s.step >= 9 {
                break;
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
    let killed_at = read_state(&out.join("last.json")).unwrap().step;
    assert!(killed_at >= 9);
    // Resume to a step a little beyond: --set train.steps keeps the schedule's total the same
    // only if it is unchanged, so stop with --until instead.
    let target = killed_at + 4;
    let mut resume = args.clone();
    resume.extend(["--resume".into(), "--until".into(), target.to_string()]);
    let (ok, stdout, err) = run(&resume.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "{err}");
    assert!(stdout.contains(&format!("{target} steps")), "{stdout}");
    assert_eq!(read_state(&out.join("last.json")).unwrap().step, target);
}

#[test]
fn data_parallel_equals_one_device() {
    // Two replicas on the CPU device, a batch of 3 split 2 + 1, the variance penalty on: the
    // same weights as one device up to float rounding (the losses are weighted by share).
    let d = scratch("data-parallel");
    let cfg = || {
        let mut c = tiny_config(4);
        c.train.batch_size = 3;
        c
    };
    train(args(cfg(), &d.join("one"), false, None)).unwrap();
    let mut two = args(cfg(), &d.join("two"), false, None);
    two.extra_devices = vec![decompdn::backend::cpu()];
    train(two).unwrap();
    let (a, b) = (weights(&d.join("one")), weights(&d.join("two")));
    let scale = a.iter().fold(0f32, |m, x| m.max(x.abs()));
    let max = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    assert!(max < 1e-4 * scale, "weights differ by {max} (scale {scale})");
    assert_eq!(a.len(), b.len());
}

/// The guard of the penalty fix (README, "Why learned masks trailed"): Ours-C2 trained briefly
/// with the variance penalty on (weight 10) still uses every auxiliary buffer, and its
/// decomposition U-Net is not all dead. Before the fix the penalty drove that U-Net dead and
/// the output stopped responding to albedo, normal and depth (7e-9 after 2000 steps).
#[test]
fn a_briefly_trained_decomposition_uses_every_auxiliary_buffer() {
    let d = scratch("aux");
    let mut sets: Vec<String> = TINY.iter().map(|s| s.to_string()).collect();
    sets.extend(
        [
            "train.steps=120",
            "train.batch_size=4",
            "train.validate_every=60",
            "train.checkpoint_every=120",
            "model.width=8",
        ]
        .map(String::from),
    );
    sets.push("train.variance_penalty={ weight = 10.0, until_step = 120 }".into());
    let cfg = Config::load(Path::new("configs/cpu/ours-c2.toml"), &sets).unwrap();
    train(args(cfg, &d.join("run"), false, None)).unwrap();
    let dev = decompdn::backend::cpu();
    let run = decompdn::run_dir::TrainedRun::open(&d.join("run"), decompdn::run_dir::Checkpoint::Last, &dev).unwrap();
    let mut warnings = Vec::new();
    let input = tiny_dataset().join("val/000_room/spp0004_seed00.exr");
    let render = decompdn::data::inputs::Render::load(&input, None, &mut warnings).unwrap();
    let response = decompdn::train::probe::aux_response(&run.model, &render, &dev).unwrap();
    for (buffer, d) in &response {
        // Before the fix the response was 7e-9; a used buffer moves the output by far more.
        assert!(*d > 1e-6, "the output does not respond to {buffer}: {response:?}");
    }
    let health = std::fs::read_to_string(d.join("run/health.csv")).unwrap();
    let last: Vec<&str> = health.lines().filter(|l| l.starts_with("120,")).collect();
    assert!(last.iter().any(|l| l.contains("decomposer1")), "{health}");
    assert!(last.iter().all(|l| !l.ends_with(",1.0000")), "a module is all dead: {health}");
}
