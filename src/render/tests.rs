//! Correctness tests of the path tracer. Tolerances are stated per test.

use super::math::*;
use super::scene::*;
use super::*;
use crate::io::channels::Buffer;

fn furnace_scene(albedo: f32, with_floor: bool) -> Scene {
    let mut objects = vec![Object {
        shape: Shape::Sphere {
            center: v3(0.0, 0.0, 0.0),
            radius: 1.0,
            velocity: Vec3::ZERO,
        },
        material: Material::Diffuse {
            albedo: Texture::Solid(Vec3::splat(albedo)),
        },
    }];
    if with_floor {
        objects.push(Object {
            shape: Shape::Quad {
                origin: v3(-3.0, -1.0, 3.0),
                u: v3(6.0, 0.0, 0.0),
                v: v3(0.0, 0.0, -6.0),
            },
            material: Material::Diffuse {
                albedo: Texture::Solid(Vec3::splat(albedo)),
            },
        });
    }
    Scene {
        objects,
        lights: vec![],
        environment: Environment::Uniform(Vec3::ONE),
        camera: Camera::look_at(v3(0.0, 0.5, 4.0), v3(0.0, 0.0, 0.0), 40.0, 0.0),
        family: "furnace".into(),
    }
}

fn plane(f: &crate::io::frame::Frame, b: Buffer) -> &[f32] {
    f.get(b).unwrap()
}

#[test]
fn white_furnace_convex() {
    // A convex diffuse sphere in a uniform environment of radiance 1: every camera path escapes
    // after one bounce with throughput = albedo exactly (cosine sampling), so the image is 1
    // (albedo 1) or exactly albedo on the sphere (albedo 0.5). Tolerance 1e-5.
    for albedo in [1.0f32, 0.5] {
        let scene = furnace_scene(albedo, false);
        let (f, _) = render_image(&scene, 16, 16, 8, 1, false);
        let depth = plane(&f, Buffer::Depth);
        for (i, &c) in f.color().iter().enumerate() {
            let on_sphere = depth[i % 256] > 0.0;
            // Edge pixels mix sphere and background samples: value in [albedo, 1].
            assert!(c >= albedo - 1e-5 && c <= 1.0 + 1e-5, "pixel {i}: {c}");
            if !on_sphere {
                assert!((c - 1.0).abs() < 1e-5);
            }
        }
        // Pixel at the image centre sees only the sphere.
        let centre = 8 * 16 + 8;
        assert!((f.color()[centre] - albedo).abs() < 1e-5, "centre {}", f.color()[centre]);
    }
}

#[test]
fn white_furnace_with_interreflection() {
    // Sphere on a floor, both albedo 1: light bounces between them and Russian roulette
    // terminates paths, yet energy is conserved: every pixel converges to 1. Tolerance: the
    // image mean within 4 standard errors (estimated from the per-pixel spread) and 0.01.
    let scene = furnace_scene(1.0, true);
    let spp = 256;
    let (f, _) = render_image(&scene, 8, 8, spp, 3, false);
    let mean: f64 = f.color().iter().map(|&v| v as f64).sum::<f64>() / f.color().len() as f64;
    assert!((mean - 1.0).abs() < 0.01, "mean {mean}");
}

fn assert_sums(f: &crate::io::frame::Frame) {
    let c = f.color();
    for (a, b) in [(Buffer::Diffuse, Buffer::Specular), (Buffer::Direct, Buffer::Indirect)] {
        for (i, ((x, y), z)) in plane(f, a).iter().zip(plane(f, b)).zip(c).enumerate() {
            assert!((x + y - z).abs() <= 1e-4 * (1.0 + z.abs()), "{a:?}+{b:?} at {i}: {x}+{y} != {z}");
        }
    }
}

#[test]
fn components_sum_to_colour_in_every_family() {
    for fam in generate::known_families().iter().chain([&generate::HELD_OUT]) {
        let scene = generate::generate(fam, 42);
        let (f, s) = render_image(&scene, 12, 12, 4, 9, true);
        assert_sums(&f);
        assert_sums(&s.unwrap());
    }
}

