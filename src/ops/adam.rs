//! One step of Adam (Kingma and Ba 2015) on plain slices, as `train::adam` runs it for each
//! parameter: the moments and the weights in one pass, Burn's `Adam` f32 operations in Burn's
//! order, so the same bits as Burn's thirteen tensor ops (`train::adam`'s tests), at the CPU's
//! vector width ([`super::wide`]: IEEE division and square root round the same at any width)
//! and in parallel over chunks of a large parameter.

use rayon::prelude::*;

/// Weights per parallel task (and the size up to which a parameter is updated on one thread).
pub const CHUNK: usize = 1 << 15;

/// Adam's hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hyper {
    pub beta_1: f32,
    pub beta_2: f32,
    pub epsilon: f32,
}

/// One step's scalars, as Burn works them out (in f32) from the step count `time` (from 1) and
/// the learning rate.
#[derive(Clone, Copy, Debug)]
pub struct Scalars {
    beta_1: f32,
    beta_2: f32,
    /// `1 - beta_1`, `1 - beta_2`.
    keep_1: f32,
    keep_2: f32,
    /// `sqrt(1 - beta_2^t) / (1 - beta_1^t)`.
    combined: f32,
    /// `epsilon sqrt(1 - beta_2^t)`.
    epsilon: f32,
    lr: f32,
}

impl Scalars {
    /// The scalars of step `time` (from 1) of Adam with `h` at learning rate `lr`.
    pub fn new(h: Hyper, time: usize, lr: f64) -> Self {
        let Hyper { beta_1, beta_2, epsilon } = h;
        let t = time as i32;
        let correction_2 = (1.0 - beta_2.powi(t)).sqrt();
        Scalars {
            beta_1,
            beta_2,
            keep_1: 1.0 - beta_1,
            keep_2: 1.0 - beta_2,
            combined: correction_2 / (1.0 - beta_1.powi(t)),
            epsilon: epsilon * correction_2,
            lr: lr as f32,
        }
    }
}

/// One step in place: the moments (from the gradient alone on the `first` step, as Burn takes
/// it: `g (1 - b1)`, `g^2 (1 - b2)`; else `m1 b1 + g (1 - b1)`, `m2 b2 + g^2 (1 - b2)`), then
/// the weights, `w - (m1 c) / (sqrt(m2) + e) lr`: Burn's f32 operations in Burn's order.
pub fn update(w: &mut [f32], g: &[f32], (m1, m2): (&mut [f32], &mut [f32]), s: Scalars, first: bool) {
    assert!(
        w.len() == g.len() && m1.len() == g.len() && m2.len() == g.len(),
        "internal: Adam's weights, gradient and moments differ in length"
    );
    // The scalars by value and the slices cut to one length, so that the loop vectorises (with
    // them behind references it compiled to scalar code, loading each scalar every element).
    let pass = move |w: &mut [f32], g: &[f32], m1: &mut [f32], m2: &mut [f32]| {
        let n = g.len();
        let (w, m1, m2) = (&mut w[..n], &mut m1[..n], &mut m2[..n]);
        let Scalars {
            beta_1,
            beta_2,
            keep_1,
            keep_2,
            combined,
            epsilon,
            lr,
        } = s;
        super::wide::avx2(
            #[inline(always)]
            move || {
                for i in 0..n {
                    let g = g[i];
                    let (a, b) = if first {
                        (g * keep_1, (g * g) * keep_2)
                    } else {
                        (m1[i] * beta_1 + g * keep_1, m2[i] * beta_2 + (g * g) * keep_2)
                    };
                    m1[i] = a;
                    m2[i] = b;
                    w[i] -= (a * combined) / (b.sqrt() + epsilon) * lr;
                }
            },
        )
    };
    if g.len() <= CHUNK {
        return pass(w, g, m1, m2);
    }
    w.par_chunks_mut(CHUNK)
        .zip(g.par_chunks(CHUNK))
        .zip(m1.par_chunks_mut(CHUNK))
        .zip(m2.par_chunks_mut(CHUNK))
        .for_each(|(((w, g), m1), m2)| pass(w, g, m1, m2));
}
