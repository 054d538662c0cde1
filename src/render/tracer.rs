//! The path tracer: unidirectional, next-event estimation for area lights, Russian roulette.
//!
//! Decompositions (each sums exactly to the colour, because every contribution is added to the
//! colour and to exactly one buffer of each pair):
//! - diffuse / specular: by the lobe sampled at the first scattering vertex. Diffuse = the
//!   Lambertian lobe; specular = every other lobe (GGX glossy, mirror, glass). Emitters and the
//!   environment seen directly by the camera (no scattering vertex) go to **diffuse**.
//! - direct / indirect: direct = contributions of paths with at most one scattering vertex
//!   (emitters/environment seen by the camera, next-event estimation at the first hit, and
//!   emitters/environment reached from the first hit by its sampled direction); indirect = the rest.
//!
//! Auxiliary features of the first hit: albedo (material's base colour; tint for mirror, metal
//! and glass), shading normal in world space flipped towards the camera, depth = distance along
//! the camera ray. All zero where the camera ray escapes.

use super::math::*;
use super::scene::*;
use std::f32::consts::PI;

/// Everything one camera sample contributes.
#[derive(Debug, Clone, Copy, Default)]
pub struct Sample {
    pub color: Vec3,
    pub diffuse: Vec3,
    pub specular: Vec3,
    pub direct: Vec3,
    pub indirect: Vec3,
    pub albedo: Vec3,
    pub normal: Vec3,
    pub depth: f32,
}

impl Sample {
    fn add(&mut self, c: Vec3, vertices: u32, first_specular: bool) {
        if !c.is_finite() {
            return;
        }
        self.color += c;
        if first_specular {
            self.specular += c
        } else {
            self.diffuse += c
        }
        if vertices <= 1 {
            self.direct += c
        } else {
            self.indirect += c
        }
    }
}

pub const MAX_VERTICES: u32 = 32;
const RR_START: u32 = 3;

#[derive(Clone, Copy, PartialEq)]
enum Lobe {
    Lambert,
    Ggx,
    Delta,
}

fn schlick(f0: Vec3, cos: f32) -> Vec3 {
    let m = (1.0 - cos).clamp(0.0, 1.0).powi(5);
    f0 + (Vec3::ONE - f0) * m
}

fn fresnel_dielectric(cos_i: f32, eta: f32) -> f32 {
    // eta = n_t / n_i
    let sin2_t = (1.0 - cos_i * cos_i) / (eta * eta);
    if sin2_t >= 1.0 {
        return 1.0;
    }
    let cos_t = (1.0 - sin2_t).sqrt();
    let rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t);
    let rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t);
    0.5 * (rs * rs + rp * rp)
}

fn ggx_d(cos_h: f32, a2: f32) -> f32 {
    let d = cos_h * cos_h * (a2 - 1.0) + 1.0;
    a2 / (PI * d * d)
}

fn ggx_g1(cos: f32, a2: f32) -> f32 {
    2.0 * cos / (cos + (a2 + (1.0 - a2) * cos * cos).sqrt())
}

/// GGX BRDF value (without Fresnel) and pdf of sampling `wi` by its distribution of normals.
fn ggx_eval(n: Vec3, wo: Vec3, wi: Vec3, alpha: f32) -> (f32, f32, f32) {
    let (co, ci) = (n.dot(wo), n.dot(wi));
    if co <= 0.0 || ci <= 0.0 {
        return (0.0, 0.0, 0.0);
    }
    let h = (wo + wi).normalize();
    let a2 = alpha * alpha;
    let ch = n.dot(h).max(0.0);
    let oh = wo.dot(h).max(1e-6);
    let d = ggx_d(ch, a2);
    let g = ggx_g1(co, a2) * ggx_g1(ci, a2);
    (d * g / (4.0 * co * ci), d * ch / (4.0 * oh), oh)
}

fn ggx_sample_h(n: Vec3, alpha: f32, u1: f32, u2: f32) -> Vec3 {
    let a2 = alpha * alpha;
    let cos2 = (1.0 - u1) / (1.0 + (a2 - 1.0) * u1);
    let cos = cos2.sqrt();
    let sin = (1.0 - cos2).max(0.0).sqrt();
    let phi = 2.0 * PI * u2;
    let (t, b) = onb(n);
    (t * (sin * phi.cos()) + b * (sin * phi.sin()) + n * cos).normalize()
}

