//! S-LD: the sample-based layer denoiser (Munkberg and Hasselgren 2020, "Neural Denoising with
//! Layer Embeddings"), original and improved (Zhang et al. 2021, supplemental §3). Written from
//! the method's description (shared/docs/paper-notes.md §3), not from its code.
//!
//! Original: per-sample encoder (1x1 convs) -> embeddings e_i; their mean over samples -> U-Net
//! -> context; a per-sample partitioner (1x1 convs on (e_i, context)) -> softmax over L layers,
//! divided by S -> weights w_ij. Per layer j: radiance R_j = sum_i w_ij L_i, alpha mass
//! A_j = sum_i w_ij, embedding E_j = sum_i w_ij e_i and the mass "in or behind" N_j =
//! sum_i sum_{k>=j} w_ik (layer 0 is the front). A kernel generator on (E_j, context) predicts
//! per-pixel weights exp(w - max), max over all layers and taps; the kernels are applied in
//! splat form (each source pixel spreads its value with its own kernel), normalised by the
//! splatted N_j, and the layers are composited front to back with alpha.
//!
//! Improved: a smaller partitioner (one 1x1 encoder layer, one 1x1 partition head, half-width
//! context U-Net) and a larger denoising module: the shared multi-scale KPAL denoiser of the
//! pixel methods on each layer's radiance R_j, with layer features from (E_j, context). The
//! layers are then **summed**, not alpha-composited: the R_j are an additive decomposition of
//! the pixel's sample mean (sum_j R_j = mean_i L_i), and KPAL's kernels are normalised, so the
//! sum is the right combination — exactly as in the pixel decomposition (Ours), which is what
//! makes the comparison of supplemental §3 about pixel vs sample partitioning.

use super::blocks::{conv1, UNet};
use super::kpal::KpalDenoiser;
use super::{Leaf, Output};
use crate::config::{ModelConfig, SldVariant};
use crate::ops::ConvForward;
use burn::nn::conv::Conv2d;
use burn::prelude::*;
use burn::tensor::activation::leaky_relu;
use burn::tensor::ops::PadMode;

/// Per-sample inputs, all `[B, S, C, H, W]` on one device.
#[derive(Debug, Clone)]
pub struct SampleBatch {
    /// Linear radiance of every sample `[B, S, 3, H, W]`.
    pub radiance: Tensor<5>,
    /// Features of every sample: albedo 3, normal 3, depth 1 (per-image normalised) `[B, S, 7, H, W]`.
    pub features: Tensor<5>,
}

/// Channels of the per-sample network input: log1p radiance 3 + features 7.
pub const SAMPLE_INPUT: usize = 10;
/// Per-sample embedding width (the original uses 32).
const EMBED: usize = 32;

/// Apply per-pixel kernels in splat form: source pixel q adds `w[q, t] * x[q]` to pixel
/// `q + d(t)`, tap `t = (dy + r) * k + (dx + r)`; nothing is splatted from outside the image.
/// `x: [B, C, H, W]`, `w: [B, k*k, H, W]` -> `[B, C, H, W]`
/// On flex this runs the project's kernel (`ops::kpa::splat_forward`), elsewhere
/// [`splat_composed`].
pub fn splat(x: Tensor<4>, w: Tensor<4>, k: usize) -> Tensor<4> {
    if let Some(out) = crate::ops::try_splat(&x, &w, k) {
        return out;
    }
    splat_composed(x, w, k)
}

/// [`splat`] as k*k products, pads and slices of Burn tensors (any backend).
pub fn splat_composed(x: Tensor<4>, w: Tensor<4>, k: usize) -> Tensor<4> {
    let [b, c, h, wd] = x.dims();
    let r = k / 2;
    let mut out: Option<Tensor<4>> = None;
    for dy in 0..k {
        for dx in 0..k {
            let t = dy * k + dx;
            let y = x.clone() * w.clone().narrow(1, t, 1); // [B, C, H, W]
            let padded = y.pad((r, r, r, r), PadMode::Constant(0.0)); // [B, C, H+2r, W+2r]
                                                                      // Output p reads source q = p - d, at padded index p + r - d = p + (k - 1) - (d + r).
            let (sy, sx) = (k - 1 - dy, k - 1 - dx);
            let term = padded.slice([0..b, 0..c, sy..sy + h, sx..sx + wd]);
            out = Some(match out {
                Some(o) => o + term,
                None => term,
            });
        }
    }
    out.expect("k >= 1")
}

/// `[B, S, C, H, W] -> [B*S, C, H, W]`
fn flat(x: Tensor<5>) -> Tensor<4> {
    let [b, s, c, h, w] = x.dims();
    x.reshape([b * s, c, h, w])
}