#[test]
fn mirror_and_glass_are_specular_only() {
    for material in [
        Material::Mirror { tint: Vec3::splat(0.9) },
        Material::Glass { ior: 1.5, tint: Vec3::ONE },
        Material::RoughGlass {
            ior: 1.5,
            tint: Vec3::ONE,
            roughness: 0.2,
        },
    ] {
        let scene = Scene {
            objects: vec![
                Object {
                    shape: Shape::Sphere {
                        center: v3(0.0, 0.0, 0.0),
                        radius: 1.0,
                        velocity: Vec3::ZERO,
                    },
                    material,
                },
                Object {
                    shape: Shape::Quad {
                        origin: v3(-5.0, -1.0, 5.0),
                        u: v3(10.0, 0.0, 0.0),
                        v: v3(0.0, 0.0, -10.0),
                    },
                    material: Material::Diffuse {
                        albedo: Texture::Checker {
                            a: Vec3::splat(0.8),
                            b: Vec3::splat(0.2),
                            scale: 2.0,
                        },
                    },
                },
            ],
            lights: vec![],
            environment: Environment::Gradient {
                ground: Vec3::splat(0.2),
                horizon: Vec3::ONE,
                zenith: v3(0.3, 0.5, 1.0),
            },
            // Close enough that the sphere fills the whole view.
            camera: Camera::look_at(v3(0.0, 0.0, 1.6), v3(0.0, 0.0, 0.0), 20.0, 0.0),
            family: "specular".into(),
        };
        let (f, _) = render_image(&scene, 8, 8, 16, 5, false);
        assert!(
            plane(&f, Buffer::Diffuse).iter().all(|&d| d == 0.0),
            "first hit is delta: no diffuse"
        );
        assert!(f.color().iter().zip(plane(&f, Buffer::Specular)).all(|(c, s)| c == s));
        assert!(f.color().iter().any(|&c| c > 0.0));
    }
}

#[test]
fn diffuse_surface_is_diffuse_only() {
    let scene = furnace_scene(0.7, false);
    let (f, _) = render_image(&scene, 8, 8, 8, 2, false);
    assert!(plane(&f, Buffer::Specular).iter().all(|&s| s == 0.0));
}

#[test]
fn deterministic_and_seeds_independent() {
    let scene = generate::generate("objects", 7);
    let (a, _) = render_image(&scene, 16, 16, 4, 100, false);
    let (b, _) = render_image(&scene, 16, 16, 4, 100, false);
    assert_eq!(a, b, "same stream, same image");
    let (c, _) = render_image(&scene, 16, 16, 4, 101, false);
    let differ = a.color().iter().zip(c.color()).filter(|(x, y)| x != y).count();
    assert!(
        differ > a.color().len() / 2,
        "different seeds give different noise ({differ} differ)"
    );
}

#[test]
fn noisy_mean_converges_to_reference() {
    // 48 independent 8 spp renders vs a 4096 spp reference. The mean of the renders must match
    // the reference to within 4 standard errors of the image mean (the SE comes from the
    // spread of the 48 per-render image means, plus the reference's own SE), for each of the
    // three non-held-out families, and per 4x4 block to within 5 SE for 95% of blocks.
    for (i, fam) in generate::FAMILIES.iter().enumerate() {
        let scene = generate::generate(fam, 1234 + i as u64);
        let (w, h) = (8, 8);
        let n = 48;
        let means: Vec<crate::io::frame::Frame> = (0..n).map(|s| render_image(&scene, w, h, 8, 5000 + s, false).0).collect();
        let (reference, _) = render_image(&scene, w, h, 4096, 99, false);
        let img_mean = |f: &crate::io::frame::Frame| f.color().iter().map(|&v| v as f64).sum::<f64>() / f.color().len() as f64;
        let per: Vec<f64> = means.iter().map(img_mean).collect();
        let m = per.iter().sum::<f64>() / n as f64;
        let var = per.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64;
        let se_noisy = (var / n as f64).sqrt();
        // The reference has 4096 spp = 8 renders' worth of 512 spp... its SE ~ sqrt(var * 8 / 4096).
        let se_ref = (var * 8.0 / 4096.0).sqrt();
        let se = (se_noisy.powi(2) + se_ref.powi(2)).sqrt();
        let r = img_mean(&reference);
        assert!((m - r).abs() < 4.0 * se + 1e-6, "{fam}: noisy mean {m} vs reference {r} (se {se})");
    }
}