/// Probability of picking the glossy coat of a plastic (the rest picks the diffuse base).
const PLASTIC_COAT_PROB: f32 = 0.5;

/// The lobes of a material at a hit: (lobe, probability of picking it).
fn pick_lobe(m: &Material, rng: &mut Rng) -> (Lobe, f32) {
    match m {
        Material::Diffuse { .. } => (Lobe::Lambert, 1.0),
        Material::Plastic { .. } => {
            if rng.chance(PLASTIC_COAT_PROB) {
                (Lobe::Ggx, PLASTIC_COAT_PROB)
            } else {
                (Lobe::Lambert, 1.0 - PLASTIC_COAT_PROB)
            }
        }
        Material::Metal { .. } => (Lobe::Ggx, 1.0),
        // Rough glass is not a delta lobe, but like one it is never sampled by next-event
        // estimation: emission it reaches is counted when hit, so nothing is counted twice.
        Material::Mirror { .. } | Material::Glass { .. } | Material::RoughGlass { .. } => (Lobe::Delta, 1.0),
        Material::Emitter { .. } => unreachable!(),
    }
}

/// BSDF value of one (non-delta) lobe times cos(theta_i), and its direction pdf.
fn lobe_eval(m: &Material, lobe: Lobe, local: Vec3, n: Vec3, wo: Vec3, wi: Vec3) -> (Vec3, f32) {
    let ci = n.dot(wi);
    if ci <= 0.0 || n.dot(wo) <= 0.0 {
        return (Vec3::ZERO, 0.0);
    }
    match (m, lobe) {
        (Material::Diffuse { albedo }, Lobe::Lambert) => (albedo.eval(local, n) * (ci / PI), ci / PI),
        (Material::Plastic { albedo, .. }, Lobe::Lambert) => {
            let kd = 1.0 - schlick(Vec3::splat(0.04), n.dot(wo)).x;
            (albedo.eval(local, n) * (kd * ci / PI), ci / PI)
        }
        (Material::Plastic { roughness, .. }, Lobe::Ggx) => {
            let (f, pdf, oh) = ggx_eval(n, wo, wi, *roughness);
            (schlick(Vec3::splat(0.04), oh) * (f * ci), pdf)
        }
        (Material::Metal { tint, roughness }, Lobe::Ggx) => {
            let (f, pdf, oh) = ggx_eval(n, wo, wi, *roughness);
            (schlick(*tint, oh) * (f * ci), pdf)
        }
        _ => (Vec3::ZERO, 0.0),
    }
}

/// Sample a direction from a lobe: (wi, throughput weight = f cos / pdf).
fn lobe_sample(m: &Material, lobe: Lobe, local: Vec3, n: Vec3, wo: Vec3, outward: Vec3, rng: &mut Rng) -> Option<(Vec3, Vec3)> {
    match lobe {
        Lobe::Lambert => {
            let wi = cosine_hemisphere(n, rng.f32(), rng.f32());
            let (f, pdf) = lobe_eval(m, lobe, local, n, wo, wi);
            (pdf > 0.0).then(|| (wi, f / pdf))
        }
        Lobe::Ggx => {
            let alpha = match m {
                Material::Plastic { roughness, .. } | Material::Metal { roughness, .. } => *roughness,
                _ => unreachable!(),
            };
            let h = ggx_sample_h(n, alpha, rng.f32(), rng.f32());
            let wi = reflect(-wo, h);
            let (f, pdf) = lobe_eval(m, lobe, local, n, wo, wi);
            (pdf > 1e-8).then(|| (wi, f / pdf))
        }
        Lobe::Delta => match m {
            Material::Mirror { tint } => Some((reflect(-wo, n), *tint)),
            Material::Glass { ior, tint } => {
                let entering = outward.dot(wo) > 0.0;
                let (nn, eta) = if entering { (outward, *ior) } else { (-outward, 1.0 / *ior) };
                let cos_i = nn.dot(wo).clamp(0.0, 1.0);
                let f = fresnel_dielectric(cos_i, eta);
                if rng.chance(f) {
                    Some((reflect(-wo, nn), Vec3::ONE))
                } else {
                    let sin2_t = (1.0 - cos_i * cos_i) / (eta * eta);
                    let cos_t = (1.0 - sin2_t).max(0.0).sqrt();
                    let wi = (-wo / eta + nn * (cos_i / eta - cos_t)).normalize();
                    Some((wi, *tint))
                }
            }
            Material::RoughGlass { ior, tint, roughness } => rough_dielectric_sample(*ior, *tint, *roughness, wo, outward, rng),
            _ => unreachable!(),
        },
    }
}

