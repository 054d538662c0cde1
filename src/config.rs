//! The TOML run configuration (DESIGN §4): `[model]`, `[train]`, `[data]`, and `[inference]`
//! (how `eval` and `denoise` run the trained model unless told otherwise).
//!
//! Layers, lowest first: built-in defaults, the file, then `--set section.key=value`
//! overrides. Unknown keys are errors (`deny_unknown_fields`) and every value is validated with
//! a message naming the key, the file and the allowed values.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Config {
    #[serde(default)]
    pub model: ModelConfig,
    #[serde(default)]
    pub train: TrainConfig,
    #[serde(default)]
    pub data: DataConfig,
    #[serde(default, skip_serializing_if = "InferenceConfig::is_default")]
    pub inference: InferenceConfig,
}

/// How `eval` and `denoise` run the trained model when their flags do not say; training and
/// its validation do not read it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InferenceConfig {
    /// The output is the mean over this many symmetries of the frame (crate::infer::ensemble:
    /// 1 off, 2, 4 or 8); `--ensemble` overrides it.
    pub ensemble: usize,
}

/// The ensemble sizes (crate::infer::ensemble): the identity; with flip x; the four flips; the
/// eight symmetries of the square (flips and transposes).
pub const ENSEMBLE_SIZES: [usize; 4] = [1, 2, 4, 8];

impl Default for InferenceConfig {
    fn default() -> Self {
        InferenceConfig { ensemble: 1 }
    }
}

