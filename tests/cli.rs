//! CLI tests: inspect and config on real files, and every bad input of the foundation issue
//! gives a clear error (non-zero exit, no panic, names the file and the fix).

mod common;
use common::*;
use std::path::Path;

/// Write a multi-part EXR the way other programs do (parts named `albedo`, `normal`, `depth`
/// with channels R,G,B / X,Y,Z / Z), with the exr crate directly, not through decompdn.
fn write_foreign_exr(path: &Path, w: usize, h: usize) {
    use exr::prelude::*;
    let ch = |name: &str, f: &dyn Fn(usize) -> f32| AnyChannel::new(name, FlatSamples::F32((0..w * h).map(f).collect()));
    let layer = |name: Option<&str>, chans: SmallVec<[AnyChannel<FlatSamples>; 4]>| {
        let attrs = match name {
            Some(n) => LayerAttributes::named(n),
            None => LayerAttributes::default(),
        };
        Layer::new((w, h), attrs, Encoding::FAST_LOSSLESS, AnyChannels::sort(chans))
    };
    let layers = vec![
        layer(
            Some("beauty"),
            SmallVec::from_vec(vec![
                ch("R", &|i| i as f32 / 10.0),
                ch("G", &|_| 0.5),
                ch("B", &|i| if i == 3 { f32::NAN } else { 1.0 }),
            ]),
        ),
        layer(
            Some("albedo"),
            SmallVec::from_vec(vec![ch("R", &|_| 0.2), ch("G", &|_| 0.3), ch("B", &|_| 1.5)]),
        ),
        layer(
            Some("normal"),
            SmallVec::from_vec(vec![ch("X", &|_| 0.0), ch("Y", &|_| 1.0), ch("Z", &|_| -0.5)]),
        ),
        layer(Some("depth"), SmallVec::from_vec(vec![ch("Z", &|i| 2.0 + i as f32)])),
    ];
    Image::from_layers(ImageAttributes::new(IntegerBounds::from_dimensions((w, h))), layers)
        .write()
        .to_file(path)
        .unwrap();
}

