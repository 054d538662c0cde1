//! Scene description: shapes (with motion), procedural textures, materials, lights, camera.

use super::math::*;

#[derive(Debug, Clone, Copy)]
pub struct Ray {
    pub o: Vec3,
    pub d: Vec3,
    /// Shutter time in [0, 1): moving shapes are at `position + velocity * time`.
    pub time: f32,
}

#[derive(Debug, Clone)]
pub enum Shape {
    Sphere {
        center: Vec3,
        radius: f32,
        velocity: Vec3,
    },
    /// Axis-aligned box.
    Cuboid {
        min: Vec3,
        max: Vec3,
        velocity: Vec3,
    },
    /// Parallelogram `origin + s*u + t*v`, s, t in \[0,1\]; one-sided for emission (front = u x v).
    Quad {
        origin: Vec3,
        u: Vec3,
        v: Vec3,
    },
}

#[derive(Debug, Clone)]
pub enum Texture {
    Solid(Vec3),
    Checker {
        a: Vec3,
        b: Vec3,
        scale: f32,
    },
    Stripes {
        a: Vec3,
        b: Vec3,
        scale: f32,
    },
    /// Thin lines of colour `line` every 1/scale units on a `bg` background (a fine regular grid).
    Grid {
        line: Vec3,
        bg: Vec3,
        scale: f32,
        width: f32,
    },
    /// Value noise blending two colours.
    Noise {
        a: Vec3,
        b: Vec3,
        scale: f32,
    },
}

impl Texture {
    /// Evaluate at a local surface position (object-space, moves with the object) with surface
    /// normal `n`. Grid lines run across the surface: the axis most aligned with `n` is ignored
    /// (on an axis-aligned face that coordinate is constant and would make the whole face a line).
    pub fn eval(&self, p: Vec3, n: Vec3) -> Vec3 {
        match *self {
            Texture::Solid(c) => c,
            Texture::Checker { a, b, scale } => {
                let s = (p.x * scale).floor() + (p.y * scale).floor() + (p.z * scale).floor();
                if (s as i64).rem_euclid(2) == 0 {
                    a
                } else {
                    b
                }
            }
            Texture::Stripes { a, b, scale } => {
                if ((p.x + p.y * 0.5) * scale).floor() as i64 % 2 == 0 {
                    a
                } else {
                    b
                }
            }
            Texture::Grid { line, bg, scale, width } => {
                let near = |x: f32| {
                    let f = (x * scale).rem_euclid(1.0);
                    f < width || f > 1.0 - width
                };
                let (ax, ay, az) = (n.x.abs(), n.y.abs(), n.z.abs());
                let skip = if ax >= ay && ax >= az {
                    0
                } else if ay >= az {
                    1
                } else {
                    2
                };
                if (0..3).any(|a| a != skip && near(p.get(a))) {
                    line
                } else {
                    bg
                }
            }
            Texture::Noise { a, b, scale } => {
                let n = 0.6 * value_noise(p * scale) + 0.4 * value_noise(p * (scale * 2.7) + Vec3::splat(7.3));
                a.lerp(b, n.clamp(0.0, 1.0))
            }
        }
    }
}

fn lattice(x: i32, y: i32, z: i32) -> f32 {
    (hash(&[x as u64, y as u64, z as u64]) >> 40) as f32 / (1u64 << 24) as f32
}

/// Trilinear value noise in [0, 1].
fn value_noise(p: Vec3) -> f32 {
    let (fx, fy, fz) = (p.x.floor(), p.y.floor(), p.z.floor());
    let (x, y, z) = (fx as i32, fy as i32, fz as i32);
    let s = |t: f32| t * t * (3.0 - 2.0 * t);
    let (tx, ty, tz) = (s(p.x - fx), s(p.y - fy), s(p.z - fz));
    let mut acc = 0.0;
    for dz in 0..2 {
        for dy in 0..2 {
            for dx in 0..2 {
                let w =
                    (if dx == 1 { tx } else { 1.0 - tx }) * (if dy == 1 { ty } else { 1.0 - ty }) * (if dz == 1 { tz } else { 1.0 - tz });
                acc += w * lattice(x + dx, y + dy, z + dz);
            }
        }
    }
    acc
}

#[derive(Debug, Clone)]
pub enum Material {
    /// Lambertian.
    Diffuse { albedo: Texture },
    /// Diffuse base under a GGX dielectric coat (F0 = 0.04): a diffuse + glossy mixture.
    Plastic { albedo: Texture, roughness: f32 },
    /// GGX conductor with Schlick Fresnel (F0 = tint): glossy.
    Metal { tint: Vec3, roughness: f32 },
    /// Perfect mirror (delta).
    Mirror { tint: Vec3 },
    /// Smooth dielectric (delta reflection and refraction) with index of refraction `ior`.
    Glass { ior: f32, tint: Vec3 },
    /// Rough dielectric: GGX microfacet reflection and refraction (Walter et al. 2007), sampled
    /// by its distribution of normals and never by next-event estimation (like `Glass`).
    RoughGlass { ior: f32, tint: Vec3, roughness: f32 },
    /// Area-light emitter: emits `radiance` from its front side, scatters nothing.
    Emitter { radiance: Vec3 },
}

