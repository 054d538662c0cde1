//! Random scene generator. Families used in every split, and one held out for the test split:
//! `motion-grid` (motion-blurred balls in front of a fine regular-grid wall; supplemental §4 saw
//! sample-based methods break on exactly this). Train/val never put a grid texture on a
//! background wall and never combine moving balls with one.

use super::math::*;
use super::scene::*;

pub const FAMILIES: [&str; 3] = ["objects", "field", "room"];
pub const HELD_OUT: &str = "motion-grid";

/// Every family `generate` knows: the classic three, then the large preset's (`families.rs`).
pub fn known_families() -> Vec<&'static str> {
    FAMILIES.iter().chain(super::families::RICH.iter()).copied().collect()
}

pub(super) fn color(rng: &mut Rng) -> Vec3 {
    v3(rng.range(0.05, 0.95), rng.range(0.05, 0.95), rng.range(0.05, 0.95))
}

/// A texture for objects and floors; `allow_grid` = false keeps fine grids off backgrounds.
pub(super) fn texture(rng: &mut Rng, allow_grid: bool) -> Texture {
    let (a, b) = (color(rng), color(rng));
    match rng.below(if allow_grid { 5 } else { 4 }) {
        0 => Texture::Solid(a),
        1 => Texture::Checker {
            a,
            b,
            scale: rng.range(1.0, 6.0),
        },
        2 => Texture::Stripes {
            a,
            b,
            scale: rng.range(2.0, 10.0),
        },
        3 => Texture::Noise {
            a,
            b,
            scale: rng.range(1.0, 8.0),
        },
        _ => Texture::Grid {
            line: a * 0.3,
            bg: b,
            scale: rng.range(6.0, 14.0),
            width: 0.08,
        },
    }
}

pub(super) fn material(rng: &mut Rng) -> Material {
    match rng.below(8) {
        0 | 1 => Material::Diffuse {
            albedo: texture(rng, true),
        },
        2 | 3 => Material::Plastic {
            albedo: texture(rng, true),
            roughness: [0.05, 0.15, 0.3, 0.5][rng.below(4)],
        },
        4 => Material::Metal {
            tint: color(rng) * 0.5 + Vec3::splat(0.45),
            roughness: [0.02, 0.1, 0.25, 0.4][rng.below(4)],
        },
        5 => Material::Mirror {
            tint: Vec3::splat(rng.range(0.8, 0.98)),
        },
        6 => Material::Glass {
            ior: rng.range(1.3, 1.7),
            tint: Vec3::ONE.lerp(color(rng), 0.2),
        },
        _ => Material::Diffuse {
            albedo: Texture::Solid(color(rng)),
        },
    }
}

pub(super) fn quad_light(center: Vec3, size: f32, power: f32, rng: &mut Rng) -> Object {
    let u = v3(size, 0.0, 0.0);
    let v = v3(0.0, 0.0, size);
    // Facing down: u x v = (size,0,0) x (0,0,size) = (0,-size^2,0).
    let tint = Vec3::ONE.lerp(color(rng), 0.3);
    Object {
        shape: Shape::Quad {
            origin: center - (u + v) * 0.5,
            u,
            v,
        },
        material: Material::Emitter { radiance: tint * power },
    }
}

pub(super) fn sphere_light(center: Vec3, radius: f32, power: f32, rng: &mut Rng) -> Object {
    let tint = Vec3::ONE.lerp(color(rng), 0.3);
    Object {
        shape: Shape::Sphere {
            center,
            radius,
            velocity: Vec3::ZERO,
        },
        material: Material::Emitter { radiance: tint * power },
    }
}

pub(super) fn floor(size: f32, y: f32, tex: Texture) -> Object {
    Object {
        shape: Shape::Quad {
            origin: v3(-size, y, size),
            u: v3(2.0 * size, 0.0, 0.0),
            v: v3(0.0, 0.0, -2.0 * size),
        },
        material: Material::Diffuse { albedo: tex },
    }
}

pub(super) fn sky(rng: &mut Rng, scale: f32) -> Environment {
    let k = rng.range(0.2, 1.2) * scale;
    Environment::Gradient {
        ground: v3(0.2, 0.18, 0.15) * k,
        horizon: v3(0.9, 0.85, 0.8) * k,
        zenith: v3(0.35, 0.5, 0.9) * k,
    }
}

pub(super) fn velocity(rng: &mut Rng, p: f32) -> Vec3 {
    if rng.chance(p) {
        v3(rng.range(-0.6, 0.6), rng.range(-0.1, 0.3), rng.range(-0.3, 0.3))
    } else {
        Vec3::ZERO
    }
}

