//! The large preset's scene families (`render --preset large`), added to the classic three of
//! `generate.rs` for the content those lack:
//! - `glass`: smooth and rough dielectrics under a sun, so caustics fall on the floor;
//! - `metals`: smooth to rough conductors of several tints (gold, copper, silver, chrome,
//!   anodised colours) with tiny, very bright lights in view: highlights and fireflies;
//! - `interior`: a room lit by the sun through a window: strongly indirect light;
//! - `outdoor`: open ground under a sky with a sun, fine textures and a fence of thin bars
//!   (high-frequency geometry), often with depth of field or motion blur.
//!
//! Like the classic families these never put a fine grid on a background wall together with
//! moving balls: that combination is the held-out `motion-grid` family of the test split.

use super::generate::{camera, color, finish, floor, quad_light, random_shape, sky, sphere_light, texture};
use super::math::*;
use super::scene::*;

pub const RICH: [&str; 4] = ["glass", "metals", "interior", "outdoor"];

/// Sun azimuths all round but straight behind the camera.
const ANY: (f32, f32) = (-2.6, 2.6);

/// Real conductor tints (F0, linear RGB) and a few anodised colours.
const METAL_TINTS: [[f32; 3]; 8] = [
    [1.00, 0.78, 0.34], // gold
    [0.95, 0.64, 0.54], // copper
    [0.97, 0.96, 0.91], // silver
    [0.91, 0.92, 0.92], // aluminium
    [0.55, 0.56, 0.55], // chrome / iron
    [0.98, 0.82, 0.76], // brass-like
    [0.35, 0.55, 0.90], // anodised blue
    [0.85, 0.30, 0.35], // anodised red
];

/// A sky gradient with a sun of angular radius 1.5-3 degrees (large enough that caustics and
/// sunlit glossy paths converge in the references), elevation 15-65 degrees.
/// `azimuth` is the range of the sun's azimuth (0 = towards +z, the usual camera side).
pub(super) fn sun_sky(rng: &mut Rng, sky_scale: f32, sun_power: f32, azimuth: (f32, f32)) -> Environment {
    let k = rng.range(0.2, 0.8) * sky_scale;
    let elevation = rng.range(0.26, 1.13);
    let azimuth = rng.range(azimuth.0, azimuth.1);
    let sun_dir = v3(elevation.cos() * azimuth.sin(), elevation.sin(), elevation.cos() * azimuth.cos()).normalize();
    let radius = rng.range(0.026, 0.052);
    let sun_cos = radius.cos();
    let solid_angle = 2.0 * std::f32::consts::PI * (1.0 - sun_cos);
    // Irradiance of 1.5-4 (x sun_power) on a surface facing the sun; warmer near the horizon.
    let warm = Vec3::ONE.lerp(v3(1.0, 0.75, 0.5), (1.0 - elevation / 1.2).clamp(0.0, 1.0));
    let sun = warm * (rng.range(1.5, 4.0) * sun_power / solid_angle);
    Environment::Sky {
        ground: v3(0.2, 0.18, 0.15) * k,
        horizon: v3(0.9, 0.85, 0.8) * k,
        zenith: v3(0.3, 0.45, 0.9) * k,
        sun_dir,
        sun,
        sun_cos,
    }
}

/// A texture as `texture` gives, but half the time 3-5x finer (fine detail for the networks).
fn fine_texture(rng: &mut Rng, allow_grid: bool) -> Texture {
    let t = texture(rng, allow_grid);
    let f = if rng.chance(0.5) { rng.range(3.0, 5.0) } else { 1.0 };
    match t {
        Texture::Checker { a, b, scale } => Texture::Checker { a, b, scale: scale * f },
        Texture::Stripes { a, b, scale } => Texture::Stripes { a, b, scale: scale * f },
        Texture::Noise { a, b, scale } => Texture::Noise { a, b, scale: scale * f },
        other => other,
    }
}

fn metal(rng: &mut Rng) -> Material {
    let t = METAL_TINTS[rng.below(METAL_TINTS.len())];
    Material::Metal {
        tint: v3(t[0], t[1], t[2]),
        roughness: [0.02, 0.06, 0.12, 0.2, 0.3, 0.45, 0.6][rng.below(7)],
    }
}

fn glass(rng: &mut Rng) -> Material {
    let tint = Vec3::ONE.lerp(color(rng), rng.range(0.0, 0.35));
    let ior = rng.range(1.33, 1.8);
    if rng.chance(0.5) {
        Material::Glass { ior, tint }
    } else {
        Material::RoughGlass {
            ior,
            tint,
            roughness: [0.05, 0.1, 0.2, 0.35][rng.below(4)],
        }
    }
}