/// `[B*S, C, H, W] -> [B, S, C, H, W]`
fn unflat(x: Tensor<4>, b: usize) -> Tensor<5> {
    let [bs, c, h, w] = x.dims();
    x.reshape([b, bs / b, c, h, w])
}

/// S-LD, one variant or the other. Each variant is its own record, whose parameter paths
/// (`encoder.0.weight`, `kernel_gen.1.bias`, `denoiser.backbone...`) are those the model had
/// when it was one struct with both variants' fields, so older checkpoints load unchanged.
#[derive(Module, Debug)]
pub enum SldModel {
    /// Per-layer splat kernels, alpha-composited front to back.
    Original(OriginalSld),
    /// The shared KPAL denoiser on each layer, summed.
    Improved(ImprovedSld),
}

/// The original S-LD (Munkberg and Hasselgren 2020).
#[derive(Module, Debug)]
pub struct OriginalSld {
    /// Per-sample encoder: 1x1 convs 10 -> 32 -> 32 -> 32.
    encoder: Vec<Conv2d>,
    /// Context U-Net on the mean embedding.
    context: UNet,
    /// Per-sample partitioner: 1x1 convs on (embedding, context) -> L logits.
    partitioner: Vec<Conv2d>,
    /// Kernel generator on (E_j, context) -> k*k splat weights.
    kernel_gen: Vec<Conv2d>,
    #[module(skip)]
    layers: usize,
    #[module(skip)]
    kernel_size: usize,
}

/// The improved S-LD of supplemental §3.
#[derive(Module, Debug)]
pub struct ImprovedSld {
    /// Per-sample encoder: one 1x1 conv 10 -> 32.
    encoder: Vec<Conv2d>,
    /// Half-width context U-Net on the mean embedding.
    context: UNet,
    /// Per-sample partitioner: one 1x1 conv on (embedding, context) -> L logits.
    partitioner: Vec<Conv2d>,
    /// Layer features for the shared KPAL denoiser, from (E_j, context).
    layer_features: Vec<Conv2d>,
    denoiser: KpalDenoiser,
    #[module(skip)]
    layers: usize,
}

impl SldModel {
    pub fn new(cfg: &ModelConfig, device: &Device) -> SldModel {
        let w = cfg.width;
        let layers = cfg.components;
        match cfg.sld_variant {
            SldVariant::Original => {
                let ctx = 2 * w;
                SldModel::Original(OriginalSld {
                    encoder: vec![
                        conv1(SAMPLE_INPUT, EMBED, device),
                        conv1(EMBED, EMBED, device),
                        conv1(EMBED, EMBED, device),
                    ],
                    context: UNet::new(EMBED, ctx, device),
                    partitioner: vec![conv1(EMBED + ctx, 32, device), conv1(32, 16, device), conv1(16, layers, device)],
                    kernel_gen: vec![
                        conv1(EMBED + ctx, 4 * w, device),
                        conv1(4 * w, 4 * w, device),
                        conv1(4 * w, cfg.kernel_size * cfg.kernel_size, device),
                    ],
                    layers,
                    kernel_size: cfg.kernel_size,
                })
            }
            SldVariant::Improved => {
                let ctx = (w / 2).max(1);
                SldModel::Improved(ImprovedSld {
                    encoder: vec![conv1(SAMPLE_INPUT, EMBED, device)],
                    context: UNet::new(EMBED, ctx, device),
                    partitioner: vec![conv1(EMBED + ctx, layers, device)],
                    layer_features: vec![conv1(EMBED + ctx, w, device)],
                    denoiser: KpalDenoiser::new(w, w, cfg.kernel_size, cfg.kernel_scales, device),
                    layers,
                })
            }
        }
    }

    /// Named parameter counts of the parts.
    pub fn parts(&self) -> Vec<(String, usize)> {
        use burn::module::Module;
        let count = |v: &Vec<Conv2d>| v.iter().map(|c| c.num_params()).sum::<usize>();
        let shared = |encoder: &Vec<Conv2d>, context: &UNet, partitioner: &Vec<Conv2d>| {
            vec![
                ("per-sample encoder".to_string(), count(encoder)),
                ("context U-Net".to_string(), context.num_params()),
                ("sample partitioner".to_string(), count(partitioner)),
            ]
        };
        match self {
            SldModel::Original(m) => {
                let mut v = shared(&m.encoder, &m.context, &m.partitioner);
                v.push(("per-layer kernel generator".to_string(), count(&m.kernel_gen)));
                v
            }
            SldModel::Improved(m) => {
                let mut v = shared(&m.encoder, &m.context, &m.partitioner);
                v.push(("layer features".to_string(), count(&m.layer_features)));
                v.push(("shared KPAL denoiser".to_string(), m.denoiser.num_params()));
                v
            }
        }
    }