pub(super) fn random_object(at: Vec3, size: f32, moving: f32, rng: &mut Rng) -> Object {
    let material = material(rng);
    let shape = random_shape(at, size, moving, [(0.6, 1.0), (0.6, 1.4), (0.6, 1.0)], rng);
    Object { shape, material }
}

/// A sphere of radius `size` resting on `at` (60%), else a box whose half-extents are `size`
/// times a factor drawn from `half` per axis; moving with probability `moving`.
pub(super) fn random_shape(at: Vec3, size: f32, moving: f32, half: [(f32, f32); 3], rng: &mut Rng) -> Shape {
    if rng.chance(0.6) {
        Shape::Sphere {
            center: at + v3(0.0, size, 0.0),
            radius: size,
            velocity: velocity(rng, moving),
        }
    } else {
        let h = v3(
            size * rng.range(half[0].0, half[0].1),
            size * rng.range(half[1].0, half[1].1),
            size * rng.range(half[2].0, half[2].1),
        );
        Shape::Cuboid {
            min: at - v3(h.x, 0.0, h.z),
            max: at + v3(h.x, 2.0 * h.y, h.z),
            velocity: velocity(rng, moving),
        }
    }
}

pub(super) fn lights(rng: &mut Rng, objects: &mut Vec<Object>) {
    let n = 1 + rng.below(2);
    for _ in 0..n {
        let c = v3(rng.range(-2.0, 2.0), rng.range(2.5, 4.0), rng.range(-2.0, 1.5));
        if rng.chance(0.35) {
            // Small and bright: fireflies through glossy/specular paths.
            objects.push(sphere_light(c, rng.range(0.05, 0.12), rng.range(150.0, 400.0), rng));
        } else {
            let s = rng.range(0.5, 1.5);
            objects.push(quad_light(c, s, rng.range(3.0, 10.0) / (s * s).max(0.5), rng));
        }
    }
}

pub(super) fn camera(target: Vec3, dist: f32, rng: &mut Rng) -> Camera {
    let ang = rng.range(-0.6, 0.6);
    let origin = v3(dist * ang.sin(), rng.range(0.8, 2.2), dist * ang.cos());
    let aperture = if rng.chance(0.3) { rng.range(0.02, 0.08) } else { 0.0 };
    Camera::look_at(origin, target, rng.range(35.0, 50.0), aperture)
}

/// The scene of `family` for `seed`: the classic families here, the large preset's in
/// `families.rs`. Every family draws the sky first, so each seed's random stream is the same
/// whichever family uses it.
pub fn generate(family: &str, seed: u64) -> Scene {
    let mut rng = Rng::new(seed);
    let rng = &mut rng;
    let environment = sky(rng, 1.0);
    let (objects, target) = match family {
        "objects" => objects_family(rng),
        "field" => field(rng),
        "room" => return room(rng, family),
        HELD_OUT => motion_grid(rng),
        other => return super::families::generate(other, rng).unwrap_or_else(|| panic!("unknown scene family {other}")),
    };
    let cam = camera(target, rng.range(4.0, 6.0), rng);
    finish(objects, environment, cam, family)
}

/// A textured floor, sometimes a back wall, 3-7 random objects, lights.
fn objects_family(rng: &mut Rng) -> (Vec<Object>, Vec3) {
    let mut objects = Vec::new();
    objects.push(floor(8.0, 0.0, texture(rng, false)));
    if rng.chance(0.5) {
        objects.push(Object {
            shape: Shape::Quad {
                origin: v3(-8.0, 0.0, -3.0),
                u: v3(16.0, 0.0, 0.0),
                v: v3(0.0, 6.0, 0.0),
            },
            material: Material::Diffuse {
                albedo: texture(rng, false),
            },
        });
    }
    for _ in 0..3 + rng.below(5) {
        let at = v3(rng.range(-2.0, 2.0), 0.0, rng.range(-2.0, 1.5));
        objects.push(random_object(at, rng.range(0.25, 0.7), 0.25, rng));
    }
    lights(rng, &mut objects);
    (objects, v3(0.0, 0.5, 0.0))
}

/// A grid of 16-36 small random objects on a floor.
fn field(rng: &mut Rng) -> (Vec<Object>, Vec3) {
    let mut objects = Vec::new();
    objects.push(floor(8.0, 0.0, texture(rng, false)));
    let n = 4 + rng.below(3);
    for i in 0..n {
        for j in 0..n {
            let at = v3(
                -1.8 + 3.6 * i as f32 / (n - 1) as f32 + rng.range(-0.15, 0.15),
                0.0,
                -1.8 + 3.6 * j as f32 / (n - 1) as f32 + rng.range(-0.15, 0.15),
            );
            objects.push(random_object(at, rng.range(0.1, 0.22), 0.1, rng));
        }
    }
    lights(rng, &mut objects);
    (objects, v3(0.0, 0.2, 0.0))
}