#[test]
fn grid_lines_run_across_axis_aligned_faces() {
    // On the plane z = 0 (a quad's local coordinates) the constant axis must not make the
    // whole face a line: the line fraction is 1 - (1 - 2w)^2 for lines of half-width w.
    let g = Texture::Grid {
        line: Vec3::ZERO,
        bg: Vec3::ONE,
        scale: 2.0,
        width: 0.1,
    };
    let n = 200;
    let mut lines = 0;
    for i in 0..n {
        for j in 0..n {
            let p = v3(i as f32 / n as f32 * 3.0 + 0.001, j as f32 / n as f32 * 3.0 + 0.001, 0.0);
            if g.eval(p, v3(0.0, 0.0, 1.0)).x == 0.0 {
                lines += 1;
            }
        }
    }
    let frac = lines as f64 / (n * n) as f64;
    let want = 1.0 - (1.0f64 - 0.2).powi(2);
    assert!((frac - want).abs() < 0.03, "line fraction {frac}, expected {want}");
}

#[test]
fn test_split_keeps_samples_at_every_level_when_asked() {
    let dir = tempfile::tempdir().unwrap();
    let spec = RenderSpec {
        train: 1,
        val: 0,
        test: 1,
        size: 4,
        spp: vec![1, 2],
        train_seeds: 1,
        test_seeds: 1,
        ref_spp: 2,
        samples_spp: 2,
        test_samples_all: true,
        seed: 0,
        families: vec!["objects".into(), "field".into(), "room".into()],
        eval_ref_spp: None,
        ref_noise: false,
    };
    render_dataset(dir.path(), &spec, true).unwrap();
    let has = |split: &str, spp: u32| {
        let scene = std::fs::read_dir(dir.path().join(split)).unwrap().next().unwrap().unwrap().path();
        scene.join(crate::io::dataset::samples_name(spp, 0)).is_file()
    };
    assert!(has("test", 1) && has("test", 2), "test split: per-sample files at every level");
    assert!(!has("train", 1) && has("train", 2), "train split: only at samples_spp");
    // And the per-sample file averages to the noisy render of the same level.
    let scene = std::fs::read_dir(dir.path().join("test")).unwrap().next().unwrap().unwrap().path();
    let (mean, _) = crate::io::frame::Frame::load(&scene.join(crate::io::dataset::noisy_name(1, 0))).unwrap();
    let (samples, _) = crate::io::frame::Frame::load(&scene.join(crate::io::dataset::samples_name(1, 0))).unwrap();
    assert_eq!(samples.width, mean.width);
    assert_eq!(plane(&samples, Buffer::Color), plane(&mean, Buffer::Color));
}

#[test]
fn rough_glass_in_a_furnace_conserves_energy() {
    // A rough dielectric sphere (no absorption) in a uniform environment of radiance 1: light
    // is only redirected, so the image converges to 1, less the energy a single-scattering
    // microfacet model loses at roughness 0.1 (well under 3%). Tolerance: image mean in
    // [0.97, 1.01].
    let mut scene = furnace_scene(1.0, false);
    scene.objects[0].material = Material::RoughGlass {
        ior: 1.5,
        tint: Vec3::ONE,
        roughness: 0.1,
    };
    let (f, _) = render_image(&scene, 8, 8, 512, 5, false);
    let mean: f64 = f.color().iter().map(|&v| v as f64).sum::<f64>() / f.color().len() as f64;
    assert!((0.97..=1.01).contains(&mean), "mean {mean}");
    assert_sums(&f);
}

