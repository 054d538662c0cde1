//! The pixel-based models: feature encoder, U-Net, decomposition tree, shared KPAL denoiser,
//! variance penalty, and the methods built from them (KPAL-C, KPAL-DS/DI, Ours-CK).

pub mod blocks;
pub mod decomposition;
pub mod demodulation;
pub mod flops;
pub mod inputs;
pub mod kernels;
pub mod kpal;
pub mod loss;
pub mod penalty;
pub mod prefilter;
pub mod receptive;
pub mod sld;
pub mod tree;

use crate::backend::to_vec;
use crate::config::{MethodKind, ModelConfig, UserDecomposition};
use anyhow::{bail, Result};
use blocks::FeatureEncoder;
use burn::prelude::*;
use decomposition::{Component, DecompositionModule};
use kpal::KpalDenoiser;
use prefilter::FeaturePrefilter;
use tree::Topology;

pub use inputs::{InputTransform, Inputs, PixelBatch};
pub use loss::{l1_loss, relmse_loss, smape_loss};

/// One leaf of a forward pass, kept for inspection (eval and denoise write them out).
#[derive(Debug, Clone)]
pub struct Leaf {
    /// The noisy component `[B, 3, H, W]`.
    pub noisy: Tensor<4>,
    /// Its effective mask (product along the tree path) `[B, 3, H, W]`; None for user components.
    pub mask: Option<Tensor<4>>,
    /// The same product of the masks computed from detached U-Net outputs: what the variance
    /// penalty sees (see `decomposition.rs`).
    pub penalty_mask: Option<Tensor<4>>,
    /// The denoised component `[B, 3, H, W]`.
    pub denoised: Tensor<4>,
}

#[derive(Debug, Clone)]
pub struct Output {
    /// Sum of the denoised components `[B, 3, H, W]`.
    pub image: Tensor<4>,
    pub leaves: Vec<Leaf>,
    /// The feature prefilter's albedo and normal `[B, 6, H, W]` (`model.feature_prefilter`;
    /// None without one): what the model read instead of the rendered ones.
    pub prefiltered: Option<Tensor<4>>,
}

/// A component on its way to the denoiser, with its masks when it comes from the tree.
struct Part {
    component: Component,
    masks: Option<PathMasks>,
}

/// A tree node's effective masks relative to its root: the product of the masks on its path,
/// and the same product of the penalty's (detached-input) masks.
#[derive(Clone)]
struct PathMasks {
    mask: Tensor<4>,
    penalty: Tensor<4>,
}

impl PathMasks {
    /// The children's path masks of a node with path masks `parent` (None: the root) whose
    /// split gave `mask` and `penalty`: left = parent * m, right = parent * (1 - m).
    fn split(parent: Option<PathMasks>, mask: Tensor<4>, penalty: Tensor<4>) -> (PathMasks, PathMasks) {
        let product = |p: Option<&Tensor<4>>, m: Tensor<4>| match p {
            None => (m.clone(), m.ones_like() - m),
            Some(p) => (p.clone() * m.clone(), p.clone() - p.clone() * m),
        };
        let (ml, mr) = product(parent.as_ref().map(|p| &p.mask), mask);
        let (pl, pr) = product(parent.as_ref().map(|p| &p.penalty), penalty);
        (PathMasks { mask: ml, penalty: pl }, PathMasks { mask: mr, penalty: pr })
    }
}

/// Every pixel method: an optional decomposition in front of one shared KPAL denoiser.
#[derive(Module, Debug)]
pub struct PixelModel {
    /// The learned feature prefilter in front of everything (`model.feature_prefilter`).
    pub(crate) prefilter: Option<FeaturePrefilter>,
    encoder: FeatureEncoder,
    /// Decomposition modules in heap order (node i at index i-1); empty for KPAL.
    decomposers: Vec<DecompositionModule>,
    denoiser: KpalDenoiser,
    #[module(skip)]
    method: MethodKind,
    #[module(skip)]
    user: UserDecomposition,
    #[module(skip)]
    k: usize,
    #[module(skip)]
    transform: InputTransform,
    /// `model.demodulate_albedo`: the kernels filter each component divided by the albedo.
    #[module(skip)]
    demodulate: bool,
}