#[test]
fn inspect_foreign_multilayer_exr() {
    let d = scratch("foreign");
    let f = d.join("foreign.exr");
    write_foreign_exr(&f, 5, 3);
    let (ok, out, err) = run(&["inspect", f.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(out.contains("5x3"), "{out}");
    assert!(
        out.contains("albedo.R") && out.contains("normal.X") && out.contains("depth.Z"),
        "{out}"
    );
    // One NaN in beauty.B is counted.
    let line = out.lines().find(|l| l.starts_with("beauty.B")).unwrap();
    assert!(line.split_whitespace().nth(4) == Some("1"), "{line}");
    // decompdn's loader accepts beauty.* as colour, clamps albedo and sanitises the NaN.
    let (frame, report) = decompdn::io::frame::Frame::load(&f).unwrap();
    assert_eq!(report.non_finite, 1);
    assert_eq!(report.albedo_clamped, 15);
    assert!(frame.get(decompdn::io::channels::Buffer::Depth).is_some());
}

#[test]
fn oidn_style_file_set() {
    use decompdn::io::channels::Buffer;
    use decompdn::io::exr::write_exr;
    let d = scratch("oidn");
    let (w, h) = (4, 4);
    let v = |x: f32| vec![x; w * h];
    let (r, g, b) = (v(1.0), v(2.0), v(3.0));
    write_exr(
        &d.join("view.hdr.exr"),
        w,
        h,
        &[("R".into(), &r), ("G".into(), &g), ("B".into(), &b)],
    )
    .unwrap();
    let (ar, ag, ab) = (v(0.5), v(0.5), v(0.5));
    write_exr(
        &d.join("view.alb.exr"),
        w,
        h,
        &[("R".into(), &ar), ("G".into(), &ag), ("B".into(), &ab)],
    )
    .unwrap();
    // A [0,1]-encoded normal map (n * 0.5 + 0.5 of (0, 1, 0)): detected and decoded.
    let (nx, ny, nz) = (v(0.5), v(1.0), v(0.5));
    write_exr(
        &d.join("view.nrm.exr"),
        w,
        h,
        &[("R".into(), &nx), ("G".into(), &ny), ("B".into(), &nz)],
    )
    .unwrap();
    for f in ["view.hdr.exr", "view.alb.exr", "view.nrm.exr"] {
        let (ok, out, err) = run(&["inspect", d.join(f).to_str().unwrap()]);
        assert!(ok && out.contains("4x4"), "{err}");
    }
    let (frame, report) = decompdn::io::frame::Frame::load_separate(&d.join("view.hdr.exr"), None, None, None).unwrap();
    assert!(report.normal_decoded);
    assert_eq!(frame.get(Buffer::Albedo).unwrap()[0], 0.5);
    let n = frame.get(Buffer::Normal).unwrap();
    assert!((n[0] - 0.0).abs() < 1e-6 && (n[16] - 1.0).abs() < 1e-6);
}

#[test]
fn inspect_dataset_folder() {
    let data = tiny_dataset();
    let (ok, out, err) = run(&["inspect", data.to_str().unwrap()]);
    assert!(ok, "{err}");
    for s in [
        "split train: 3 scenes",
        "split val: 1 scenes",
        "split test: 2 scenes",
        "spp levels [2, 4, 8]",
        "seeds [0, 1]",
        "diffuse, specular, direct, indirect",
    ] {
        assert!(out.contains(s), "missing {s:?} in {out}");
    }
}

#[test]
fn render_is_byte_identical() {
    let d = scratch("determinism");
    let args = |o: &str| {
        vec![
            "render".to_string(),
            "--out".into(),
            d.join(o).to_str().unwrap().into(),
            "--preset".into(),
            "tiny".into(),
            "--train".into(),
            "1".into(),
            "--val".into(),
            "0".into(),
            "--test".into(),
            "1".into(),
        ]
    };
    for o in ["a", "b"] {
        let a = args(o);
        let (ok, _, err) = run(&a.iter().map(String::as_str).collect::<Vec<_>>());
        assert!(ok, "{err}");
    }
    let mut n = 0;
    for e in walk(&d.join("a")) {
        let rel = e.strip_prefix(d.join("a")).unwrap();
        assert_eq!(
            std::fs::read(&e).unwrap(),
            std::fs::read(d.join("b").join(rel)).unwrap(),
            "{}",
            rel.display()
        );
        n += 1;
    }
    assert!(n > 10);
}

fn walk(p: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(p).unwrap() {
        let e = e.unwrap().path();
        if e.is_dir() {
            out.extend(walk(&e))
        } else {
            out.push(e)
        }
    }
    out
}

#[test]
fn config_prints_resolved_and_applies_set() {
    let (ok, out, err) = run(&["config", "--config", "configs/cpu/ours-c4.toml", "--set", "train.steps=2"]);
    assert!(ok, "{err}");
    assert!(
        out.contains("steps = 2") && out.contains("method = \"ours\"") && out.contains("Ours-C4"),
        "{out}"
    );
}

#[test]
fn bad_config_inputs() {
    let d = scratch("badcfg");
    let unknown = d.join("unknown.toml");
    std::fs::write(&unknown, "[model]\nmethod = \"ours\"\ncomponentz = 4\n").unwrap();
    assert_fails(
        &["config", "--config", unknown.to_str().unwrap()],
        &["unknown.toml", "componentz", "components"],
    );
    let wrong = d.join("wrong.toml");
    std::fs::write(&wrong, "[train]\nsteps = \"many\"\n").unwrap();
    assert_fails(&["config", "--config", wrong.to_str().unwrap()], &["wrong.toml", "steps"]);
    assert_fails(
        &["config", "--config", "configs/cpu/ours-c4.toml", "--set", "train.stepz=3"],
        &["stepz"],
    );
    assert_fails(
        &["config", "--config", "configs/cpu/ours-c4.toml", "--set", "model.method=\"unet\""],
        &["kpal", "ours"],
    );
    assert_fails(&["config", "--config", d.join("missing.toml").to_str().unwrap()], &["missing.toml"]);
}

#[test]
fn bad_exr_inputs() {
    let d = scratch("badexr");
    let not_exr = d.join("notes.exr");
    std::fs::write(&not_exr, b"this is not an image").unwrap();
    assert_fails(&["inspect", not_exr.to_str().unwrap()], &["notes.exr", "not a readable OpenEXR"]);
    // Truncated: the first half of a real file.
    let real = tiny_dataset().join("train/000_objects/ref.exr");
    let bytes = std::fs::read(&real).unwrap();
    let trunc = d.join("truncated.exr");
    std::fs::write(&trunc, &bytes[..bytes.len() / 2]).unwrap();
    assert_fails(&["inspect", trunc.to_str().unwrap()], &["truncated.exr"]);
    assert_fails(
        &["inspect", d.join("absent.exr").to_str().unwrap()],
        &["absent.exr", "no such file"],
    );
    // Missing channel: a file with only albedo; the message lists what is there.
    let only = d.join("only_albedo.exr");
    let a = vec![0.5f32; 4];
    decompdn::io::exr::write_exr(
        &only,
        2,
        2,
        &[("albedo.R".into(), &a), ("albedo.G".into(), &a), ("albedo.B".into(), &a)],
    )
    .unwrap();
    let e = format!("{:#}", decompdn::io::frame::Frame::load(&only).unwrap_err());
    assert!(
        e.contains("only_albedo.exr") && e.contains("R,G,B") && e.contains("albedo.R"),
        "{e}"
    );
}

#[test]
fn bad_dataset_inputs() {
    let d = scratch("badds");
    assert_fails(&["inspect", d.join("nowhere").to_str().unwrap()], &["nowhere"]);
    // An empty split.
    std::fs::create_dir_all(d.join("empty/train")).unwrap();
    assert_fails(&["inspect", d.join("empty").to_str().unwrap()], &["train", "empty"]);
    // Training on a dataset folder that does not exist.
    assert_fails(
        &[
            "train",
            "--config",
            "configs/cpu/kpal-c.toml",
            "--data",
            d.join("nowhere").to_str().unwrap(),
            "--out",
            d.join("run").to_str().unwrap(),
        ],
        &["nowhere", "does not exist"],
    );
}

#[test]
fn size_mismatch_between_render_and_reference() {
    let d = scratch("mismatch");
    let data = d.join("data");
    copy_dir(tiny_dataset(), &data);
    // Replace one reference by a smaller image.
    let scene = data.join("train/000_objects");
    let (f, _) = decompdn::io::frame::Frame::load(&scene.join("ref.exr")).unwrap();
    f.crop(0, 0, 8, 8).save(&scene.join("ref.exr")).unwrap();
    assert_fails(
        &[
            "train",
            "--config",
            "configs/cpu/kpal-c.toml",
            "--data",
            data.to_str().unwrap(),
            "--out",
            d.join("run").to_str().unwrap(),
            "--set",
            "train.steps=1",
            "--set",
            "train.patch_size=8",
            "--set",
            "data.spp=[2]",
            "--set",
            "data.val_spp=2",
        ],
        &["ref.exr", "8x8", "16x16"],
    );
}

#[test]
fn missing_backend_feature_is_named() {
    // The default build has only the CPU backend: asking for another names the cargo feature.
    for (b, feature) in [
        ("wgpu", "--features wgpu"),
        ("ndarray", "--features ndarray"),
        ("tch", "--features tch"),
        ("cuda", "--features cuda"),
    ] {
        assert_fails(
            &[
                "train",
                "--config",
                "configs/cpu/kpal-c.toml",
                "--data",
                tiny_dataset().to_str().unwrap(),
                "--out",
                scratch("backend").join(b).to_str().unwrap(),
                "--backend",
                b,
            ],
            &[feature],
        );
    }
}