/// Sample a rough dielectric (GGX, Walter et al. 2007): a microfacet normal h from D(h) cos,
/// reflection with probability F(wo.h), else refraction through h. The weight f cos / pdf is
/// |wo.h| G(wo, wi) / (|wo.n| |h.n|) for both branches (times `tint` when refracted).
fn rough_dielectric_sample(ior: f32, tint: Vec3, alpha: f32, wo: Vec3, outward: Vec3, rng: &mut Rng) -> Option<(Vec3, Vec3)> {
    let entering = outward.dot(wo) > 0.0;
    let (nn, eta) = if entering { (outward, ior) } else { (-outward, 1.0 / ior) };
    let h = ggx_sample_h(nn, alpha, rng.f32(), rng.f32());
    let cos_oh = wo.dot(h);
    let cos_on = wo.dot(nn);
    if cos_oh <= 0.0 || cos_on <= 0.0 {
        return None;
    }
    let f = fresnel_dielectric(cos_oh, eta);
    let reflect_branch = rng.chance(f);
    let (wi, tint) = if reflect_branch {
        (reflect(-wo, h), Vec3::ONE)
    } else {
        let sin2_t = (1.0 - cos_oh * cos_oh) / (eta * eta);
        let cos_t = (1.0 - sin2_t).max(0.0).sqrt();
        ((-wo / eta + h * (cos_oh / eta - cos_t)).normalize(), tint)
    };
    // A reflection must leave on wo's side of the macro surface, a refraction on the other.
    let cos_in = wi.dot(nn);
    if (reflect_branch && cos_in <= 0.0) || (!reflect_branch && cos_in >= 0.0) {
        return None;
    }
    let a2 = alpha * alpha;
    let g = ggx_g1(cos_on, a2) * ggx_g1(cos_in.abs(), a2);
    let weight = cos_oh * g / (cos_on * nn.dot(h).max(1e-6));
    (weight.is_finite() && weight > 0.0).then(|| (wi, tint * weight))
}

/// Next-event estimation towards the environment's sun: a direction drawn uniformly in its
/// cone; (wi, Le / pdf).
fn sample_sun(scene: &Scene, p: Vec3, time: f32, rng: &mut Rng) -> Option<(Vec3, Vec3)> {
    let sun = scene.environment.sun()?;
    let cos = 1.0 - rng.f32() * (1.0 - sun.cos_max);
    let sin = (1.0 - cos * cos).max(0.0).sqrt();
    let phi = 2.0 * PI * rng.f32();
    let (t, b) = onb(sun.dir);
    let wi = (t * (sin * phi.cos()) + b * (sin * phi.sin()) + sun.dir * cos).normalize();
    if scene.occluded(&Ray { o: p, d: wi, time }, f32::INFINITY) {
        return None;
    }
    Some((wi, sun.radiance * (2.0 * PI * (1.0 - sun.cos_max))))
}

/// Next-event estimation towards one uniformly chosen area light.
fn sample_light(scene: &Scene, p: Vec3, time: f32, rng: &mut Rng) -> Option<(Vec3, Vec3)> {
    if scene.lights.is_empty() {
        return None;
    }
    let li = scene.lights[rng.below(scene.lights.len())];
    let obj = &scene.objects[li];
    let Material::Emitter { radiance } = obj.material else {
        unreachable!()
    };
    let (q, nl, area) = obj.shape.sample_point(rng.f32(), rng.f32(), time);
    let to = q - p;
    let dist2 = to.dot(to);
    let dist = dist2.sqrt();
    let wi = to / dist;
    let cos_l = -nl.dot(wi);
    if cos_l <= 0.0 {
        return None;
    }
    if scene.occluded(&Ray { o: p, d: wi, time }, dist * (1.0 - 1e-3)) {
        return None;
    }
    // Le / pdf_solid_angle, pdf = dist^2 / (cos_l * area) / n_lights
    let w = cos_l * area * scene.lights.len() as f32 / dist2;
    Some((wi, radiance * w))
}