impl Output {
    /// This output divided by `s` `[B, 1, 1, 1]`: the image and the leaves' radiance (every
    /// one `[B, 3, H, W]`; the masks are ratios and stay).
    fn unscaled(self, s: &Tensor<4>) -> Output {
        let div = |t: Tensor<4>| t / s.clone();
        Output {
            image: div(self.image),
            leaves: self
                .leaves
                .into_iter()
                .map(|l| Leaf {
                    noisy: div(l.noisy),
                    denoised: div(l.denoised),
                    ..l
                })
                .collect(),
            ..self
        }
    }
}

impl PixelModel {
    pub fn new(cfg: &ModelConfig, device: &Device) -> Result<PixelModel> {
        let w = cfg.width;
        let modules = match cfg.method {
            MethodKind::Kpal => 0,
            MethodKind::Ours => cfg.components - 1,
            MethodKind::Sld => bail!("S-LD is not a pixel model: build it with Denoiser::new"),
        };
        Ok(PixelModel {
            prefilter: cfg.feature_prefilter.map(|p| FeaturePrefilter::new(&p, device)),
            encoder: FeatureEncoder::new(w, device),
            decomposers: (0..modules)
                .map(|_| DecompositionModule::new(w, cfg.feature_skip, cfg.mask_gain as f32, device))
                .collect(),
            denoiser: {
                let d = KpalDenoiser::new(w, w, cfg.kernel_size, cfg.kernel_scales, device);
                if cfg.demodulation_blend {
                    d.with_blend_head(device)
                } else {
                    d
                }
            },
            method: cfg.method,
            user: cfg.user_decomposition,
            k: cfg.components,
            transform: InputTransform::of(cfg),
            demodulate: cfg.demodulate_albedo,
        })
    }

    pub fn topology(&self) -> Topology {
        Topology::new(self.k)
    }

    /// Named parameter counts of the parts, for `decompdn model`.
    pub fn parts(&self) -> Vec<(String, usize)> {
        let mut v: Vec<(String, usize)> = self
            .prefilter
            .iter()
            .map(|p| ("feature prefilter".to_string(), p.num_params()))
            .collect();
        v.push(("feature encoder".to_string(), self.encoder.num_params()));
        for (i, d) in self.decomposers.iter().enumerate() {
            let t = self.topology();
            v.push((
                format!(
                    "decomposition module {} (depth {}, position {})",
                    i + 1,
                    t.depth(i + 1),
                    t.position(i + 1)
                ),
                d.num_params(),
            ));
        }
        v.push(("shared KPAL denoiser".to_string(), self.denoiser.num_params()));
        v
    }

    fn encode(&self, color: &Tensor<4>, b: &PixelBatch) -> Tensor<4> {
        let x = Tensor::cat(
            vec![
                crate::data::transform::log_color(color.clone()),
                b.albedo.clone(),
                b.normal.clone(),
                b.depth.clone(),
            ],
            1,
        );
        self.encoder.forward(x)
    }

    /// The batch the rest of the model reads: `b` with the prefilter's albedo and normal when
    /// the model has one, and those (see [`Output::prefiltered`]).
    fn prefiltered(&self, b: &PixelBatch) -> (PixelBatch, Option<Tensor<4>>) {
        match &self.prefilter {
            Some(p) => {
                let f = p.forward(b);
                (FeaturePrefilter::apply(b, &f), Some(f))
            }
            None => (b.clone(), None),
        }
    }

    /// The components to denoise with their features and masks.
    fn decompose(&self, b: &PixelBatch) -> Vec<Part> {
        let plain = |c: &Tensor<4>| Part {
            component: Component {
                color: c.clone(),
                features: self.encode(c, b),
            },
            masks: None,
        };
        // Inputs come from `Denoiser::inputs`, which builds the user components exactly when
        // the model reads them: a KPAL-DS batch without them must never run as KPAL-C.
        assert_eq!(
            self.user != UserDecomposition::None,
            b.components.is_some(),
            "internal: a {:?} model got a batch {} user components",
            self.user,
            if b.components.is_some() { "with" } else { "without" }
        );
        match (self.method, &b.components) {
            (MethodKind::Kpal, None) => vec![plain(&b.color)],
            (MethodKind::Kpal, Some(cs)) => cs.iter().map(plain).collect(),
            // Ours (-CK on the colour, or -DS/-DI-CK: the same tree on each user component).
            (_, components) => {
                let roots: Vec<Tensor<4>> = match components {
                    None => vec![b.color.clone()],
                    Some(cs) => cs.to_vec(),
                };
                roots.iter().flat_map(|root| self.tree(root, b)).collect()
            }
        }
    }

