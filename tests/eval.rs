//! eval and denoise on tiny data with two tiny runs.

mod common;
use common::*;
use std::path::PathBuf;
use std::sync::OnceLock;

/// The settings of the tiny runs: 3 steps, width 4, 16 px crops, validated at the end.
const TINY: [&str; 6] = [
    "train.steps=3",
    "train.patch_size=16",
    "model.width=4",
    "data.spp=[2, 4, 8]",
    "data.val_spp=4",
    "train.validate_every=3",
];
/// What the tiny KPAL-C run adds to [`TINY`].
const NORMALISED: &str = "model.normalize_exposure=true";

/// Two tiny runs (KPAL-C and Ours-C2, 3 steps, width 4), trained once per test binary. The
/// KPAL-C run normalises exposure (`eval_exposure_scales_inputs_and_references`).
fn runs() -> &'static (PathBuf, PathBuf) {
    static RUNS: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    RUNS.get_or_init(|| {
        let d = scratch("eval-runs");
        let mut out = Vec::new();
        for c in ["kpal-c", "ours-c2"] {
            let run_dir = d.join(c);
            let cfg = format!("configs/cpu/{c}.toml");
            let mut sets = TINY.to_vec();
            if c == "kpal-c" {
                sets.push(NORMALISED);
            }
            let (ok, _, err) = train_tiny(&cfg, &run_dir, &sets, &[]);
            assert!(ok, "{err}");
            out.push(run_dir);
        }
        (out[0].clone(), out[1].clone())
    })
}