    /// Per-sample layer weights w_ij (softmax over layers, divided by S) and embeddings.
    /// Returns (weights `[B, S, L, H, W]`, embeddings `[B, S, E, H, W]`, context `[B, ctx, H, W]`).
    pub fn partition(&self, b: &SampleBatch) -> (Tensor<5>, Tensor<5>, Tensor<4>) {
        match self {
            SldModel::Original(m) => partition(&m.encoder, &m.context, &m.partitioner, b),
            SldModel::Improved(m) => partition(&m.encoder, &m.context, &m.partitioner, b),
        }
    }

    pub fn forward(&self, b: &SampleBatch) -> Output {
        let (weights, emb, context) = self.partition(b);
        match self {
            SldModel::Original(m) => m.reconstruct(&Layers::sum(&weights, &emb, b, m.layers), context),
            SldModel::Improved(m) => m.reconstruct(&Layers::sum(&weights, &emb, b, m.layers), context),
        }
    }

    /// Save the weights of the variant's own record (see the type's docs), as a burnpack file.
    pub fn save_file(self, path: &std::path::Path) -> Result<(), burn::store::RecordError> {
        match self {
            SldModel::Original(m) => m.save_file(path),
            SldModel::Improved(m) => m.save_file(path),
        }
    }

    /// Load weights written by [`SldModel::save_file`] into a model of the same config.
    pub fn try_load_file(self, path: &std::path::Path) -> Result<SldModel, burn::store::RecordError> {
        Ok(match self {
            SldModel::Original(m) => SldModel::Original(m.try_load_file(path)?),
            SldModel::Improved(m) => SldModel::Improved(m.try_load_file(path)?),
        })
    }
}

/// The partitioner both variants share: per-sample embeddings, the context of their mean, and
/// the softmax layer weights (see [`SldModel::partition`]).
fn partition(encoder: &[Conv2d], context: &UNet, partitioner: &[Conv2d], b: &SampleBatch) -> (Tensor<5>, Tensor<5>, Tensor<4>) {
    let [bsz, s, _, h, w] = b.radiance.dims();
    let x = flat(Tensor::cat(
        vec![crate::data::transform::log_color5(b.radiance.clone()), b.features.clone()],
        2,
    )); // [B*S, 10, H, W]
    let mut e = x;
    for c in encoder {
        e = leaky_relu(c.forward_fast(e), 0.01);
    }
    let emb = unflat(e, bsz); // [B, S, E, H, W]
    let mean = emb.clone().mean_dim(1).squeeze_dim::<4>(1); // [B, E, H, W]
    let context = context.forward(mean).full; // [B, ctx, H, W]
    let ctx_ch = context.dims()[1];
    let ctx_s = context.clone().unsqueeze_dim::<5>(1).expand([bsz, s, ctx_ch, h, w]);
    let mut p = flat(Tensor::cat(vec![emb.clone(), ctx_s], 2)); // [B*S, E+ctx, H, W]
    let n = partitioner.len();
    for (i, c) in partitioner.iter().enumerate() {
        p = c.forward_fast(p);
        if i + 1 < n {
            p = leaky_relu(p, 0.01);
        }
    }
    // Softmax over the layers: dim 1 of the flat [B*S, L, H, W] (the project's op on flex;
    // Burn's softmax on an inner dim of the 5-D tensor permutes it to the last dim and back).
    let weights = unflat(crate::ops::softmax_dim1(p), bsz).div_scalar(s as f32); // [B, S, L, H, W]
    (weights, emb, context)
}

/// Per-layer sums over the samples: radiance R_j, alpha mass A_j and embedding E_j.
struct Layers {
    /// `[B, 3, H, W]` each.
    radiance: Vec<Tensor<4>>,
    /// `[B, 1, H, W]` each.
    alpha: Vec<Tensor<4>>,
    /// `[B, E, H, W]` each.
    embed: Vec<Tensor<4>>,
}

impl Layers {
    fn sum(weights: &Tensor<5>, emb: &Tensor<5>, b: &SampleBatch, layers: usize) -> Layers {
        let [bsz, _, _, h, w] = b.radiance.dims();
        let e_ch = emb.dims()[2];
        let layer = |j: usize| weights.clone().narrow(2, j, 1); // [B, S, 1, H, W]
        Layers {
            radiance: (0..layers)
                .map(|j| (layer(j) * b.radiance.clone()).sum_dim(1).reshape([bsz, 3, h, w]))
                .collect(),
            alpha: (0..layers).map(|j| layer(j).sum_dim(1).reshape([bsz, 1, h, w])).collect(),
            embed: (0..layers)
                .map(|j| (layer(j) * emb.clone()).sum_dim(1).reshape([bsz, e_ch, h, w]))
                .collect(),
        }
    }
}