/// Any material of the large preset, with `glass_share` and `metal_share` of the picks.
fn rich_material(rng: &mut Rng, glass_share: f32, metal_share: f32) -> Material {
    let u = rng.f32();
    if u < glass_share {
        glass(rng)
    } else if u < glass_share + metal_share {
        metal(rng)
    } else {
        match rng.below(5) {
            0 | 1 => Material::Diffuse {
                albedo: fine_texture(rng, true),
            },
            2 | 3 => Material::Plastic {
                albedo: fine_texture(rng, true),
                roughness: [0.03, 0.1, 0.2, 0.4][rng.below(4)],
            },
            _ => Material::Mirror {
                tint: Vec3::splat(rng.range(0.75, 0.97)),
            },
        }
    }
}

fn object(at: Vec3, size: f32, moving: f32, material: Material, rng: &mut Rng) -> Object {
    let shape = random_shape(at, size, moving, [(0.5, 1.0), (0.5, 1.5), (0.5, 1.0)], rng);
    Object { shape, material }
}

fn quad(origin: Vec3, u: Vec3, v: Vec3, material: Material) -> Object {
    Object {
        shape: Shape::Quad { origin, u, v },
        material,
    }
}

/// A row of thin bars (a fence or grille): high-frequency geometry.
fn fence(rng: &mut Rng, objects: &mut Vec<Object>) {
    let n = 10 + rng.below(14);
    let z = rng.range(-1.8, -0.6);
    let (x0, x1) = (-2.5f32, 2.5f32);
    let thick = rng.range(0.015, 0.04);
    let height = rng.range(0.6, 1.4);
    let mat = if rng.chance(0.5) {
        metal(rng)
    } else {
        Material::Diffuse {
            albedo: Texture::Solid(color(rng)),
        }
    };
    for i in 0..n {
        let x = x0 + (x1 - x0) * i as f32 / (n - 1) as f32;
        objects.push(Object {
            shape: Shape::Cuboid {
                min: v3(x - thick, 0.0, z - thick),
                max: v3(x + thick, height, z + thick),
                velocity: Vec3::ZERO,
            },
            material: mat.clone(),
        });
    }
    // A top rail.
    objects.push(Object {
        shape: Shape::Cuboid {
            min: v3(x0, height, z - thick),
            max: v3(x1, height + 2.0 * thick, z + thick),
            velocity: Vec3::ZERO,
        },
        material: mat,
    });
}

/// Tiny, very bright sphere lights, some in view: specular highlights and fireflies.
fn sparkles(rng: &mut Rng, objects: &mut Vec<Object>, n: usize) {
    for _ in 0..n {
        let c = v3(rng.range(-2.0, 2.0), rng.range(0.3, 2.5), rng.range(-2.0, 1.5));
        objects.push(sphere_light(c, rng.range(0.02, 0.06), rng.range(300.0, 1500.0), rng));
    }
}