#[test]
fn eval_gives_every_row_and_column_and_json() {
    let (a, b) = runs();
    let test = tiny_dataset().join("test");
    let out = scratch("eval-out");
    let (ok, table, err) = run(&[
        "eval",
        "--data",
        test.to_str().unwrap(),
        "--run",
        a.to_str().unwrap(),
        "--run",
        b.to_str().unwrap(),
        "--seeds",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    for row in ["Noisy input", "Cross-bilateral", "KPAL-C", "Ours-C2"] {
        assert!(
            table.lines().filter(|l| l.starts_with(row)).count() >= 4,
            "row {row} missing: {table}"
        );
    }
    for col in [
        "2 spp",
        "4 spp",
        "8 spp",
        "Multi-seed relative variance",
        "SMAPE on 000_motion-grid",
        "smape: mean over pixels",
    ] {
        assert!(table.contains(col), "{col} missing: {table}");
    }
    for f in [
        "results.json",
        "smape_vs_spp.png",
        "variance_vs_spp.png",
        "images/000_motion-grid_spp0004.png",
        "images/001_objects/KPAL-C_spp0008_seed01.exr",
    ] {
        assert!(out.join(f).exists(), "{f} not written");
    }
    let (ok, json, err) = run(&[
        "eval",
        "--data",
        test.to_str().unwrap(),
        "--run",
        a.to_str().unwrap(),
        "--run",
        b.to_str().unwrap(),
        "--spp",
        "2,8",
        "--format",
        "json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["methods"].as_array().unwrap().len(), 4);
    assert_eq!(v["spp"], serde_json::json!([2, 8]));
    assert_eq!(v["summary"].as_array().unwrap().len(), 4 * 2);
    assert_eq!(v["records"].as_array().unwrap().len(), 4 * 2 * 2); // methods x spp x scenes
    for k in ["method", "scene", "spp", "seed", "smape", "relmse", "psnr", "degenerate"] {
        assert!(v["records"][0].get(k).is_some(), "record field {k}");
    }
    for k in [
        "data",
        "seeds",
        "checkpoint",
        "exclude_degenerate",
        "definitions",
        "variance",
        "degenerate",
    ] {
        assert!(v.get(k).is_some(), "field {k}");
    }
    // The noisy row scores the input itself: check one SMAPE by hand.
    let rec = v["records"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["method"] == "Noisy input" && r["spp"] == 2 && r["scene"] == "001_objects")
        .unwrap();
    let scene = test.join("001_objects");
    let (n, _) = decompdn::io::frame::Frame::load(&scene.join("spp0002_seed00.exr")).unwrap();
    let (r, _) = decompdn::io::frame::Frame::load(&scene.join("ref.exr")).unwrap();
    assert!((rec["smape"].as_f64().unwrap() - decompdn::metrics::smape(n.color(), r.color())).abs() < 1e-9);
    let csv = run(&[
        "eval",
        "--data",
        test.to_str().unwrap(),
        "--run",
        a.to_str().unwrap(),
        "--spp",
        "4",
        "--format",
        "csv",
    ])
    .1;
    assert_eq!(csv.lines().count(), 1 + 3 * 2);
}

#[test]
fn eval_and_denoise_bad_inputs() {
    let (a, _) = runs();
    let d = scratch("eval-bad");
    assert_fails(
        &["eval", "--data", d.join("nothing").to_str().unwrap(), "--run", a.to_str().unwrap()],
        &["nothing", "no such folder"],
    );
    assert_fails(
        &[
            "eval",
            "--data",
            tiny_dataset().join("test").to_str().unwrap(),
            "--run",
            d.to_str().unwrap(),
        ],
        &["not a run folder"],
    );
    assert_fails(
        &[
            "eval",
            "--data",
            tiny_dataset().join("test").to_str().unwrap(),
            "--run",
            a.to_str().unwrap(),
            "--spp",
            "64",
        ],
        &["spp 64", "has spp"],
    );
    // A colour-only input lacks the features the model needs.
    let col = d.join("colour_only.exr");
    let c = vec![1.0f32; 16];
    decompdn::io::exr::write_exr(&col, 4, 4, &[("R".into(), &c), ("G".into(), &c), ("B".into(), &c)]).unwrap();
    assert_fails(
        &[
            "denoise",
            "--run",
            a.to_str().unwrap(),
            "--input",
            col.to_str().unwrap(),
            "--output",
            d.join("o.exr").to_str().unwrap(),
        ],
        &["colour_only.exr", "albedo", "--albedo"],
    );
    let junk = d.join("junk.exr");
    std::fs::write(&junk, b"junk").unwrap();
    assert_fails(
        &[
            "denoise",
            "--run",
            a.to_str().unwrap(),
            "--input",
            junk.to_str().unwrap(),
            "--output",
            d.join("o.exr").to_str().unwrap(),
        ],
        &["junk.exr"],
    );
}

#[test]
fn eval_reports_broken_data() {
    let (a, _) = runs();
    let d = scratch("eval-broken");
    let data = d.join("test");
    copy_dir(&tiny_dataset().join("test"), &data);
    // A noisy render smaller than its reference.
    let scene = data.join("001_objects");
    let (f, _) = decompdn::io::frame::Frame::load(&scene.join("spp0002_seed00.exr")).unwrap();
    f.crop(0, 0, 12, 12).save(&scene.join("spp0002_seed00.exr")).unwrap();
    assert_fails(
        &["eval", "--data", data.to_str().unwrap(), "--run", a.to_str().unwrap(), "--spp", "2"],
        &["spp0002_seed00.exr", "12x12", "16x16"],
    );
    // A truncated render.
    let bytes = std::fs::read(scene.join("spp0004_seed00.exr")).unwrap();
    std::fs::write(scene.join("spp0004_seed00.exr"), &bytes[..bytes.len() / 3]).unwrap();
    assert_fails(
        &["eval", "--data", data.to_str().unwrap(), "--run", a.to_str().unwrap(), "--spp", "4"],
        &["spp0004_seed00.exr", "not a readable OpenEXR"],
    );
    // An empty split.
    let empty = d.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    assert_fails(
        &["eval", "--data", empty.to_str().unwrap(), "--run", a.to_str().unwrap()],
        &["empty", "split is empty"],
    );
}

#[test]
fn denoise_writes_image_components_and_preview() {
    let (_, b) = runs();
    let d = scratch("denoise");
    let input = tiny_dataset().join("test/001_objects/spp0004_seed00.exr");
    let out = d.join("clean.exr");
    let (ok, stdout, err) = run(&[
        "denoise",
        "--run",
        b.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
        "--components",
        d.join("comp").to_str().unwrap(),
        "--preview",
        d.join("p.png").to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(stdout.contains("peak memory") && stdout.contains("16x16"), "{stdout}");
    let (f, _) = decompdn::io::frame::Frame::load(&out).unwrap();
    assert_eq!((f.width, f.height), (16, 16));
    for leaf in 0..2 {
        for k in ["noisy", "mask", "denoised"] {
            assert!(d.join(format!("comp/leaf{leaf}_{k}.exr")).exists());
        }
    }
    // The leaves' noisy components sum to the input colour.
    let (n, _) = decompdn::io::frame::Frame::load(&input).unwrap();
    let (l0, _) = decompdn::io::frame::Frame::load(&d.join("comp/leaf0_noisy.exr")).unwrap();
    let (l1, _) = decompdn::io::frame::Frame::load(&d.join("comp/leaf1_noisy.exr")).unwrap();
    for i in 0..n.color().len() {
        assert!((l0.color()[i] + l1.color()[i] - n.color()[i]).abs() < 1e-4 * (1.0 + n.color()[i]));
    }
    assert!(d.join("p.png").exists());
}

#[test]
fn tiled_equals_untiled() {
    use decompdn::config::{MethodKind, ModelConfig};
    use decompdn::infer::{denoise_frame, Tiling};
    use decompdn::io::channels::Buffer;
    let dev = decompdn::backend::cpu();
    let cfg = ModelConfig {
        method: MethodKind::Kpal,
        components: 1,
        width: 4,
        kernel_size: 3,
        ..Default::default()
    };
    let model = decompdn::model::Denoiser::new_seeded(&cfg, &dev, 3).unwrap();
    let (w, h) = (150, 98);
    let mut f = decompdn::io::frame::Frame::new(w, h);
    let mut rng = decompdn::rng::Rng::new(5);
    for b in [Buffer::Color, Buffer::Albedo, Buffer::Normal, Buffer::Depth] {
        f.buffers.insert(b, (0..b.channels() * w * h).map(|_| rng.f32()).collect());
    }
    let f = decompdn::data::inputs::Render::pixels_only(f);
    let whole = denoise_frame(&model, &f, &dev, None).unwrap();
    // The KPAL-C receptive field is < 64 px: an overlap of 64 makes tiles exact.
    let tiled = denoise_frame(&model, &f, &dev, Some(Tiling { tile: 136, overlap: 64 })).unwrap();
    let diff = whole
        .image
        .iter()
        .zip(&tiled.image)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    eprintln!("tiled diff {diff}");
    assert!(diff < 1e-5, "tiled differs from whole by {diff}");
    // With too little context the seams show: the comparison above can fail.
    let seamy = denoise_frame(&model, &f, &dev, Some(Tiling { tile: 40, overlap: 4 })).unwrap();
    let diff = whole
        .image
        .iter()
        .zip(&seamy.image)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    eprintln!("seamy diff {diff}");
    assert!(diff > 1e-5, "{diff}");
}

#[test]
fn sample_based_run_evaluates_and_denoises() {
    let d = scratch("sld-eval");
    let run_dir = d.join("sld");
    let (ok, _, err) = train_tiny(
        "configs/cpu/sld-c2-original.toml",
        &run_dir,
        &[
            "train.steps=2",
            "train.patch_size=16",
            "data.spp=[4]",
            "data.val_spp=4",
            "train.validate_every=2",
        ],
        &[],
    );
    assert!(ok, "{err}");
    let test = tiny_dataset().join("test");
    let (ok, table, err) = run(&[
        "eval",
        "--data",
        test.to_str().unwrap(),
        "--run",
        run_dir.to_str().unwrap(),
        "--spp",
        "4",
        "--seeds",
        "2",
    ]);
    assert!(ok, "{err}");
    assert!(table.lines().any(|l| l.starts_with("S-LD-C2 (original)")), "{table}");
    // At a level without per-sample files the error says what is missing.
    assert_fails(
        &[
            "eval",
            "--data",
            test.to_str().unwrap(),
            "--run",
            run_dir.to_str().unwrap(),
            "--spp",
            "2",
        ],
        &["per-sample file", "spp0002_seed00.samples.exr"],
    );
    let input = test.join("001_objects/spp0004_seed00.exr");
    let (ok, out, err) = run(&[
        "denoise",
        "--run",
        run_dir.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        d.join("o.exr").to_str().unwrap(),
    ]);
    assert!(ok && out.contains("16x16"), "{err}");
    let no_samples = test.join("001_objects/spp0002_seed00.exr");
    assert_fails(
        &[
            "denoise",
            "--run",
            run_dir.to_str().unwrap(),
            "--input",
            no_samples.to_str().unwrap(),
            "--output",
            d.join("o.exr").to_str().unwrap(),
        ],
        &["--samples"],
    );
}

#[test]
fn exclude_degenerate_drops_them_from_the_means() {
    let (a, _) = runs();
    let test = tiny_dataset().join("test");
    let get = |extra: &[&str]| -> serde_json::Value {
        let mut args = vec![
            "eval",
            "--data",
            test.to_str().unwrap(),
            "--run",
            a.to_str().unwrap(),
            "--format",
            "json",
        ];
        args.extend_from_slice(extra);
        let (ok, json, err) = run(&args);
        assert!(ok, "{err}");
        serde_json::from_str(&json).unwrap()
    };
    let all = get(&[]);
    let excl = get(&["--exclude-degenerate"]);
    assert_eq!(excl["exclude_degenerate"], true);
    let degenerate = all["degenerate"].as_array().unwrap();
    for s in excl["summary"].as_array().unwrap() {
        let (m, spp) = (s["method"].as_str().unwrap(), s["spp"].as_u64().unwrap());
        let total = all["records"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|r| r["method"] == m && r["spp"] == spp)
            .count();
        let bad = degenerate.iter().filter(|r| r["method"] == m && r["spp"] == spp).count();
        assert_eq!(s["count"].as_u64().unwrap() as usize, total - bad, "{m} {spp}");
        // The noisy and classical rows are never degenerate.
        if m == "Noisy input" || m == "Cross-bilateral" {
            assert_eq!(bad, 0);
        }
    }
}

#[test]
fn curves_plot_several_runs_and_reject_a_non_run() {
    let (a, b) = runs();
    let d = scratch("curves");
    let png = d.join("c.png");
    let (ok, out, err) = run(&[
        "curves",
        "--run",
        a.to_str().unwrap(),
        "--run",
        b.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("| kpal-c | 3 |") && out.contains("| ours-c2 | 3 |"), "{out}");
    assert!(std::fs::metadata(&png).unwrap().len() > 1000);
    assert_fails(
        &["curves", "--run", d.to_str().unwrap(), "--out", png.to_str().unwrap()],
        &["no log.csv", "decompdn train"],
    );
}

#[test]
fn eval_without_runs_gives_the_reference_rows() {
    let test = tiny_dataset().join("test");
    let (ok, json, err) = run(&["eval", "--data", test.to_str().unwrap(), "--format", "json", "--seeds", "2"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    let methods: Vec<&str> = v["methods"].as_array().unwrap().iter().map(|m| m.as_str().unwrap()).collect();
    assert_eq!(methods, ["Noisy input", "Cross-bilateral"]);
    assert_eq!(v["first_run"], 2);
    let smape = |m: &str| {
        v["summary"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|s| s["method"] == m)
            .map(|s| s["smape"].as_f64().unwrap())
            .collect::<Vec<_>>()
    };
    assert!(smape("Noisy input").iter().all(|s| s.is_finite() && *s > 0.0));
    assert!(smape("Cross-bilateral").iter().all(|s| s.is_finite() && *s > 0.0));
    assert!(v["degenerate"].as_array().unwrap().is_empty());
}

/// `--exposure K` scales every noisy render and reference (the noisy row's SMAPE moves through
/// the metric's epsilon), is recorded in results.json and the table, and rejects bad values.
#[test]
fn eval_exposure_scales_inputs_and_references() {
    let (a, _) = runs();
    let cfg = std::fs::read_to_string(a.join("config.toml")).unwrap();
    assert!(cfg.contains("normalize_exposure = true"), "{cfg}");
    let test = tiny_dataset().join("test");
    let out = scratch("eval-exposure");
    let json_at = |k: &str| {
        let dir = out.join(k);
        let (ok, json, err) = run(&[
            "eval",
            "--data",
            test.to_str().unwrap(),
            "--run",
            a.to_str().unwrap(),
            "--format",
            "json",
            "--exposure",
            k,
            "--out",
            dir.to_str().unwrap(),
        ]);
        assert!(ok, "{err}");
        serde_json::from_str::<serde_json::Value>(&json).unwrap()
    };
    let (one, fifty) = (json_at("1"), json_at("50"));
    // The run is scale-equivariant, so its output at 50 is 50 times its output at 1: the noisy
    // colour was scaled and its albedo, normal and depth were not.
    let image = |k: &str| {
        let p = out.join(k).join("images/001_objects/KPAL-C_spp0008_seed00.exr");
        decompdn::io::frame::Frame::load(&p).unwrap().0.color().to_vec()
    };
    let (a1, a50) = (image("1"), image("50"));
    let worst = a1
        .iter()
        .zip(&a50)
        .map(|(x, y)| (50.0 * x - y).abs() / (1.0 + y.abs()))
        .fold(0f32, f32::max);
    assert!(worst < 1e-4, "output at 50 against 50 x output at 1: {worst}");
    assert!(one.get("exposure").is_none(), "exposure 1 is not written");
    assert_eq!(fifty["exposure"], 50.0);
    let first = |v: &serde_json::Value, m: &str| {
        v["summary"].as_array().unwrap().iter().find(|s| s["method"] == m).unwrap()["smape"]
            .as_f64()
            .unwrap()
    };
    assert!(first(&one, "Noisy input") != first(&fifty, "Noisy input"));
    assert!(first(&fifty, "KPAL-C").is_finite());
    let (ok, table, err) = run(&["eval", "--data", test.to_str().unwrap(), "--exposure", "0.1"]);
    assert!(ok, "{err}");
    assert!(table.contains("multiplied by 0.1 (--exposure)"), "{table}");
    assert_fails(
        &["eval", "--data", test.to_str().unwrap(), "--exposure", "0"],
        &["--exposure", "positive"],
    );
}

/// A copy of the tiny test split whose noisy renders lack `absent` (ref.exr kept).
fn split_without(name: &str, absent: &[decompdn::io::channels::Buffer]) -> PathBuf {
    let out = scratch(name);
    let split = decompdn::io::dataset::Split::open(&tiny_dataset().join("test")).unwrap();
    for scene in &split.scenes {
        let dir = out.join(&scene.name);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(&scene.reference, dir.join("ref.exr")).unwrap();
        for n in &scene.noisy {
            let (mut f, _) = decompdn::io::frame::Frame::load(&n.path).unwrap();
            for b in absent {
                f.buffers.remove(b);
            }
            f.save(&dir.join(n.path.file_name().unwrap())).unwrap();
        }
    }
    out
}

/// The tiny KPAL-C run fine-tuned (`train.init_from`) with `extra` settings at a learning rate
/// too small to move its weights, into `dir/NAME`.
fn fine_tuned_tiny(dir: &std::path::Path, name: &str, extra: &[&str]) -> (PathBuf, String) {
    let (a, _) = runs();
    let tuned = dir.join(name);
    let from = format!("train.init_from=\"{}\"", a.display());
    // The source run's settings (init_from needs its [model] section) plus the fine-tune's.
    let mut sets = TINY.to_vec();
    sets.extend([NORMALISED, "train.learning_rate=1e-30", &from]);
    sets.extend_from_slice(extra);
    let (ok, _, err) = train_tiny("configs/cpu/kpal-c.toml", &tuned, &sets, &[]);
    assert!(ok, "{err}");
    (tuned, err)
}

/// `decompdn denoise --run RUN --input INPUT --output DIR/OUT EXTRA...`: (success, stderr, output path).
fn denoise_with(run_dir: &std::path::Path, input: &std::path::Path, out: PathBuf, extra: &[&str]) -> (bool, String, PathBuf) {
    let mut args = vec![
        "denoise",
        "--run",
        run_dir.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let (ok, _, err) = run(&args);
    (ok, err, out)
}

#[test]
fn feature_dropout_runs_denoise_without_features_and_init_from_loads_weights() {
    use decompdn::io::channels::Buffer;
    let (a, _) = runs();
    let d = scratch("dropout");
    // Fine-tune the tiny KPAL-C with dropout and rotated normals at a learning rate too small
    // to move its weights: its output must equal the source run's.
    let (tuned, err) = fine_tuned_tiny(&d, "tuned", &["train.feature_dropout=0.3", "train.rotate_normals=true"]);
    assert!(err.contains("starting from the weights of"), "{err}");
    let input = tiny_dataset().join("test/001_objects/spp0004_seed00.exr");
    let denoise = |model: &std::path::Path, input: &std::path::Path, out: &str| denoise_with(model, input, d.join(out), &[]);
    let (ok, err, src_out) = denoise(a, &input, "src.exr");
    assert!(ok, "{err}");
    let (ok, err, tuned_out) = denoise(&tuned, &input, "tuned.exr");
    assert!(ok, "{err}");
    let load = |p: &std::path::Path| decompdn::io::frame::Frame::load(p).unwrap().0.color().to_vec();
    let (x, y) = (load(&src_out), load(&tuned_out));
    let worst = x.iter().zip(&y).map(|(p, q)| (p - q).abs() / (1.0 + p.abs())).fold(0f32, f32::max);
    assert!(worst < 1e-5, "init_from did not load the source weights: {worst}");
    // A different [model] is refused, naming the key.
    let from = format!("train.init_from=\"{}\"", a.display());
    let mut wide: Vec<&str> = TINY
        .iter()
        .map(|s| if *s == "model.width=4" { "model.width=8" } else { s })
        .collect();
    wide.extend([NORMALISED, from.as_str()]);
    let (ok, _, err) = train_tiny("configs/cpu/kpal-c.toml", &d.join("wide"), &wide, &[]);
    assert!(!ok && err.contains("train.init_from") && err.contains("model.width"), "{err}");
    let nowhere = format!("train.init_from=\"{}\"", d.join("nowhere").display());
    let (ok, _, err) = train_tiny("configs/cpu/kpal-c.toml", &d.join("nowhere-run"), &["train.steps=2", &nowhere], &[]);
    assert!(!ok && err.contains("nowhere") && err.contains("not a run folder"), "{err}");

    // Without depth and normals: the dropout run gets zeros and says so; the source run stops
    // with an error that names the buffer and the way out.
    let (mut f, _) = decompdn::io::frame::Frame::load(&input).unwrap();
    f.buffers.remove(&Buffer::Depth);
    f.buffers.remove(&Buffer::Normal);
    let partial = d.join("no_depth.exr");
    f.save(&partial).unwrap();
    let (ok, err, out) = denoise(&tuned, &partial, "partial.exr");
    assert!(ok, "{err}");
    assert!(err.contains("notice") && err.contains("normal, depth"), "{err}");
    assert!(load(&out).iter().all(|v| v.is_finite()));
    let (ok, err, _) = denoise(a, &partial, "refused.exr");
    assert!(!ok && err.contains("normal") && err.contains("feature_dropout"), "{err}");

    // eval on a split without albedo: the dropout run is scored, the other run is refused.
    let split = split_without("split-no-albedo", &[Buffer::Albedo]);
    let (ok, table, err) = run(&["eval", "--data", split.to_str().unwrap(), "--run", tuned.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(table.contains("KPAL-C") && err.contains("no albedo buffer"), "{table}\n{err}");
    let (ok, _, err) = run(&["eval", "--data", split.to_str().unwrap(), "--run", a.to_str().unwrap()]);
    assert!(!ok && err.contains("albedo") && err.contains("feature_dropout"), "{err}");
}

/// `--ensemble`: a row per size in eval, the run's own inference.ensemble as the default of
/// eval and denoise, and the bad values refused.
#[test]
fn ensembles_give_rows_and_the_runs_setting_is_the_default() {
    let (a, _) = runs();
    let test = tiny_dataset().join("test");
    let d = scratch("ensemble");
    // The same weights, with the config asking for an ensemble of 2.
    let a2 = d.join("kpal-c-ens2");
    copy_dir(a, &a2);
    let cfg = std::fs::read_to_string(a2.join("config.toml")).unwrap();
    std::fs::write(a2.join("config.toml"), format!("{cfg}\n[inference]\nensemble = 2\n")).unwrap();
    let eval_json = |args: &[&str]| {
        let mut all = vec!["eval", "--data", test.to_str().unwrap(), "--format", "json"];
        all.extend_from_slice(args);
        let (ok, json, err) = run(&all);
        assert!(ok, "{err}");
        serde_json::from_str::<serde_json::Value>(&json).unwrap()
    };
    let smape = |v: &serde_json::Value, m: &str| -> f64 {
        let s = v["summary"].as_array().unwrap().iter().find(|s| s["method"] == m);
        s.unwrap_or_else(|| panic!("no row {m}: {v}"))["smape"].as_f64().unwrap()
    };
    let both = eval_json(&["--run", a.to_str().unwrap(), "--ensemble", "1,2"]);
    assert_eq!(both["ensembles"], serde_json::json!([1, 1, 1, 2]));
    let (plain, two) = (smape(&both, "KPAL-C"), smape(&both, "KPAL-C, ensemble of 2"));
    assert!(plain != two, "the ensemble of 2 scores exactly like plain inference ({plain})");
    let own = eval_json(&["--run", a2.to_str().unwrap()]);
    assert_eq!(smape(&own, "KPAL-C, ensemble of 2"), two);
    let plain_json = eval_json(&["--run", a.to_str().unwrap()]);
    assert!(plain_json.get("ensembles").is_none(), "plain inference writes no ensembles");
    let (ok, table, err) = run(&["eval", "--data", test.to_str().unwrap(), "--run", a2.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(table.contains("\"ensemble of N\""), "the footer explains the row name: {table}");
    // denoise: the run's setting is the default, --ensemble overrides it.
    let input = tiny_dataset().join("test/001_objects/spp0004_seed00.exr");
    let denoised = |run_dir: &std::path::Path, name: &str, extra: &[&str]| {
        let out = d.join(name);
        let mut args = vec!["denoise", "--run", run_dir.to_str().unwrap(), "--input", input.to_str().unwrap()];
        args.extend(["--output", out.to_str().unwrap()]);
        args.extend_from_slice(extra);
        let (ok, _, err) = run(&args);
        assert!(ok, "{err}");
        decompdn::io::frame::Frame::load(&out).unwrap().0.color().to_vec()
    };
    let by_config = denoised(&a2, "by-config.exr", &[]);
    assert_eq!(by_config, denoised(a, "by-flag.exr", &["--ensemble", "2"]));
    assert_ne!(by_config, denoised(a, "plain.exr", &[]));
    assert_eq!(denoised(&a2, "off.exr", &["--ensemble", "1"]), denoised(a, "plain2.exr", &[]));
    // Bad values.
    let data = test.to_str().unwrap();
    assert_fails(
        &["eval", "--data", data, "--run", a.to_str().unwrap(), "--ensemble", "3"],
        &["--ensemble 3", "1 (off)"],
    );
    assert_fails(
        &["eval", "--data", data, "--run", a.to_str().unwrap(), "--ensemble", "2,2"],
        &["given twice"],
    );
    let o = d.join("x.exr");
    let (i, o) = (input.to_str().unwrap(), o.to_str().unwrap());
    assert_fails(
        &["denoise", "--method", "oidn", "--input", i, "--output", o, "--ensemble", "2"],
        &["--ensemble", "--method"],
    );
    std::fs::write(a2.join("config.toml"), format!("{cfg}\n[inference]\nensemble = 3\n")).unwrap();
    assert_fails(
        &["eval", "--data", data, "--run", a2.to_str().unwrap()],
        &["inference.ensemble = 3"],
    );
}

/// `model.demodulate_albedo` switched on for a trained run: `train.init_from` accepts it (the
/// weights are the same), and the fine-tuned run (at a learning rate too small to move them)
/// denoises differently from the source run, finitely, and is scored by eval. The same with
/// `model.demodulation_blend`, whose head is new.
#[test]
fn albedo_demodulation_fine_tunes_a_trained_run() {
    use decompdn::io::frame::Frame;
    let (a, _) = runs();
    let d = scratch("demodulation");
    let (tuned, err) = fine_tuned_tiny(&d, "tuned", &["model.demodulate_albedo=true"]);
    assert!(err.contains("starting from the weights of"), "{err}");
    let config = std::fs::read_to_string(tuned.join("config.toml")).unwrap();
    assert!(config.contains("demodulate_albedo = true"), "{config}");
    let input = tiny_dataset().join("test/001_objects/spp0004_seed00.exr");
    let denoise = |model: &std::path::Path, out: &str| {
        let (ok, err, out) = denoise_with(model, &input, d.join(out), &[]);
        assert!(ok, "{err}");
        Frame::load(&out).unwrap().0.color().to_vec()
    };
    let (x, y) = (denoise(a, "src.exr"), denoise(&tuned, "tuned.exr"));
    assert!(y.iter().all(|v| v.is_finite()));
    let worst = x.iter().zip(&y).map(|(p, q)| (p - q).abs() / (1e-2 + p.abs())).fold(0f32, f32::max);
    assert!(worst > 1e-4, "demodulation changed nothing: {worst}");
    let test = tiny_dataset().join("test");
    let (ok, table, err) = run(&["eval", "--data", test.to_str().unwrap(), "--run", tuned.to_str().unwrap()]);
    assert!(ok && table.contains("KPAL-C"), "{table}\n{err}");

    // With the per-pixel blend the new head starts from its init, and a run with one cannot
    // seed a model without it.
    let blend = ["model.demodulate_albedo=true", "model.demodulation_blend=true"];
    let (blended, err) = fine_tuned_tiny(&d, "blended", &blend);
    assert!(err.contains("the new blend head, which starts from its init"), "{err}");
    let z = denoise(&blended, "blended.exr");
    assert!(z.iter().all(|v| v.is_finite()) && z != y, "the blend changed nothing");
    let back = format!("train.init_from=\"{}\"", blended.display());
    let mut sets = TINY.to_vec();
    sets.extend([NORMALISED, back.as_str(), "model.demodulate_albedo=true"]);
    let (ok, _, err) = train_tiny("configs/cpu/kpal-c.toml", &d.join("unblended"), &sets, &[]);
    assert!(!ok && err.contains("model.demodulation_blend;"), "{err}");
}

/// `model.feature_prefilter` added to a trained run: `train.init_from` loads the run's weights
/// and the new prefilter starts near the identity, so the fine-tuned run (at a learning rate
/// too small to move anything) denoises close to the source run but not equal to it; it writes
/// its prefiltered features with `--components` and is scored by eval. A prefiltered run
/// cannot seed a model without a prefilter, and references without albedo are refused.
#[test]
fn a_feature_prefilter_fine_tunes_a_trained_run() {
    use decompdn::io::channels::Buffer;
    use decompdn::io::frame::Frame;
    let (a, _) = runs();
    let d = scratch("prefilter");
    let prefilter = "model.feature_prefilter={ width = 4, kernel_size = 3, kernel_scales = 2 }";
    let (tuned, err) = fine_tuned_tiny(&d, "tuned", &[prefilter]);
    assert!(err.contains("the new feature prefilter, which starts from its init"), "{err}");
    assert!(
        err.contains("prefilter MAE as rendered -> prefiltered: albedo"),
        "the validation line: {err}"
    );
    let input = tiny_dataset().join("test/001_objects/spp0004_seed00.exr");
    let denoise = |model: &std::path::Path, out: &str, extra: &[&str]| {
        let (ok, err, out) = denoise_with(model, &input, d.join(out), extra);
        assert!(ok, "{err}");
        Frame::load(&out).unwrap().0.color().to_vec()
    };
    let parts = d.join("parts");
    std::fs::create_dir_all(&parts).unwrap();
    let (x, y) = (
        denoise(a, "src.exr", &[]),
        denoise(&tuned, "tuned.exr", &["--components", parts.to_str().unwrap()]),
    );
    let rel: Vec<f32> = x.iter().zip(&y).map(|(p, q)| (p - q).abs() / (1e-2 + p.abs())).collect();
    let mean = rel.iter().sum::<f32>() / rel.len() as f32;
    assert!(mean > 0.0, "the prefilter changed nothing");
    assert!(
        mean < 2e-2,
        "a new prefilter should start near the identity: mean relative change {mean}"
    );
    let (features, _) = Frame::load(&parts.join("prefiltered.exr")).unwrap();
    let (noisy, _) = Frame::load(&input).unwrap();
    for b in [Buffer::Albedo, Buffer::Normal] {
        let (p, n) = (features.get(b).unwrap(), noisy.get(b).unwrap());
        assert_eq!(p.len(), n.len(), "{}", b.name());
        assert!(p.iter().all(|v| v.is_finite()) && p != n, "{}", b.name());
    }
    let test = tiny_dataset().join("test");
    let (ok, table, err) = run(&["eval", "--data", test.to_str().unwrap(), "--run", tuned.to_str().unwrap()]);
    assert!(ok && table.contains("KPAL-C"), "{table}\n{err}");

    // The other way round is refused, naming the key.
    let back = format!("train.init_from=\"{}\"", tuned.display());
    let mut sets = TINY.to_vec();
    sets.extend([NORMALISED, back.as_str()]);
    let (ok, _, err) = train_tiny("configs/cpu/kpal-c.toml", &d.join("back"), &sets, &[]);
    assert!(
        !ok && err.contains("differs from this config's in model.feature_prefilter;"),
        "{err}"
    );

    // Training towards references without albedo is refused, naming the file and the key.
    let sets: Vec<&str> = TINY.iter().copied().chain([prefilter]).collect();
    let (reference, err) = train_without_in_a_reference(&d, Buffer::Albedo, &sets);
    assert!(
        err.contains(&reference) && err.contains("model.feature_prefilter") && err.contains("albedo"),
        "{err}"
    );
}

/// Train the tiny KPAL-C with `sets` on a copy of the tiny dataset (in `dir`) whose first
/// training reference lacks `buffer`, which must fail: (that reference's path, stderr).
fn train_without_in_a_reference(dir: &std::path::Path, buffer: decompdn::io::channels::Buffer, sets: &[&str]) -> (String, String) {
    use decompdn::io::frame::Frame;
    let data = dir.join(format!("refs-without-{}", buffer.name()));
    copy_dir(tiny_dataset(), &data);
    let reference = decompdn::io::dataset::Dataset::open(&data).unwrap().split("train").unwrap().scenes[0]
        .reference
        .clone();
    let (mut f, _) = Frame::load(&reference).unwrap();
    f.buffers.remove(&buffer);
    f.save(&reference).unwrap();
    let (data_arg, out_arg) = (
        data.to_str().unwrap().to_string(),
        dir.join("refused").to_str().unwrap().to_string(),
    );
    let mut args = vec![
        "train",
        "--config",
        "configs/cpu/kpal-c.toml",
        "--data",
        &data_arg,
        "--out",
        &out_arg,
    ];
    for s in sets {
        args.extend(["--set", s]);
    }
    let (ok, _, err) = run(&args);
    assert!(!ok, "{err}");
    (reference.display().to_string(), err)
}

/// `train.specular_albedo_zero` trains a model on the built-in data (whose references carry
/// the specular buffer) and is written to the run's config; references without the specular
/// buffer are refused, naming the file and the key.
#[test]
fn specular_albedo_zero_trains_and_needs_specular_references() {
    use decompdn::io::channels::Buffer;
    let d = scratch("specular-albedo");
    let key = "train.specular_albedo_zero=0.5";
    let mut sets = TINY.to_vec();
    sets.extend([NORMALISED, "model.demodulate_albedo=true", key]);
    let (ok, _, err) = train_tiny("configs/cpu/kpal-c.toml", &d.join("run"), &sets, &[]);
    assert!(ok, "{err}");
    let config = std::fs::read_to_string(d.join("run/config.toml")).unwrap();
    assert!(config.contains("specular_albedo_zero = 0.5"), "{config}");

    let (reference, err) = train_without_in_a_reference(&d, Buffer::Specular, &sets);
    assert!(
        err.contains(&reference) && err.contains("train.specular_albedo_zero") && err.contains("specular"),
        "{err}"
    );
}

/// An albedo of 0 on surface hits (renderers that write no albedo for specular surfaces) is
/// read as white by the input transform (`data::albedo_convention`): the frame denoises exactly
/// as the same frame with albedo 1 written there, with a notice.
#[test]
fn albedo_zero_on_surfaces_denoises_as_white() {
    use decompdn::io::channels::Buffer;
    use decompdn::io::frame::Frame;
    let (a, _) = runs();
    let d = scratch("albedo-convention");
    let input = tiny_dataset().join("test/001_objects/spp0004_seed00.exr");
    let (frame, _) = Frame::load(&input).unwrap();
    let hw = frame.pixels();
    let normal = frame.get(Buffer::Normal).unwrap().to_vec();
    let hit = |i: usize| (0..3).map(|c| normal[c * hw + i].powi(2)).sum::<f32>() > 0.25;
    // Every other hit pixel in the top half of the frame.
    let chosen: Vec<usize> = (0..hw / 2).filter(|&i| hit(i) && i % 2 == 0).collect();
    assert!(chosen.len() > 10 && (hw / 2..hw).any(hit), "the fixture needs surface hits");
    let with_albedo = |v: f32, name: &str| {
        let mut f = frame.clone();
        let albedo = f.buffers.get_mut(&Buffer::Albedo).unwrap();
        for &i in &chosen {
            (0..3).for_each(|c| albedo[c * hw + i] = v);
        }
        let p = d.join(name);
        f.save(&p).unwrap();
        p
    };
    let (zero, white) = (with_albedo(0.0, "zero.exr"), with_albedo(1.0, "white.exr"));
    let (ok, err_zero, out_zero) = denoise_with(a, &zero, d.join("out-zero.exr"), &[]);
    assert!(ok, "{err_zero}");
    let (ok, err_white, out_white) = denoise_with(a, &white, d.join("out-white.exr"), &[]);
    assert!(ok, "{err_white}");
    let notice = format!("albedo 0 on {} surface pixels", chosen.len());
    assert!(err_zero.contains(&notice), "{err_zero}");
    assert!(!err_white.contains("albedo 0 on"), "{err_white}");
    let load = |p: &std::path::Path| Frame::load(p).unwrap().0.color().to_vec();
    assert_eq!(load(&out_zero), load(&out_white));
}