    /// Run the decomposition tree on one root component: its K leaves in heap order, each with
    /// its effective masks relative to the root.
    fn tree(&self, root: &Tensor<4>, b: &PixelBatch) -> Vec<Part> {
        let t = self.topology();
        let mut nodes: Vec<Option<Part>> = (0..2 * self.k).map(|_| None).collect();
        nodes[1] = Some(Part {
            component: Component {
                color: root.clone(),
                features: self.encode(root, b),
            },
            masks: None,
        });
        for i in t.internal() {
            let node = nodes[i].take().expect("parents come first in heap order");
            let split = self.decomposers[i - 1].forward(node.component.color, node.component.features);
            let (left, right) = PathMasks::split(node.masks, split.mask, split.penalty_mask);
            nodes[2 * i] = Some(Part {
                component: split.left,
                masks: Some(left),
            });
            nodes[2 * i + 1] = Some(Part {
                component: split.right,
                masks: Some(right),
            });
        }
        t.leaves().map(|i| nodes[i].take().expect("every leaf is filled")).collect()
    }

    /// Fraction of dead units per module on a batch: channels of the feature encoder's output
    /// and of each decomposition module's U-Net output that are zero at every pixel of the
    /// batch (after their ReLU). A module whose every unit is dead no longer passes on the
    /// auxiliary buffers. Names as in [`PixelModel::parts`], shortened.
    pub fn dead_units(&self, b: &PixelBatch) -> Vec<(String, f64)> {
        let (b, _) = b.transformed(&self.transform);
        let (b, _) = self.prefiltered(&b);
        let b = &b;
        fn dead(x: Tensor<4>) -> f64 {
            let c = x.dims()[1];
            let per_channel = x.swap_dims(0, 1).reshape([c as i32, -1]).max_dim(1); // [C, 1]
            let v = to_vec(per_channel.reshape([1, c, 1, 1]));
            v.iter().filter(|m| **m <= 0.0).count() as f64 / c.max(1) as f64
        }
        let mut out = vec![("encoder".to_string(), dead(self.encode(&b.color, b)))];
        if self.method == MethodKind::Ours {
            let t = self.topology();
            let mut nodes: Vec<Option<Component>> = (0..2 * self.k).map(|_| None).collect();
            nodes[1] = Some(Component {
                color: b.color.clone(),
                features: self.encode(&b.color, b),
            });
            for i in t.internal() {
                let c = nodes[i].take().expect("parents first");
                let d = &self.decomposers[i - 1];
                out.push((format!("decomposer{i}"), dead(d.unet_features(c.color.clone(), c.features.clone()))));
                let split = d.forward(c.color, c.features);
                nodes[2 * i] = Some(split.left);
                nodes[2 * i + 1] = Some(split.right);
            }
        }
        out
    }

    /// Denoise a batch. H and W must be multiples of 4 (see [`crate::infer`] for padding).
    /// The model's input transform is applied here, so every caller gets it.
    pub fn forward(&self, b: &PixelBatch) -> Output {
        let (b, scale) = b.transformed(&self.transform);
        let out = self.forward_transformed(&b);
        match scale {
            Some(s) => out.unscaled(&s),
            None => out,
        }
    }

    fn forward_transformed(&self, b: &PixelBatch) -> Output {
        let (b, prefiltered) = self.prefiltered(b);
        let b = &b;
        let parts = self.decompose(b);
        let n = parts.len();
        let batch = b.color.dims()[0];
        // All components through the shared denoiser as one batch.
        let colors: Vec<Tensor<4>> = parts.iter().map(|p| p.component.color.clone()).collect();
        let feats: Vec<Tensor<4>> = parts.iter().map(|p| p.component.features.clone()).collect();
        let (colors, feats) = (Tensor::cat(colors, 0), Tensor::cat(feats, 0));
        let denoised = if self.demodulate {
            // Every component of a frame is divided by that frame's albedo (prefiltered, when
            // the model has a prefilter).
            let divisor = demodulation::divisor(&b.albedo);
            let divisor = Tensor::cat((0..n).map(|_| divisor.clone()).collect(), 0);
            self.denoiser.forward_demodulated(colors, feats, divisor).output
        } else {
            self.denoiser.forward(colors, feats).output
        }; // [n*B, 3, H, W]
        let mut image: Option<Tensor<4>> = None;
        let mut leaves = Vec::with_capacity(n);
        for (i, part) in parts.into_iter().enumerate() {
            let d = denoised.clone().narrow(0, i * batch, batch);
            image = Some(match image {
                Some(acc) => acc + d.clone(),
                None => d.clone(),
            });
            let (mask, penalty_mask) = match part.masks {
                Some(m) => (Some(m.mask), Some(m.penalty)),
                None => (None, None),
            };
            leaves.push(Leaf {
                noisy: part.component.color,
                mask,
                penalty_mask,
                denoised: d,
            });
        }
        Output {
            image: image.expect("at least one component"),
            leaves,
            prefiltered,
        }
    }