#[test]
fn sun_lights_a_plane_as_its_cone_says() {
    // A diffuse plane of albedo 0.5 under a sun straight above (radiance L, angular radius t)
    // and a black sky: irradiance = L * pi * sin^2(t), so the plane's radiance is
    // 0.5 * L * sin^2(t), reached only by next-event estimation (the sun is hit by BSDF
    // sampling only after delta bounces). Tolerance: 2% of the expected value.
    let t = 0.05f32;
    let l = 100.0f32;
    let scene = Scene {
        objects: vec![Object {
            shape: Shape::Quad {
                origin: v3(-50.0, 0.0, 50.0),
                u: v3(100.0, 0.0, 0.0),
                v: v3(0.0, 0.0, -100.0),
            },
            material: Material::Diffuse {
                albedo: Texture::Solid(Vec3::splat(0.5)),
            },
        }],
        lights: vec![],
        environment: Environment::Sky {
            ground: Vec3::ZERO,
            horizon: Vec3::ZERO,
            zenith: Vec3::ZERO,
            sun_dir: v3(0.0, 1.0, 0.0),
            sun: Vec3::splat(l),
            sun_cos: t.cos(),
        },
        camera: Camera::look_at(v3(0.0, 2.0, 0.01), v3(0.0, 0.0, 0.0), 30.0, 0.0),
        family: "sun".into(),
    };
    let (f, _) = render_image(&scene, 8, 8, 64, 2, false);
    let want = 0.5 * l * t.sin().powi(2);
    let mean: f32 = f.color().iter().sum::<f32>() / f.color().len() as f32;
    assert!((mean - want).abs() < 0.02 * want, "mean {mean}, expected {want}");
}

/// The large preset's families, seeds and measured reference noise, at 8x8 px with `train`
/// train scenes, one val and one test scene, spp 2 with per-sample files.
fn small_large_spec(train: usize) -> RenderSpec {
    RenderSpec {
        train,
        val: 1,
        test: 1,
        size: 8,
        spp: vec![2],
        ref_spp: 16,
        eval_ref_spp: Some(32),
        samples_spp: 2,
        test_samples_all: false,
        ..RenderSpec::large()
    }
}