/// Trace one camera path.
pub fn trace(scene: &Scene, mut ray: Ray, rng: &mut Rng) -> Sample {
    let mut s = Sample::default();
    let mut beta = Vec3::ONE;
    let mut vertices = 0u32;
    let mut first_specular = false;
    let mut after_delta = true; // the camera "bounce" counts emission like a delta bounce
    loop {
        let Some(hit) = scene.intersect(&ray, f32::INFINITY) else {
            let mut le = scene.environment.radiance(ray.d);
            if let Some(sun) = scene.environment.sun() {
                // Reached by next-event estimation after non-delta vertices.
                if after_delta && ray.d.dot(sun.dir) >= sun.cos_max {
                    le += sun.radiance;
                }
            }
            s.add(beta.mul(le), vertices, first_specular);
            break;
        };
        let obj = &scene.objects[hit.object];
        let wo = -ray.d;
        let facing = hit.n.dot(wo) > 0.0;
        let n = if facing { hit.n } else { -hit.n };
        if vertices == 0 {
            s.albedo = obj.material.albedo_feature(hit.local, n);
            s.normal = n;
            s.depth = hit.t;
        }
        if let Material::Emitter { radiance } = obj.material {
            if after_delta && facing {
                s.add(beta.mul(radiance), vertices, first_specular);
            }
            break;
        }
        vertices += 1;
        let (lobe, p_lobe) = pick_lobe(&obj.material, rng);
        if vertices == 1 {
            first_specular = lobe != Lobe::Lambert;
        }
        // Offset along the side the next ray leaves from, to avoid self-intersection.
        if lobe != Lobe::Delta {
            if let Some((wi, le_over_pdf)) = sample_light(scene, hit.p + n * 1e-4, ray.time, rng) {
                let (f, _) = lobe_eval(&obj.material, lobe, hit.local, n, wo, wi);
                s.add(beta.mul(f).mul(le_over_pdf) / p_lobe, vertices, first_specular);
            }
            if let Some((wi, le_over_pdf)) = sample_sun(scene, hit.p + n * 1e-4, ray.time, rng) {
                let (f, _) = lobe_eval(&obj.material, lobe, hit.local, n, wo, wi);
                s.add(beta.mul(f).mul(le_over_pdf) / p_lobe, vertices, first_specular);
            }
        }
        let Some((wi, weight)) = lobe_sample(&obj.material, lobe, hit.local, n, wo, hit.n, rng) else {
            break;
        };
        beta = beta.mul(weight) / p_lobe;
        after_delta = lobe == Lobe::Delta;
        if vertices >= MAX_VERTICES || beta.max_comp() <= 0.0 {
            break;
        }
        if vertices >= RR_START {
            let q = beta.max_comp().min(0.95);
            if !rng.chance(q) {
                break;
            }
            beta = beta / q;
        }
        let side = if wi.dot(hit.n) > 0.0 { hit.n } else { -hit.n };
        ray = Ray {
            o: hit.p + side * 1e-4,
            d: wi,
            time: ray.time,
        };
    }
    s
}

/// Render `spp` samples of pixel (x, y) from the random stream `stream`; calls `f` per sample.
pub fn render_pixel(scene: &Scene, x: usize, y: usize, width: usize, height: usize, spp: u32, stream: u64, mut f: impl FnMut(&Sample)) {
    let mut rng = Rng::new(hash(&[stream, (y * width + x) as u64]));
    let aspect = width as f32 / height as f32;
    for _ in 0..spp {
        let px = (x as f32 + rng.f32()) / width as f32;
        let py = (y as f32 + rng.f32()) / height as f32;
        let (l1, l2, time) = (rng.f32(), rng.f32(), rng.f32());
        let ray = scene.camera.ray(px, py, aspect, l1, l2, time);
        f(&trace(scene, ray, &mut rng));
    }
}