impl ImprovedSld {
    /// The shared KPAL denoiser on every layer's radiance, the layers summed.
    fn reconstruct(&self, l: &Layers, context: Tensor<4>) -> Output {
        let bsz = context.dims()[0];
        let feats: Vec<Tensor<4>> = l
            .embed
            .iter()
            .map(|e| self.layer_features[0].forward_fast_relu(Tensor::cat(vec![e.clone(), context.clone()], 1)))
            .collect();
        let out = self
            .denoiser
            .forward(Tensor::cat(l.radiance.clone(), 0), Tensor::cat(feats, 0))
            .output; // [L*B, 3, H, W]
        let mut leaves = Vec::new();
        let mut image: Option<Tensor<4>> = None;
        for (j, r) in l.radiance.iter().enumerate() {
            let d = out.clone().narrow(0, j * bsz, bsz);
            image = Some(match image {
                Some(a) => a + d.clone(),
                None => d.clone(),
            });
            leaves.push(Leaf {
                noisy: r.clone(),
                mask: Some(l.alpha[j].clone().repeat_dim(1, 3)),
                penalty_mask: None,
                denoised: d,
            });
        }
        Output {
            image: image.expect("L >= 1"),
            leaves,
            prefiltered: None,
        }
    }
}

impl OriginalSld {
    /// Per-layer splat kernels, the layers alpha-composited front to back.
    fn reconstruct(&self, l: &Layers, context: Tensor<4>) -> Output {
        // Kernel logits of every layer, exp(w - max) with the max over layers and taps.
        let logits: Vec<Tensor<4>> = l
            .embed
            .iter()
            .map(|e| {
                let mut k = Tensor::cat(vec![e.clone(), context.clone()], 1);
                let n = self.kernel_gen.len();
                for (i, c) in self.kernel_gen.iter().enumerate() {
                    k = c.forward_fast(k);
                    if i + 1 < n {
                        k = leaky_relu(k, 0.01);
                    }
                }
                k
            })
            .collect();
        let all = Tensor::cat(logits.clone(), 1); // [B, L*k*k, H, W]
        let max = all.max_dim(1).detach(); // [B, 1, H, W]; a constant shift, cancels in the ratios
        let kernels: Vec<Tensor<4>> = logits.into_iter().map(|x| (x - max.clone()).exp()).collect();
        let (image, contribs) = splat_composite(&l.radiance, &l.alpha, &kernels, self.kernel_size);
        let leaves = contribs
            .into_iter()
            .enumerate()
            .map(|(j, c)| Leaf {
                noisy: l.radiance[j].clone(),
                mask: Some(l.alpha[j].clone().repeat_dim(1, 3)),
                penalty_mask: None,
                denoised: c,
            })
            .collect();
        Output {
            image,
            leaves,
            prefiltered: None,
        }
    }
}

/// Splat-filter every layer with its kernels, normalise by the splatted mass in or behind the
/// layer, and composite front to back with alpha (layer 0 in front). Returns the image and each
/// layer's contribution `T_j * R^_j`. `radiance[j]: [B, 3, H, W]`, `alpha[j]: [B, 1, H, W]`,
/// `kernels[j]: [B, k*k, H, W]` (non-negative).
pub fn splat_composite(radiance: &[Tensor<4>], alpha: &[Tensor<4>], kernels: &[Tensor<4>], k: usize) -> (Tensor<4>, Vec<Tensor<4>>) {
    let layers = radiance.len();
    // Mass in or behind layer j: N_j = sum_{l >= j} A_l.
    let mut behind: Vec<Tensor<4>> = Vec::with_capacity(layers);
    let mut acc: Option<Tensor<4>> = None;
    for a in alpha.iter().rev() {
        let next = match acc {
            Some(x) => x + a.clone(),
            None => a.clone(),
        };
        behind.push(next.clone());
        acc = Some(next);
    }
    behind.reverse();
    let mut transmittance: Option<Tensor<4>> = None;
    let mut image: Option<Tensor<4>> = None;
    let mut contribs = Vec::with_capacity(layers);
    for j in 0..layers {
        let n = splat(behind[j].clone(), kernels[j].clone(), k) + 1e-6;
        let r_hat = splat(radiance[j].clone(), kernels[j].clone(), k) / n.clone();
        let a_hat = splat(alpha[j].clone(), kernels[j].clone(), k) / n;
        let contrib = match &transmittance {
            Some(t) => r_hat * t.clone(),
            None => r_hat,
        };
        image = Some(match image {
            Some(i) => i + contrib.clone(),
            None => contrib.clone(),
        });
        let one_minus = a_hat.ones_like() - a_hat;
        transmittance = Some(match transmittance {
            Some(t) => t * one_minus,
            None => one_minus,
        });
        contribs.push(contrib);
    }
    (image.expect("at least one layer"), contribs)
}