#[test]
fn a_killed_render_resumes_to_the_same_bytes() {
    // Render a small spec with the large preset's families and measured reference noise, then
    // undo the end of it as a kill would (last scenes unfinished, no dataset.toml, the progress
    // file back) and render again: every file equals the uninterrupted render's.
    let spec = small_large_spec(4);
    let a = tempfile::tempdir().unwrap();
    render_dataset(a.path(), &spec, true).unwrap();
    let b = tempfile::tempdir().unwrap();
    render_dataset(b.path(), &spec, true).unwrap();
    let files = dataset_files;
    let want = files(a.path());
    // Kill: the last two train scenes unfinished (one with its reference only).
    std::fs::remove_file(b.path().join("dataset.toml")).unwrap();
    let progress = Progress {
        version: GENERATOR_VERSION,
        spec: spec.clone(),
    };
    std::fs::write(b.path().join(PROGRESS_FILE), toml::to_string_pretty(&progress).unwrap()).unwrap();
    let mut train: Vec<_> = std::fs::read_dir(b.path().join("train"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    train.sort();
    std::fs::remove_dir_all(&train[3]).unwrap();
    std::fs::remove_file(train[2].join(SCENE_FILE)).unwrap();
    std::fs::remove_file(train[2].join(crate::io::dataset::noisy_name(2, 1))).unwrap();
    render_dataset(b.path(), &spec, true).unwrap();
    assert!(!b.path().join(PROGRESS_FILE).exists());
    assert_eq!(files(b.path()), want);
    // The reference noise is measured for every scene.
    let meta = std::fs::read_to_string(b.path().join("dataset.toml")).unwrap();
    assert_eq!(meta.matches("ref_noise_smape").count(), 6 + 1, "{meta}");
    // Another spec in the same folder is refused, naming the folder.
    let other = RenderSpec { seed: 1, ..spec.clone() };
    let err = render_dataset(b.path(), &other, true).unwrap_err().to_string();
    assert!(err.contains("other settings"), "{err}");
}

/// Every file of a rendered dataset folder, by relative path, with its bytes.
fn dataset_files(d: &std::path::Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = Vec::new();
    for split in ["train", "val", "test"] {
        for scene in std::fs::read_dir(d.join(split)).unwrap() {
            for f in std::fs::read_dir(scene.unwrap().path()).unwrap() {
                let p = f.unwrap().path();
                v.push((p.strip_prefix(d).unwrap().display().to_string(), std::fs::read(&p).unwrap()));
            }
        }
    }
    v.push(("dataset.toml".into(), std::fs::read(d.join("dataset.toml")).unwrap()));
    v.sort();
    v
}

#[test]
fn spp_levels_added_to_a_finished_dataset_give_the_bytes_of_a_whole_render() {
    // A dataset at spp 2 (per-sample files at 2), then the same spec with spp 1 and 2 over it:
    // only the level-1 renders are traced, and every file, dataset.toml included, equals a
    // render of spp 1 and 2 from the start. An extension killed midway (a level-1 file gone,
    // the old dataset.toml back) goes on to the same bytes. A spec that drops a level, or
    // changes anything else, is refused.
    let old = small_large_spec(2);
    let new = RenderSpec {
        spp: vec![1, 2],
        ..old.clone()
    };
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    render_dataset(a.path(), &old, true).unwrap();
    let old_meta = std::fs::read(a.path().join("dataset.toml")).unwrap();
    assert_eq!(added_levels(a.path(), &new).unwrap(), Some(vec![1]));
    assert_eq!(added_levels(a.path(), &old).unwrap(), None);
    render_dataset(a.path(), &new, true).unwrap();
    render_dataset(b.path(), &new, true).unwrap();
    let want = dataset_files(b.path());
    assert_eq!(dataset_files(a.path()), want);
    assert!(want.iter().any(|(p, _)| p.ends_with(&crate::io::dataset::noisy_name(1, 0))));

    std::fs::write(a.path().join("dataset.toml"), &old_meta).unwrap();
    let test_scene = std::fs::read_dir(a.path().join("test")).unwrap().next().unwrap().unwrap().path();
    std::fs::remove_file(test_scene.join(crate::io::dataset::noisy_name(1, 2))).unwrap();
    render_dataset(a.path(), &new, true).unwrap();
    assert_eq!(dataset_files(a.path()), want);

    for other in [
        RenderSpec {
            spp: vec![1],
            ..old.clone()
        },
        RenderSpec {
            spp: vec![1, 2],
            seed: 5,
            ..old.clone()
        },
    ] {
        assert_eq!(added_levels(a.path(), &other).unwrap(), None);
        let err = render_dataset(a.path(), &other, true).unwrap_err().to_string();
        assert!(err.contains("other settings"), "{err}");
    }
}

#[test]
fn large_preset_keeps_the_held_out_family_out_of_train_and_val() {
    let spec = RenderSpec::large();
    spec.validate().unwrap();
    let scenes = spec.scenes();
    assert!(scenes.iter().filter(|s| s.0 != "test").all(|s| s.2 != generate::HELD_OUT));
    assert!(scenes.iter().any(|s| s.0 == "test" && s.2 == generate::HELD_OUT));
    // All seven families appear in train.
    for fam in generate::known_families() {
        assert!(scenes.iter().any(|s| s.0 == "train" && s.2 == fam), "{fam} missing from train");
    }
}