impl Material {
    /// The albedo feature written to the aux buffer for a first hit.
    pub fn albedo_feature(&self, p: Vec3, n: Vec3) -> Vec3 {
        match self {
            Material::Diffuse { albedo } | Material::Plastic { albedo, .. } => albedo.eval(p, n),
            Material::Metal { tint, .. } | Material::Mirror { tint } | Material::Glass { tint, .. } | Material::RoughGlass { tint, .. } => {
                *tint
            }
            Material::Emitter { radiance } => *radiance / radiance.max_comp().max(1e-6),
        }
    }
}

#[derive(Debug, Clone)]
pub struct Object {
    pub shape: Shape,
    pub material: Material,
}

#[derive(Debug, Clone)]
pub enum Environment {
    /// The same radiance in every direction (white-furnace tests).
    Uniform(Vec3),
    /// Sky gradient: `ground` below the horizon, blending horizon -> zenith above.
    Gradient { ground: Vec3, horizon: Vec3, zenith: Vec3 },
    /// A sky gradient plus a sun: a disc of radiance `sun` around direction `sun_dir` (unit,
    /// towards the sun) of angular radius acos(`sun_cos`). The tracer samples the disc by
    /// next-event estimation, so `radiance` leaves it out.
    Sky {
        ground: Vec3,
        horizon: Vec3,
        zenith: Vec3,
        sun_dir: Vec3,
        sun: Vec3,
        sun_cos: f32,
    },
}

/// The sun of an environment: direction towards it, radiance, cosine of its angular radius.
#[derive(Debug, Clone, Copy)]
pub struct Sun {
    pub dir: Vec3,
    pub radiance: Vec3,
    pub cos_max: f32,
}

impl Environment {
    pub fn radiance(&self, d: Vec3) -> Vec3 {
        match *self {
            Environment::Uniform(c) => c,
            Environment::Gradient { ground, horizon, zenith }
            | Environment::Sky {
                ground, horizon, zenith, ..
            } => {
                if d.y < 0.0 {
                    ground
                } else {
                    horizon.lerp(zenith, d.y.sqrt())
                }
            }
        }
    }