/// A closed-on-five-sides room lit mostly by a ceiling light: strong indirect light.
fn room(rng: &mut Rng, family: &str) -> Scene {
    let mut objects = Vec::new();
    let (w, h, d) = (2.5f32, 3.0f32, 2.5f32);
    let wall = |rng: &mut Rng| Material::Diffuse {
        albedo: Texture::Solid(color(rng) * 0.8 + Vec3::splat(0.1)),
    };
    objects.push(floor(w, 0.0, texture(rng, false)));
    objects.push(Object {
        shape: Shape::Quad {
            origin: v3(-w, h, -d),
            u: v3(2.0 * w, 0.0, 0.0),
            v: v3(0.0, 0.0, 2.0 * d),
        },
        material: wall(rng),
    });
    objects.push(Object {
        shape: Shape::Quad {
            origin: v3(-w, 0.0, -d),
            u: v3(2.0 * w, 0.0, 0.0),
            v: v3(0.0, h, 0.0),
        },
        material: wall(rng),
    });
    objects.push(Object {
        shape: Shape::Quad {
            origin: v3(-w, 0.0, -d),
            u: v3(0.0, h, 0.0),
            v: v3(0.0, 0.0, 2.0 * d),
        },
        material: wall(rng),
    });
    objects.push(Object {
        shape: Shape::Quad {
            origin: v3(w, 0.0, -d),
            u: v3(0.0, 0.0, 2.0 * d),
            v: v3(0.0, h, 0.0),
        },
        material: wall(rng),
    });
    for _ in 0..2 + rng.below(3) {
        let at = v3(rng.range(-1.5, 1.5), 0.0, rng.range(-1.5, 1.0));
        objects.push(random_object(at, rng.range(0.25, 0.55), 0.2, rng));
    }
    let s = rng.range(0.4, 1.0);
    objects.push(quad_light(
        v3(rng.range(-0.5, 0.5), h - 1e-3, rng.range(-0.8, 0.3)),
        s,
        rng.range(6.0, 15.0),
        rng,
    ));
    let environment = sky(rng, 0.3);
    let target = v3(0.0, 1.0, -0.5);
    let cam = Camera::look_at(
        v3(rng.range(-0.5, 0.5), rng.range(1.0, 1.8), d + 2.0),
        target,
        rng.range(45.0, 55.0),
        0.0,
    );
    finish(objects, environment, cam, family)
}

/// The held-out family: a fine grid on a wall behind spheres in motion.
fn motion_grid(rng: &mut Rng) -> (Vec<Object>, Vec3) {
    let mut objects = Vec::new();
    objects.push(floor(8.0, 0.0, Texture::Solid(color(rng) * 0.6)));
    // Lines every 1/scale units: 3-5 px apart in a 64 px image of this framing, so the
    // grid is resolved by the reference and aliased by the noisy renders' few samples.
    objects.push(Object {
        shape: Shape::Quad {
            origin: v3(-8.0, 0.0, -2.0),
            u: v3(16.0, 0.0, 0.0),
            v: v3(0.0, 8.0, 0.0),
        },
        material: Material::Diffuse {
            albedo: Texture::Grid {
                line: v3(0.05, 0.05, 0.05),
                bg: Vec3::splat(rng.range(0.6, 0.9)),
                scale: rng.range(1.5, 3.0),
                width: 0.12,
            },
        },
    });
    for _ in 0..2 + rng.below(3) {
        let r = rng.range(0.2, 0.45);
        let c = v3(rng.range(-1.5, 1.5), r + rng.range(0.0, 1.0), rng.range(-1.0, 1.0));
        let v = v3(
            rng.range(0.5, 1.2) * if rng.chance(0.5) { 1.0 } else { -1.0 },
            rng.range(-0.2, 0.2),
            0.0,
        );
        objects.push(Object {
            shape: Shape::Sphere {
                center: c,
                radius: r,
                velocity: v,
            },
            material: material(rng),
        });
    }
    // A broad light in front of the wall so that the grid is well lit.
    objects.push(quad_light(v3(0.0, 3.5, 0.5), 2.0, rng.range(3.0, 6.0), rng));
    lights(rng, &mut objects);
    (objects, v3(0.0, 0.8, 0.0))
}

pub(super) fn finish(objects: Vec<Object>, environment: Environment, camera: Camera, family: &str) -> Scene {
    let lights = objects
        .iter()
        .enumerate()
        .filter(|(_, o)| matches!(o.material, Material::Emitter { .. }))
        .map(|(i, _)| i)
        .collect();
    Scene {
        objects,
        lights,
        environment,
        camera,
        family: family.to_string(),
    }
}