impl InferenceConfig {
    fn is_default(&self) -> bool {
        *self == InferenceConfig::default()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MethodKind {
    /// KPAL (Vogels et al. 2018) on the colour, or on user-defined components.
    Kpal,
    /// Deep compositional denoising: a learned K-leaf decomposition tree + shared KPAL denoiser.
    Ours,
    /// S-LD (Munkberg and Hasselgren 2020), sample-based layer denoiser.
    Sld,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum UserDecomposition {
    None,
    DiffuseSpecular,
    DirectIndirect,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SldVariant {
    Original,
    Improved,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// "kpal" | "ours" | "sld"
    pub method: MethodKind,
    /// K: leaves of the decomposition tree (ours), or S-LD layers. 1 for KPAL-C, 2 for KPAL-DS/DI.
    pub components: usize,
    /// kpal: "none" | "diffuse-specular" | "direct-indirect"
    pub user_decomposition: UserDecomposition,
    /// sld only: "original" | "improved"
    pub sld_variant: SldVariant,
    /// Base channels of every U-Net (scales get width, 2*width, 4*width); also the width of the
    /// feature maps. Paper: 64.
    pub width: usize,
    /// Side of the per-pixel kernels (odd). Paper: 5.
    pub kernel_size: usize,
    /// Scales of the multi-scale kernel reconstruction, 1..=3. Paper: 3.
    pub kernel_scales: usize,
    /// Where a decomposition child's residual block adds its residual (learned methods):
    /// `false` (the default, as the supplemental reads): onto the module's U-Net output;
    /// `true`: onto the parent component's features, so the feature path from the encoder to
    /// every leaf has an identity route that dead U-Net units cannot cut.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub feature_skip: bool,
    /// Gain on the decomposition modules' mask logits: mask = sigmoid(gain * head(u)). 1 (the
    /// default) is the supplemental's mask; a larger gain lets Adam move the masks faster (its
    /// steps in the head's weights are about lr whatever the gradient's size), for runs too
    /// short for 1 to leave the uniform split (README, "What the masks learn").
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub mask_gain: f64,
    /// Pixel methods: denoise each frame at a normalised exposure (its log-average luminance
    /// scaled to 0.18, as OIDN's auto-exposure does) and scale the result back, which makes the
    /// model exactly scale-equivariant (`data::transform`). Off by default (the models trained
    /// before it saw absolute radiance).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub normalize_exposure: bool,
    /// Pixel methods: clamp fireflies before denoising, each pixel to `tau` times the mean
    /// luminance of its 7x7 neighbourhood (`data::transform::clamp_fireflies`). Absent: off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub firefly_clamp: Option<f64>,
    /// Pixel methods: a learned prefilter of the albedo and normal in front of the model
    /// (`model::prefilter`), trained towards the reference's converged features. Absent: the
    /// model reads the features as rendered.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub feature_prefilter: Option<PrefilterConfig>,
    /// Pixel methods: the per-pixel kernels filter each component divided by its albedo (plus
    /// `model::demodulation::EPS`), and the result is multiplied back (`model::demodulation`):
    /// texture then comes from the albedo, and the kernels average the smoother irradiance.
    /// The kernel predictor reads what it reads without. Off by default (the shipped models).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub demodulate_albedo: bool,
    /// With `demodulate_albedo`: the same kernels also filter each component as it is, and a
    /// per-pixel weight the denoiser predicts (a 1x1 head on its full-resolution decoder
    /// output) blends the demodulated result with the plain one, so that the model can keep
    /// the plain filtering where the albedo is noisy (motion blur, depth of field at low spp).
    /// Off by default.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub demodulation_blend: bool,
}

/// `[model.feature_prefilter]`: the kernel-predicting network that filters the albedo and
/// normal before the model reads them (its own U-Net, kernels and scales).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PrefilterConfig {
    /// Base channels of its U-Net.
    pub width: usize,
    /// Side of its per-pixel kernels (odd).
    pub kernel_size: usize,
    /// Scales of its kernel reconstruction, 1..=3.
    pub kernel_scales: usize,
}

fn one() -> f64 {
    1.0
}

fn is_one(v: &f64) -> bool {
    *v == 1.0
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            method: MethodKind::Ours,
            components: 4,
            user_decomposition: UserDecomposition::None,
            sld_variant: SldVariant::Improved,
            width: 64,
            kernel_size: 5,
            kernel_scales: 3,
            feature_skip: false,
            mask_gain: 1.0,
            normalize_exposure: false,
            firefly_clamp: None,
            feature_prefilter: None,
            demodulate_albedo: false,
            demodulation_blend: false,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Schedule {
    /// Multiply the rate by `factor` at each fraction of training in `at` (paper: x0.1 at 0.8, 0.9).
    Step { at: Vec<f64>, factor: f64 },
    /// Halve the rate every `every` steps (S-LD: 180k).
    Halve { every: usize },
    /// A constant rate.
    Constant,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PenaltyConfig {
    /// Weight of the mask-variance penalty (supplemental 2.2: 10).
    pub weight: f64,
    /// The penalty is on for steps < until_step (supplemental 2.2: 16384), then 0.
    pub until_step: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LossKind {
    Smape,
    Relmse,
    L1,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub steps: usize,
    pub batch_size: usize,
    /// Side of the square training crops; a multiple of 4 (the U-Net has 3 scales).
    pub patch_size: usize,
    pub learning_rate: f64,
    pub schedule: Schedule,
    pub variance_penalty: PenaltyConfig,
    pub loss: LossKind,
    pub validate_every: usize,
    pub checkpoint_every: usize,
    /// Seeds weight init and the data order.
    pub seed: u64,
    /// Clip the global gradient norm to this value (optional; applied after value clipping).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grad_clip_norm: Option<f64>,
    /// Clip every gradient value to [-v, v] (optional).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grad_clip_value: Option<f64>,
    /// Wall-clock budget in minutes (optional, `--max-minutes`). Training measures its speed
    /// at each validation and plans its step count so that it ends within the budget
    /// (re-planned until 70% of the plan, then fixed; recorded in last.json; the schedule
    /// applies to that count), and stops at a complete checkpoint when the budget is spent.
    /// Time already spent counts on resume.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_minutes: Option<f64>,
    /// The clock `max_minutes` is measured on: "wall" (the default) or "cpu", this process's
    /// CPU time over all its threads. On a shared machine (two runs side by side, a build
    /// beside them) CPU time is the fairer equal budget: a run that waits for a core is not
    /// charged for the wait.
    #[serde(default, skip_serializing_if = "BudgetClock::is_wall")]
    pub budget_clock: BudgetClock,
    /// The convolutions' arithmetic: "fp32" (the default) or "bf16" (bf16 products summed in
    /// f32 on the AMX tile units or AVX512-BF16; weights, Adam, losses and the penalty stay
    /// f32; fp32 with a notice on a CPU with neither). `--precision` on train, eval and denoise
    /// overrides it.
    #[serde(default, skip_serializing_if = "Precision::is_fp32")]
    pub precision: Precision,
    /// Feature dropout (pixel methods): each training example's albedo, normal and depth are
    /// each replaced by zeros with this probability, independently. A model trained with it
    /// denoises inputs that lack some of them (colour only, or OIDN's colour + albedo +
    /// normal without depth): `eval` and `denoise` give it zeros for an absent buffer, with a
    /// notice. 0 (the default): every buffer is required.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub feature_dropout: f64,
    /// Albedo-convention augmentation (pixel methods): with this probability a training
    /// example's albedo is set to 0 wherever the reference's radiance is at least 95% specular
    /// (mirrors, glass, metals; `data::feature_augment::specular_mask`), as renderers that
    /// report no albedo for delta and conductor lobes write it. Needs the references'
    /// specular buffer. 0 (the default): the albedo as rendered.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub specular_albedo_zero: f64,
    /// Turn each training example's normals by a uniformly random rotation
    /// (crate::data::feature_augment), so that the model does not depend on the frame normals
    /// are written in (world space y-up or z-up, camera space). Off by default.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub rotate_normals: bool,
    /// Reorder each training example's R, G and B by a uniformly random permutation, in the
    /// input's and the reference's colour buffers alike (crate::data::colour_permutation), so
    /// that the model does not depend on the built-in renderer's palette. Off by default.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub permute_channels: bool,
    /// Start from the weights of another run's best checkpoint (a run folder with the same
    /// `[model]` section) instead of a random init: fine-tuning. Optimizer state and step
    /// count start afresh; a resumed run continues from its own checkpoint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_from: Option<std::path::PathBuf>,
    /// Weight of the feature prefilter's own loss (L1 between its albedo and normal and the
    /// reference's, added to the image loss for the gradient; `model.feature_prefilter` only).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub prefilter_loss_weight: f64,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    Fp32,
    Bf16,
}

impl Precision {
    pub fn name(&self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
        }
    }

    fn is_fp32(&self) -> bool {
        *self == Precision::Fp32
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BudgetClock {
    #[default]
    Wall,
    Cpu,
}

impl BudgetClock {
    pub fn name(&self) -> &'static str {
        match self {
            BudgetClock::Wall => "wall",
            BudgetClock::Cpu => "cpu",
        }
    }

    fn is_wall(&self) -> bool {
        *self == BudgetClock::Wall
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            steps: 1_800_000,
            batch_size: 3,
            patch_size: 128,
            learning_rate: 1e-4,
            schedule: Schedule::Step {
                at: vec![0.8, 0.9],
                factor: 0.1,
            },
            variance_penalty: PenaltyConfig {
                weight: 10.0,
                until_step: 16384,
            },
            loss: LossKind::Smape,
            validate_every: 10_000,
            checkpoint_every: 10_000,
            seed: 0,
            grad_clip_norm: None,
            grad_clip_value: None,
            max_minutes: None,
            budget_clock: BudgetClock::Wall,
            precision: Precision::Fp32,
            feature_dropout: 0.0,
            specular_albedo_zero: 0.0,
            rotate_normals: false,
            permute_channels: false,
            init_from: None,
            prefilter_loss_weight: 1.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DataConfig {
    /// Dataset folder (with train/ val/ test/); omitted: the built-in procedural dataset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub path: Option<PathBuf>,
    /// Built-in dataset used when no path is given: "default" or "large" (`render --preset`),
    /// rendered into the cache on first use.
    #[serde(default = "default_preset", skip_serializing_if = "is_default_preset")]
    pub preset: String,
    /// Training examples draw their spp from these levels.
    pub spp: Vec<u32>,
    /// The spp level of the validation images.
    pub val_spp: u32,
}

fn default_preset() -> String {
    "default".into()
}

fn is_default_preset(p: &String) -> bool {
    p == "default"
}

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig {
            path: None,
            preset: default_preset(),
            spp: vec![2, 4, 8, 16, 32],
            val_spp: 8,
        }
    }
}

impl Config {
    /// Load `path`, apply `--set` overrides, validate.
    pub fn load(path: &Path, sets: &[String]) -> Result<Config> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading config {}: check the path", path.display()))?;
        Self::from_str_with(&text, &path.display().to_string(), sets)
    }

    pub fn from_str_with(text: &str, origin: &str, sets: &[String]) -> Result<Config> {
        let mut table: toml::Table = toml::from_str(text).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        for set in sets {
            apply_set(&mut table, set)?;
        }
        let config: Config = table.try_into().map_err(|e: toml::de::Error| {
            let msg = e.to_string();
            anyhow::anyhow!("{origin}{}: {msg}", if sets.is_empty() { "" } else { " (with --set overrides)" })
        })?;
        config.validate().with_context(|| format!("invalid config {origin}"))?;
        Ok(config)
    }

    /// The resolved config as TOML (what `decompdn config` prints and run folders store).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a Config always serialises")
    }

    /// Check every section; the error names the key and how to fix it.
    pub fn validate(&self) -> Result<()> {
        validate_model(&self.model)?;
        validate_train(&self.train)?;
        if !ENSEMBLE_SIZES.contains(&self.inference.ensemble) {
            bail!(
                "inference.ensemble = {}: the number of symmetries to average must be 1 (off), 2, 4 or 8",
                self.inference.ensemble
            );
        }
        if self.model.feature_prefilter.is_none() && self.train.prefilter_loss_weight != 1.0 {
            bail!(
                "train.prefilter_loss_weight = {} but the model has no feature prefilter: add [model.feature_prefilter] or remove the key",
                self.train.prefilter_loss_weight
            );
        }
        if self.model.method == MethodKind::Sld && self.train.feature_dropout > 0.0 {
            bail!("train.feature_dropout is for the pixel methods (kpal, ours); S-LD reads every sample's features: remove it for method = \"sld\"");
        }
        if self.model.method == MethodKind::Sld && self.train.specular_albedo_zero > 0.0 {
            bail!("train.specular_albedo_zero is for the pixel methods (kpal, ours); S-LD reads every sample's features: remove it for method = \"sld\"");
        }
        self.validate_data()
    }

    fn validate_data(&self) -> Result<()> {
        if !crate::render::BUILTIN_PRESETS.contains(&self.data.preset.as_str()) {
            bail!(
                "data.preset = {:?}: the built-in datasets are {} (or give data.path / --data)",
                self.data.preset,
                crate::render::BUILTIN_PRESETS.join(", ")
            );
        }
        if self.data.spp.is_empty() || self.data.spp.contains(&0) {
            bail!("data.spp = {:?} must be a non-empty list of positive sample counts", self.data.spp);
        }
        Ok(())
    }

    /// Does training need the reference's albedo and normal (a feature prefilter with its
    /// own loss)?
    pub fn trains_prefilter_towards_references(&self) -> bool {
        self.model.feature_prefilter.is_some() && self.train.prefilter_loss_weight > 0.0
    }

    /// The method's name in tables (DESIGN §1).
    pub fn method_name(&self) -> String {
        let m = &self.model;
        match (m.method, m.user_decomposition) {
            (MethodKind::Kpal, UserDecomposition::None) => "KPAL-C".into(),
            (MethodKind::Kpal, UserDecomposition::DiffuseSpecular) => "KPAL-DS".into(),
            (MethodKind::Kpal, UserDecomposition::DirectIndirect) => "KPAL-DI".into(),
            (MethodKind::Ours, UserDecomposition::None) => format!("Ours-C{}", m.components),
            (MethodKind::Ours, UserDecomposition::DiffuseSpecular) => format!("Ours-DS-C{}", m.components),
            (MethodKind::Ours, UserDecomposition::DirectIndirect) => format!("Ours-DI-C{}", m.components),
            (MethodKind::Sld, _) => format!(
                "S-LD-C{}{}",
                m.components,
                if m.sld_variant == SldVariant::Original { " (original)" } else { "" }
            ),
        }
    }
}

fn validate_model(m: &ModelConfig) -> Result<()> {
    match m.method {
        MethodKind::Kpal => {
            let want = if m.user_decomposition == UserDecomposition::None { 1 } else { 2 };
            if m.components != want {
                bail!(
                    "model.components = {} but method \"kpal\" with user_decomposition = {:?} has {want} \
                     component(s); set model.components = {want}",
                    m.components,
                    m.user_decomposition
                );
            }
        }
        MethodKind::Ours => {
            if m.components < 2 {
                bail!(
                    "model.components = {} but method \"ours\" needs K >= 2 (use method = \"kpal\" for K = 1)",
                    m.components
                );
            }
        }
        MethodKind::Sld => {
            if m.components < 1 {
                bail!("model.components = 0: S-LD needs at least one layer");
            }
            if m.user_decomposition != UserDecomposition::None {
                bail!("model.user_decomposition must be \"none\" for method = \"sld\"");
            }
        }
    }
    if m.components > 64 {
        bail!("model.components = {} is too large (at most 64)", m.components);
    }
    if m.width == 0 || m.width > 1024 {
        bail!("model.width = {} must be in 1..=1024", m.width);
    }
    if m.kernel_size % 2 == 0 || m.kernel_size == 0 || m.kernel_size > 21 {
        bail!("model.kernel_size = {} must be odd, in 1..=21 (paper: 5)", m.kernel_size);
    }
    if !(m.mask_gain > 0.0 && m.mask_gain.is_finite()) {
        bail!(
            "model.mask_gain = {} must be a positive number (1: the supplemental's mask)",
            m.mask_gain
        );
    }
    if !(1..=3).contains(&m.kernel_scales) {
        bail!("model.kernel_scales = {} must be 1, 2 or 3 (paper: 3)", m.kernel_scales);
    }
    if m.method == MethodKind::Sld && (m.normalize_exposure || m.firefly_clamp.is_some()) {
        bail!("model.normalize_exposure and model.firefly_clamp are for the pixel methods (kpal, ours); remove them for method = \"sld\"");
    }
    if m.method == MethodKind::Sld && m.demodulate_albedo {
        bail!("model.demodulate_albedo is for the pixel methods (kpal, ours); S-LD splats every sample's radiance: remove it for method = \"sld\"");
    }
    if m.demodulation_blend && !m.demodulate_albedo {
        bail!("model.demodulation_blend blends the albedo-demodulated filtering with the plain one: set model.demodulate_albedo = true with it, or remove it");
    }
    if let Some(p) = m.feature_prefilter {
        validate_prefilter(m.method, &p)?;
    }
    if let Some(tau) = m.firefly_clamp {
        if !(tau > 1.0 && tau.is_finite()) {
            bail!("model.firefly_clamp = {tau} must be a number > 1 (a pixel is clamped above tau times its neighbourhood's mean luminance; 16 is a gentle clamp), or absent for none");
        }
    }
    Ok(())
}

fn validate_prefilter(method: MethodKind, p: &PrefilterConfig) -> Result<()> {
    if method == MethodKind::Sld {
        bail!("model.feature_prefilter is for the pixel methods (kpal, ours); S-LD reads every sample's features: remove it for method = \"sld\"");
    }
    if p.width == 0 || p.width > 1024 {
        bail!("model.feature_prefilter.width = {} must be in 1..=1024", p.width);
    }
    if p.kernel_size % 2 == 0 || p.kernel_size > 21 {
        bail!("model.feature_prefilter.kernel_size = {} must be odd, in 1..=21", p.kernel_size);
    }
    if !(1..=3).contains(&p.kernel_scales) {
        bail!("model.feature_prefilter.kernel_scales = {} must be 1, 2 or 3", p.kernel_scales);
    }
    if p.kernel_size == 1 && p.kernel_scales == 1 {
        bail!("model.feature_prefilter with kernel_size = 1 and kernel_scales = 1 is the identity and cannot learn; use kernel_size = 5");
    }
    Ok(())
}

fn validate_train(t: &TrainConfig) -> Result<()> {
    if t.steps == 0 {
        bail!("train.steps must be >= 1");
    }
    if t.batch_size == 0 {
        bail!("train.batch_size must be >= 1");
    }
    if t.patch_size < 8 || t.patch_size % 4 != 0 {
        bail!("train.patch_size = {} must be a multiple of 4 and >= 8", t.patch_size);
    }
    if !(t.learning_rate > 0.0 && t.learning_rate.is_finite()) {
        bail!("train.learning_rate = {} must be a positive number", t.learning_rate);
    }
    match &t.schedule {
        Schedule::Step { at, factor } => {
            if at.iter().any(|a| !(0.0..=1.0).contains(a)) {
                bail!("train.schedule.at = {at:?}: every entry must be a fraction of training in [0, 1]");
            }
            if !(*factor > 0.0) {
                bail!("train.schedule.factor = {factor} must be > 0");
            }
        }
        Schedule::Halve { every } => {
            if *every == 0 {
                bail!("train.schedule.every must be >= 1");
            }
        }
        Schedule::Constant => {}
    }
    if t.variance_penalty.weight < 0.0 {
        bail!("train.variance_penalty.weight must be >= 0");
    }
    if let Some(m) = t.max_minutes {
        if !(m > 0.0 && m.is_finite()) {
            bail!("train.max_minutes = {m} must be a positive number of minutes");
        }
    }
    if !(0.0..1.0).contains(&t.feature_dropout) {
        bail!(
            "train.feature_dropout = {} must be in [0, 1): the probability that an example's albedo, normal or depth is zeroed (0.2 is a usual value; 0 for none)",
            t.feature_dropout
        );
    }
    if !(0.0..1.0).contains(&t.specular_albedo_zero) {
        bail!(
            "train.specular_albedo_zero = {} must be in [0, 1): the probability that an example's albedo is zeroed on specular surfaces (0.3 is a usual value; 0 for none)",
            t.specular_albedo_zero
        );
    }
    if !(t.prefilter_loss_weight >= 0.0 && t.prefilter_loss_weight.is_finite()) {
        bail!(
            "train.prefilter_loss_weight = {} must be a number >= 0 (1, the default, adds the feature prefilter's L1 loss as it is; 0 trains it through the image loss alone)",
            t.prefilter_loss_weight
        );
    }
    if t.validate_every == 0 || t.checkpoint_every == 0 {
        bail!("train.validate_every and train.checkpoint_every must be >= 1");
    }
    for (key, v) in [
        ("train.grad_clip_norm", t.grad_clip_norm),
        ("train.grad_clip_value", t.grad_clip_value),
    ] {
        if let Some(v) = v {
            if !(v > 0.0) {
                bail!("{key} = {v} must be > 0 (omit it to disable clipping)");
            }
        }
    }
    Ok(())
}

/// Apply one `section.key=value` override to the TOML table. The value is parsed as a TOML
/// value (`2`, `1e-4`, `[2, 4]`, `"x"`); anything that does not parse is taken as a string.
fn apply_set(table: &mut toml::Table, set: &str) -> Result<()> {
    let Some((key, value)) = set.split_once('=') else {
        bail!("--set {set}: expected section.key=value (e.g. --set train.steps=2)");
    };
    let key = key.trim();
    let parts: Vec<&str> = key.split('.').collect();
    if parts.len() < 2 || parts.iter().any(|p| p.is_empty()) {
        bail!("--set {set}: the key must be section.key (sections: model, train, data, inference)");
    }
    let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("v = {}", value.trim()))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.trim().to_string()));
    let mut cur = table;
    for p in &parts[..parts.len() - 1] {
        let entry = cur.entry(p.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cur = match entry {
            toml::Value::Table(t) => t,
            _ => bail!("--set {set}: {p} is not a section"),
        };
    }
    let last = parts[parts.len() - 1];
    if last == "kind" && parts.len() >= 2 && parts[parts.len() - 2] == "schedule" {
        // A new schedule kind starts a new schedule table: the old kind's keys (`at`, `factor`,
        // `every`) would not fit it. Its own keys follow in further --set flags.
        cur.clear();
    }
    cur.insert(last.to_string(), parsed);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = "[model]\nmethod = \"ours\"\ncomponents = 4\nwidth = 8\n[train]\nsteps = 10\npatch_size = 16\n";

    #[test]
    fn loads_and_overrides() {
        let c = Config::from_str_with(BASE, "t.toml", &["train.steps=2".into(), "data.spp=[4, 8]".into()]).unwrap();
        assert_eq!(c.train.steps, 2);
        assert_eq!(c.data.spp, vec![4, 8]);
        assert_eq!(c.method_name(), "Ours-C4");
        let again = Config::from_str_with(&c.to_toml(), "round", &[]).unwrap();
        assert_eq!(again, c);
    }

    #[test]
    fn unknown_key_names_key_and_file() {
        let e = Config::from_str_with(&format!("{BASE}stepz = 3\n"), "my.toml", &[]).unwrap_err();
        let s = format!("{e:#}");
        assert!(s.contains("my.toml") && s.contains("stepz"), "{s}");
        let e = Config::from_str_with(BASE, "my.toml", &["train.bogus=1".into()]).unwrap_err();
        assert!(format!("{e:#}").contains("bogus"));
    }

    #[test]
    fn wrong_type_and_bad_value() {
        let e = Config::from_str_with(&BASE.replace("steps = 10", "steps = \"ten\""), "my.toml", &[]).unwrap_err();
        let s = format!("{e:#}");
        assert!(s.contains("my.toml") && s.contains("steps"), "{s}");
        let e = Config::from_str_with(BASE, "my.toml", &["model.method=\"unet\"".into()]).unwrap_err();
        let s = format!("{e:#}");
        assert!(s.contains("kpal") && s.contains("ours"), "allowed values listed: {s}");
        let e = Config::from_str_with(BASE, "my.toml", &["train.patch_size=18".into()]).unwrap_err();
        assert!(format!("{e:#}").contains("patch_size"));
    }

    #[test]
    fn input_transform_keys() {
        let c = Config::from_str_with(BASE, "t.toml", &[]).unwrap();
        assert!(!c.model.normalize_exposure && c.model.firefly_clamp.is_none(), "off unless set");
        let c = Config::from_str_with(
            BASE,
            "t.toml",
            &["model.normalize_exposure=true".into(), "model.firefly_clamp=16".into()],
        )
        .unwrap();
        assert!(c.model.normalize_exposure && c.model.firefly_clamp == Some(16.0));
        for bad in ["0.5", "1", "inf"] {
            let e = Config::from_str_with(BASE, "t.toml", &[format!("model.firefly_clamp={bad}")]).unwrap_err();
            assert!(format!("{e:#}").contains("model.firefly_clamp"), "{bad}: {e:#}");
        }
        let sld = BASE.replace("method = \"ours\"", "method = \"sld\"");
        let e = Config::from_str_with(&sld, "t.toml", &["model.normalize_exposure=true".into()]).unwrap_err();
        assert!(format!("{e:#}").contains("pixel methods"), "{e:#}");
    }

    #[test]
    fn feature_augmentation_keys() {
        let c = Config::from_str_with(BASE, "t.toml", &[]).unwrap();
        assert!(c.train.feature_dropout == 0.0 && !c.train.rotate_normals && c.train.init_from.is_none());
        assert!(!c.to_toml().contains("feature_dropout"), "defaults stay out of a written config");
        let c = Config::from_str_with(
            BASE,
            "t.toml",
            &[
                "train.feature_dropout=0.2".into(),
                "train.rotate_normals=true".into(),
                "train.init_from=\"runs/a\"".into(),
                "train.specular_albedo_zero=0.3".into(),
            ],
        )
        .unwrap();
        assert!(c.train.feature_dropout == 0.2 && c.train.rotate_normals && c.train.specular_albedo_zero == 0.3);
        assert_eq!(c.train.init_from.as_deref(), Some(std::path::Path::new("runs/a")));
        assert_eq!(Config::from_str_with(&c.to_toml(), "round", &[]).unwrap(), c);
        for key in ["train.feature_dropout", "train.specular_albedo_zero"] {
            for bad in ["1", "-0.1", "nan", "1.5"] {
                let e = Config::from_str_with(BASE, "t.toml", &[format!("{key}={bad}")]).unwrap_err();
                assert!(format!("{e:#}").contains(key), "{bad}: {e:#}");
            }
            let sld = BASE.replace("method = \"ours\"", "method = \"sld\"");
            let e = Config::from_str_with(&sld, "t.toml", &[format!("{key}=0.1")]).unwrap_err();
            assert!(
                format!("{e:#}").contains("pixel methods") && format!("{e:#}").contains(key),
                "{e:#}"
            );
        }
    }

    #[test]
    fn demodulate_albedo_key() {
        let c = Config::from_str_with(BASE, "t.toml", &[]).unwrap();
        assert!(!c.model.demodulate_albedo);
        assert!(!c.to_toml().contains("demodulate"), "the default stays out of a written config");
        let c = Config::from_str_with(BASE, "t.toml", &["model.demodulate_albedo=true".into()]).unwrap();
        assert!(c.model.demodulate_albedo);
        assert_eq!(Config::from_str_with(&c.to_toml(), "round", &[]).unwrap(), c);
        let sld = BASE.replace("method = \"ours\"", "method = \"sld\"");
        assert_ne!(sld, BASE, "BASE names its method");
        let e = Config::from_str_with(&sld, "t.toml", &["model.demodulate_albedo=true".into()]).unwrap_err();
        assert!(format!("{e:#}").contains("model.demodulate_albedo"), "{e:#}");
        // The blend needs demodulation to blend with.
        let blend = ["model.demodulate_albedo=true".into(), "model.demodulation_blend=true".into()];
        let c = Config::from_str_with(BASE, "t.toml", &blend).unwrap();
        assert!(c.model.demodulation_blend);
        assert_eq!(Config::from_str_with(&c.to_toml(), "round", &[]).unwrap(), c);
        let e = Config::from_str_with(BASE, "t.toml", &blend[1..]).unwrap_err();
        let e = format!("{e:#}");
        assert!(
            e.contains("model.demodulation_blend") && e.contains("model.demodulate_albedo = true"),
            "{e}"
        );
    }

    #[test]
    fn feature_prefilter_keys() {
        let c = Config::from_str_with(BASE, "t.toml", &[]).unwrap();
        assert!(c.model.feature_prefilter.is_none() && c.train.prefilter_loss_weight == 1.0);
        let text = c.to_toml();
        assert!(!text.contains("prefilter"), "defaults stay out of a written config: {text}");
        let pf = "model.feature_prefilter={ width = 8, kernel_size = 5, kernel_scales = 2 }";
        let c = Config::from_str_with(BASE, "t.toml", &[pf.into(), "train.prefilter_loss_weight=0.5".into()]).unwrap();
        let want = PrefilterConfig {
            width: 8,
            kernel_size: 5,
            kernel_scales: 2,
        };
        assert_eq!(c.model.feature_prefilter, Some(want));
        assert_eq!(c.train.prefilter_loss_weight, 0.5);
        assert_eq!(Config::from_str_with(&c.to_toml(), "round", &[]).unwrap(), c);
        for (bad, key) in [
            ("{ width = 0, kernel_size = 5, kernel_scales = 2 }", "model.feature_prefilter.width"),
            (
                "{ width = 8, kernel_size = 4, kernel_scales = 2 }",
                "model.feature_prefilter.kernel_size",
            ),
            (
                "{ width = 8, kernel_size = 5, kernel_scales = 4 }",
                "model.feature_prefilter.kernel_scales",
            ),
        ] {
            let e = Config::from_str_with(BASE, "t.toml", &[format!("model.feature_prefilter={bad}")]).unwrap_err();
            assert!(format!("{e:#}").contains(key), "{bad}: {e:#}");
        }
        let e = Config::from_str_with(BASE, "t.toml", &["model.feature_prefilter={ width = 8 }".into()]).unwrap_err();
        assert!(format!("{e:#}").contains("kernel_size"), "a missing key is named: {e:#}");
        for bad in ["-1", "nan"] {
            let e = Config::from_str_with(BASE, "t.toml", &[format!("train.prefilter_loss_weight={bad}")]).unwrap_err();
            assert!(format!("{e:#}").contains("train.prefilter_loss_weight"), "{bad}: {e:#}");
        }
        let sld = BASE.replace("method = \"ours\"", "method = \"sld\"");
        let e = Config::from_str_with(&sld, "t.toml", &[pf.into()]).unwrap_err();
        assert!(
            format!("{e:#}").contains("model.feature_prefilter is for the pixel methods"),
            "{e:#}"
        );
        let e = Config::from_str_with(BASE, "t.toml", &["train.prefilter_loss_weight=2".into()]).unwrap_err();
        assert!(format!("{e:#}").contains("no feature prefilter"), "{e:#}");
        let identity = "model.feature_prefilter={ width = 8, kernel_size = 1, kernel_scales = 1 }";
        let e = Config::from_str_with(BASE, "t.toml", &[identity.into()]).unwrap_err();
        assert!(format!("{e:#}").contains("identity"), "{e:#}");
        let c = Config::from_str_with(BASE, "t.toml", &[pf.into(), "train.prefilter_loss_weight=0".into()]).unwrap();
        assert!(!c.trains_prefilter_towards_references());
    }
}