    /// The variance penalty of this output (zero tensor for methods without learned masks).
    /// The variance penalty, averaged over the trees (one, or one per user component).
    pub fn penalty(&self, out: &Output) -> Option<Tensor<1>> {
        if self.method != MethodKind::Ours {
            return None;
        }
        let masks: Vec<Tensor<4>> = out.leaves.iter().filter_map(|l| l.penalty_mask.clone()).collect();
        let trees = masks.len() / self.k;
        let t = self.topology();
        masks
            .chunks(self.k)
            .map(|m| penalty::variance_penalty(m, &t))
            .reduce(|a, b| a + b)
            .map(|p| p.div_scalar(trees as f32))
    }
}

/// Serialises weight initialisation (see [`Denoiser::new_seeded`]).
static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn init_lock() -> std::sync::MutexGuard<'static, ()> {
    INIT.lock().unwrap_or_else(|e| e.into_inner())
}

/// A module made by `build` outside [`Denoiser::new`], with every weight drawn under the
/// initialisation lock: its draws from the backend's shared generator (one per process) cannot
/// fall between the seeding and the draws of a seeded build on another thread.
pub(crate) fn built<M: Module>(build: impl FnOnce() -> M) -> M {
    let _init = init_lock();
    let module = build();
    draw_weights(&module);
    module
}

/// A module made by `build` whose initial weights depend only on `seed`: the device's
/// generator seeded and every weight drawn under the initialisation lock (the module-level twin
/// of [`Denoiser::new_seeded`], for parts built alone in tests).
#[cfg(test)]
pub(crate) fn seeded<M: Module>(device: &Device, seed: u64, build: impl FnOnce() -> M) -> M {
    built(|| {
        device.seed(seed);
        build()
    })
}

/// Burn initialises parameters lazily, on first use: draw them all now (the callers hold the
/// initialisation lock).
fn draw_weights(module: &impl Module) {
    struct Touch;
    impl burn::module::ModuleVisitor for Touch {
        fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
            let _ = p.val();
        }
    }
    module.visit(&mut Touch);
}

/// Any method: a pixel model or the sample-based S-LD.
#[derive(Module, Debug)]
pub enum Denoiser {
    Pixel(PixelModel),
    Sample(sld::SldModel),
}

impl Denoiser {
    pub fn new(cfg: &ModelConfig, device: &Device) -> Result<Denoiser> {
        let _init = init_lock();
        Self::build(cfg, device)
    }

    /// A model whose initial weights depend only on `seed`: the device's random generator is
    /// seeded and the weights drawn under one lock, so models made at the same time on other
    /// threads (tests, several runs in one process) cannot take numbers from between.
    pub fn new_seeded(cfg: &ModelConfig, device: &Device, seed: u64) -> Result<Denoiser> {
        let _init = init_lock();
        device.seed(seed);
        Self::build(cfg, device)
    }

    fn build(cfg: &ModelConfig, device: &Device) -> Result<Denoiser> {
        let model = match cfg.method {
            MethodKind::Sld => Denoiser::Sample(sld::SldModel::new(cfg, device)),
            _ => Denoiser::Pixel(PixelModel::new(cfg, device)?),
        };
        draw_weights(&model);
        Ok(model)
    }

    /// The user-defined components the model reads (KPAL-DS/DI, Ours-DS); None for S-LD.
    pub fn user_decomposition(&self) -> UserDecomposition {
        match self {
            Denoiser::Pixel(m) => m.user,
            Denoiser::Sample(_) => UserDecomposition::None,
        }
    }

    pub fn is_sample_based(&self) -> bool {
        matches!(self, Denoiser::Sample(_))
    }

    /// Does the model prefilter its features (`model.feature_prefilter`)? Its training then
    /// needs the reference's albedo and normal.
    pub fn has_prefilter(&self) -> bool {
        matches!(self, Denoiser::Pixel(m) if m.prefilter.is_some())
    }