    /// The sun, if the environment has one (its radiance is not in `radiance`).
    pub fn sun(&self) -> Option<Sun> {
        match *self {
            Environment::Sky { sun_dir, sun, sun_cos, .. } => Some(Sun {
                dir: sun_dir,
                radiance: sun,
                cos_max: sun_cos,
            }),
            _ => None,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Camera {
    pub origin: Vec3,
    pub forward: Vec3,
    pub right: Vec3,
    pub up: Vec3,
    /// tan(vfov / 2).
    pub tan_half: f32,
    pub aperture: f32,
    pub focus: f32,
}

impl Camera {
    pub fn look_at(origin: Vec3, target: Vec3, vfov_deg: f32, aperture: f32) -> Camera {
        let forward = (target - origin).normalize();
        let right = forward.cross(v3(0.0, 1.0, 0.0)).normalize();
        let up = right.cross(forward);
        Camera {
            origin,
            forward,
            right,
            up,
            tan_half: (vfov_deg.to_radians() * 0.5).tan(),
            aperture,
            focus: (target - origin).length(),
        }
    }

    /// A ray through image position (px, py) in \[0,1\]^2 (y down), lens sample (u1, u2).
    pub fn ray(&self, px: f32, py: f32, aspect: f32, u1: f32, u2: f32, time: f32) -> Ray {
        let sx = (2.0 * px - 1.0) * self.tan_half * aspect;
        let sy = (1.0 - 2.0 * py) * self.tan_half;
        let d = (self.forward + self.right * sx + self.up * sy).normalize();
        if self.aperture <= 0.0 {
            return Ray { o: self.origin, d, time };
        }
        let focus_point = self.origin + d * (self.focus / d.dot(self.forward));
        let (lx, ly) = unit_disk(u1, u2);
        let o = self.origin + self.right * (lx * self.aperture) + self.up * (ly * self.aperture);
        Ray {
            o,
            d: (focus_point - o).normalize(),
            time,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Scene {
    pub objects: Vec<Object>,
    /// Indices of emitter objects (for next-event estimation).
    pub lights: Vec<usize>,
    pub environment: Environment,
    pub camera: Camera,
    /// Name of the generator family.
    pub family: String,
}

pub struct Hit {
    pub t: f32,
    pub p: Vec3,
    /// Geometric normal facing the ray origin side is NOT applied: this is the outward normal.
    pub n: Vec3,
    /// Object-space position for textures.
    pub local: Vec3,
    pub object: usize,
}

const T_MIN: f32 = 1e-4;

impl Shape {
    /// The nearest hit in (T_MIN, t_max): (t, normal, surface coordinates for textures).
    pub fn intersect(&self, r: &Ray, t_max: f32) -> Option<(f32, Vec3, Vec3)> {
        match *self {
            Shape::Sphere { center, radius, velocity } => hit_sphere(r, t_max, center + velocity * r.time, radius),
            Shape::Cuboid { min, max, velocity } => {
                let off = velocity * r.time;
                hit_cuboid(r, t_max, min + off, max + off)
            }
            Shape::Quad { origin, u, v } => hit_quad(r, t_max, origin, u, v),
        }
    }

    /// Uniform point on the surface at time `time`: (point, outward normal, area).
    pub fn sample_point(&self, u1: f32, u2: f32, time: f32) -> (Vec3, Vec3, f32) {
        match *self {
            Shape::Quad { origin, u, v } => {
                let n = u.cross(v);
                (origin + u * u1 + v * u2, n.normalize(), n.length())
            }
            Shape::Sphere { center, radius, velocity } => {
                let z = 1.0 - 2.0 * u1;
                let r = (1.0 - z * z).max(0.0).sqrt();
                let phi = 2.0 * std::f32::consts::PI * u2;
                let n = v3(r * phi.cos(), r * phi.sin(), z);
                (
                    center + velocity * time + n * radius,
                    n,
                    4.0 * std::f32::consts::PI * radius * radius,
                )
            }
            Shape::Cuboid { .. } => unreachable!("cuboid emitters are not generated"),
        }
    }
}

#[inline]
fn hit_sphere(r: &Ray, t_max: f32, c: Vec3, radius: f32) -> Option<(f32, Vec3, Vec3)> {
    let oc = r.o - c;
    let b = oc.dot(r.d);
    let cc = oc.dot(oc) - radius * radius;
    let disc = b * b - cc;
    if disc < 0.0 {
        return None;
    }
    let sq = disc.sqrt();
    let mut t = -b - sq;
    if t < T_MIN {
        t = -b + sq;
    }
    if t < T_MIN || t > t_max {
        return None;
    }
    let p = r.o + r.d * t;
    Some((t, (p - c) / radius, p - c))
}

/// A box [lo, hi] (slabs): the entering hit, or the exit hit from inside.
#[inline]
fn hit_cuboid(r: &Ray, t_max: f32, lo: Vec3, hi: Vec3) -> Option<(f32, Vec3, Vec3)> {
    let (mut t0, mut t1) = (T_MIN, t_max);
    let (mut axis0, mut axis1) = (0usize, 0usize);
    for a in 0..3 {
        let inv = 1.0 / r.d.get(a);
        let mut ta = (lo.get(a) - r.o.get(a)) * inv;
        let mut tb = (hi.get(a) - r.o.get(a)) * inv;
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
        }
        if ta > t0 {
            t0 = ta;
            axis0 = a;
        }
        if tb < t1 {
            t1 = tb;
            axis1 = a;
        }
        if t0 > t1 {
            return None;
        }
    }
    // Entering hit if the origin is outside, else the exit hit.
    let inside = (0..3).all(|a| r.o.get(a) > lo.get(a) && r.o.get(a) < hi.get(a));
    let (t, axis) = if inside { (t1, axis1) } else { (t0, axis0) };
    if t < T_MIN || t > t_max {
        return None;
    }
    let p = r.o + r.d * t;
    let mid = (lo + hi) * 0.5;
    let mut n = Vec3::ZERO;
    let s = if p.get(axis) > mid.get(axis) { 1.0 } else { -1.0 };
    match axis {
        0 => n.x = s,
        1 => n.y = s,
        _ => n.z = s,
    }
    Some((t, n, p - lo))
}

/// The parallelogram origin + s u + t v, s and t in [0, 1].
#[inline]
fn hit_quad(r: &Ray, t_max: f32, origin: Vec3, u: Vec3, v: Vec3) -> Option<(f32, Vec3, Vec3)> {
    let n = u.cross(v);
    let denom = n.dot(r.d);
    if denom.abs() < 1e-9 {
        return None;
    }
    let t = n.dot(origin - r.o) / denom;
    if t < T_MIN || t > t_max {
        return None;
    }
    let p = r.o + r.d * t;
    let w = n / n.dot(n);
    let rel = p - origin;
    let s = w.dot(rel.cross(v));
    let tt = w.dot(u.cross(rel));
    if !(0.0..=1.0).contains(&s) || !(0.0..=1.0).contains(&tt) {
        return None;
    }
    Some((t, n.normalize(), v3(s * u.length(), tt * v.length(), 0.0)))
}

impl Scene {
    pub fn intersect(&self, r: &Ray, t_max: f32) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut closest = t_max;
        for (i, o) in self.objects.iter().enumerate() {
            if let Some((t, n, local)) = o.shape.intersect(r, closest) {
                closest = t;
                best = Some(Hit {
                    t,
                    p: r.o + r.d * t,
                    n,
                    local,
                    object: i,
                });
            }
        }
        best
    }

    pub fn occluded(&self, r: &Ray, t_max: f32) -> bool {
        self.objects.iter().any(|o| o.shape.intersect(r, t_max).is_some())
    }
}