/// A scene of a large-preset family, or None if `family` is not one.
pub fn generate(family: &str, rng: &mut Rng) -> Option<Scene> {
    let mut objects = Vec::new();
    let (environment, target, cam_dist) = match family {
        "glass" => {
            objects.push(floor(8.0, 0.0, fine_texture(rng, false)));
            if rng.chance(0.4) {
                objects.push(quad(
                    v3(-8.0, 0.0, -3.0),
                    v3(16.0, 0.0, 0.0),
                    v3(0.0, 6.0, 0.0),
                    Material::Diffuse {
                        albedo: texture(rng, false),
                    },
                ));
            }
            for _ in 0..3 + rng.below(4) {
                let at = v3(rng.range(-2.0, 2.0), 0.0, rng.range(-2.0, 1.5));
                let m = rich_material(rng, 0.65, 0.15);
                objects.push(object(at, rng.range(0.25, 0.7), 0.15, m, rng));
            }
            if rng.chance(0.4) {
                sparkles(rng, &mut objects, 1);
            }
            (sun_sky(rng, 1.0, 1.0, ANY), v3(0.0, 0.5, 0.0), rng.range(3.5, 5.5))
        }
        "metals" => {
            objects.push(floor(8.0, 0.0, fine_texture(rng, false)));
            for _ in 0..4 + rng.below(5) {
                let at = v3(rng.range(-2.0, 2.0), 0.0, rng.range(-2.0, 1.5));
                let m = rich_material(rng, 0.1, 0.7);
                objects.push(object(at, rng.range(0.2, 0.6), 0.2, m, rng));
            }
            let n = 1 + rng.below(3);
            sparkles(rng, &mut objects, n);
            if rng.chance(0.5) {
                let c = v3(rng.range(-2.0, 2.0), rng.range(2.5, 4.0), rng.range(-2.0, 1.5));
                let s = rng.range(0.5, 1.5);
                objects.push(quad_light(c, s, rng.range(3.0, 8.0) / (s * s).max(0.5), rng));
            }
            let env = if rng.chance(0.5) {
                sun_sky(rng, 1.0, 0.7, ANY)
            } else {
                sky(rng, 0.6)
            };
            (env, v3(0.0, 0.4, 0.0), rng.range(3.5, 5.5))
        }
        "interior" => {
            interior(rng, &mut objects);
            // The sun on the window's side (+x), so that it shines in.
            let env = sun_sky(rng, 0.8, 3.0, (0.9, 2.2));
            let target = v3(0.0, 1.0, -0.5);
            let cam = Camera::look_at(
                v3(rng.range(-0.6, 0.6), rng.range(1.0, 1.8), 4.5),
                target,
                rng.range(45.0, 55.0),
                0.0,
            );
            return Some(finish(objects, env, cam, family));
        }
        "outdoor" => {
            objects.push(floor(10.0, 0.0, fine_texture(rng, false)));
            if rng.chance(0.7) {
                fence(rng, &mut objects);
            }
            for _ in 0..3 + rng.below(6) {
                let at = v3(rng.range(-2.2, 2.2), 0.0, rng.range(-1.5, 1.8));
                let m = rich_material(rng, 0.2, 0.3);
                objects.push(object(at, rng.range(0.15, 0.6), 0.35, m, rng));
            }
            (sun_sky(rng, 1.0, 1.0, ANY), v3(0.0, 0.4, 0.0), rng.range(3.5, 6.0))
        }
        _ => return None,
    };
    let mut cam = camera(target, cam_dist, rng);
    if family == "outdoor" && cam.aperture == 0.0 && rng.chance(0.3) {
        cam = Camera::look_at(cam.origin, target, 42.0, rng.range(0.03, 0.1));
    }
    Some(finish(objects, environment, cam, family))
}

/// A room open towards the camera (z = +2.5) whose right wall has a window: the sun comes in
/// through it, and most of what the camera sees is lit indirectly.
fn interior(rng: &mut Rng, objects: &mut Vec<Object>) {
    let (w, h, d) = (2.5f32, 3.0f32, 2.5f32);
    let wall = |rng: &mut Rng| Material::Diffuse {
        albedo: Texture::Solid(color(rng) * 0.75 + Vec3::splat(0.15)),
    };
    objects.push(floor(w, 0.0, fine_texture(rng, false)));
    objects.push(quad(v3(-w, h, -d), v3(2.0 * w, 0.0, 0.0), v3(0.0, 0.0, 2.0 * d), wall(rng)));
    objects.push(quad(v3(-w, 0.0, -d), v3(2.0 * w, 0.0, 0.0), v3(0.0, h, 0.0), wall(rng)));
    objects.push(quad(v3(-w, 0.0, -d), v3(0.0, h, 0.0), v3(0.0, 0.0, 2.0 * d), wall(rng)));
    // The right wall (x = +w) in four pieces around a window [z0, z1] x [y0, y1].
    let right = wall(rng);
    let (z0, z1) = (rng.range(-2.0, -0.8), rng.range(0.0, 1.2));
    let (y0, y1) = (rng.range(0.6, 1.2), rng.range(1.9, 2.6));
    let x = w;
    objects.push(quad(v3(x, 0.0, -d), v3(0.0, 0.0, 2.0 * d), v3(0.0, y0, 0.0), right.clone()));
    objects.push(quad(v3(x, y1, -d), v3(0.0, 0.0, 2.0 * d), v3(0.0, h - y1, 0.0), right.clone()));
    objects.push(quad(v3(x, y0, -d), v3(0.0, 0.0, z0 + d), v3(0.0, y1 - y0, 0.0), right.clone()));
    objects.push(quad(v3(x, y0, z1), v3(0.0, 0.0, d - z1), v3(0.0, y1 - y0, 0.0), right));
    for _ in 0..2 + rng.below(4) {
        let at = v3(rng.range(-1.8, 1.8), 0.0, rng.range(-1.8, 1.2));
        let m = rich_material(rng, 0.15, 0.25);
        objects.push(object(at, rng.range(0.2, 0.55), 0.1, m, rng));
    }
    if rng.chance(0.3) {
        // A dim ceiling light as well.
        let s = rng.range(0.3, 0.7);
        objects.push(quad_light(
            v3(rng.range(-0.5, 0.5), h - 1e-3, rng.range(-0.8, 0.3)),
            s,
            rng.range(1.0, 4.0),
            rng,
        ));
    }
}