    /// Denoise. The inputs must match the model kind (pixel or per-sample).
    pub fn forward(&self, x: &Inputs) -> Output {
        match (self, x) {
            (Denoiser::Pixel(m), Inputs::Pixel(b)) => m.forward(b),
            (Denoiser::Sample(m), Inputs::Sample(b)) => m.forward(b),
            _ => panic!("internal: inputs do not match the model kind"),
        }
    }

    pub fn penalty(&self, out: &Output) -> Option<Tensor<1>> {
        match self {
            Denoiser::Pixel(m) => m.penalty(out),
            Denoiser::Sample(_) => None,
        }
    }

    pub fn parts(&self) -> Vec<(String, usize)> {
        match self {
            Denoiser::Pixel(m) => m.parts(),
            Denoiser::Sample(m) => m.parts(),
        }
    }

    /// Save the weights of the inner model (paths like `encoder.lift.weight`, independent of
    /// this enum), as a burnpack file.
    pub fn save_weights(&self, path: &std::path::Path) -> Result<()> {
        let r = match self {
            Denoiser::Pixel(m) => m.clone().save_file(path),
            Denoiser::Sample(m) => m.clone().save_file(path),
        };
        r.map_err(|e| anyhow::anyhow!("writing {}: {e:?}", path.display()))
    }

    /// Load weights written by [`Denoiser::save_weights`] into a model of the same config.
    pub fn load_weights(self, path: &std::path::Path) -> Result<Denoiser> {
        self.load_weights_adding(path, NewParts::NONE)
    }

    /// Load the weights of a model that lacks `new` into this one, whose config is that
    /// model's plus those parts (fine-tuning a trained model with a new prefilter or blend
    /// head): every other weight must be in the file; the new parts keep their init.
    pub fn load_weights_adding(self, path: &std::path::Path, new: NewParts) -> Result<Denoiser> {
        let short = |e: burn::store::RecordError| {
            let mut s = format!("{e:?}");
            if s.len() > 300 {
                s.truncate(300);
                s.push_str("...");
            }
            anyhow::anyhow!(
                "{}: cannot load the weights ({s}); the file is damaged (an interrupted copy?) or does not match the model of the run's config.toml (written by another version of decompdn?). Try the run's other checkpoint (--checkpoint last or --checkpoint best)",
                path.display()
            )
        };
        Ok(match self {
            Denoiser::Pixel(mut m) => {
                // Strict on the rest: the file must hold exactly the model without the new parts,
                // which keep their init.
                let prefilter = if new.prefilter { m.prefilter.take() } else { None };
                let head = if new.blend_head { m.denoiser.take_blend_head() } else { None };
                let mut loaded = m.try_load_file(path).map_err(short)?;
                if new.prefilter {
                    loaded.prefilter = prefilter;
                }
                if new.blend_head {
                    loaded.denoiser.put_blend_head(head);
                }
                Denoiser::Pixel(loaded)
            }
            Denoiser::Sample(m) => Denoiser::Sample(m.try_load_file(path).map_err(short)?),
        })
    }
}

/// The parts of a pixel model that a fine-tune (`train.init_from`) may add to the trained
/// model it starts from; they start from their init.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NewParts {
    /// `model.feature_prefilter`.
    pub prefilter: bool,
    /// The blend head of `model.demodulation_blend`.
    pub blend_head: bool,
}

impl NewParts {
    pub const NONE: NewParts = NewParts {
        prefilter: false,
        blend_head: false,
    };

    /// `cfg` without these parts: the model config whose weights `cfg`'s model loads.
    pub fn removed_from(self, cfg: &ModelConfig) -> ModelConfig {
        ModelConfig {
            feature_prefilter: if self.prefilter { None } else { cfg.feature_prefilter },
            demodulation_blend: cfg.demodulation_blend && !self.blend_head,
            ..cfg.clone()
        }
    }

    /// Each combination of the parts `cfg` has, none first.
    pub fn possible(cfg: &ModelConfig) -> Vec<NewParts> {
        let mut out = Vec::new();
        for prefilter in [false, true] {
            for blend_head in [false, true] {
                let fits = (!prefilter || cfg.feature_prefilter.is_some()) && (!blend_head || cfg.demodulation_blend);
                if fits {
                    out.push(NewParts { prefilter, blend_head });
                }
            }
        }
        out
    }
}

#[cfg(test)]
pub(crate) mod tests_support;

#[cfg(test)]
mod tests;

#[cfg(test)]
mod decomposition_tests;

#[cfg(test)]
mod sld_tests;

#[cfg(test)]
mod prefilter_tests;

#[cfg(test)]
mod demodulation_tests;
