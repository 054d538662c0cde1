//! `decompdn train`: one loop for every pixel method (Adam, schedules, variance-penalty
//! schedule, validation, best/last checkpoints, exact resume, CSV log and loss plot).

pub mod budget;
pub mod data;
pub mod health;
pub mod probe;
pub mod session;

use crate::config::{Config, LossKind, Schedule};
use crate::metrics;
use crate::model::{l1_loss, relmse_loss, smape_loss, Denoiser};
use crate::run_dir::{self, LogRow, TrainState};
use anyhow::{bail, Context, Result};
use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use budget::planned;
use data::{resolve_dataset, TrainData};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

pub struct TrainArgs {
    pub config: Config,
    pub data: Option<PathBuf>,
    pub out: PathBuf,
    pub resume: bool,
    /// Stop after this many completed steps (a resumable partial run).
    pub until: Option<usize>,
    pub device: Device,
    /// Further devices for data-parallel training: each step's batch is split evenly over
    /// `device` and these, every replica runs forward and backward on its share, and the
    /// gradients are summed on `device` for one optimizer step. Empty: one device.
    pub extra_devices: Vec<Device>,
    pub quiet: bool,
}

/// Learning rate at `step` (0-based) of `total` steps.
pub fn learning_rate(cfg: &Config, step: usize) -> f64 {
    let t = &cfg.train;
    match &t.schedule {
        Schedule::Constant => t.learning_rate,
        Schedule::Step { at, factor } => {
            let passed = at.iter().filter(|&&f| step as f64 >= f * t.steps as f64).count();
            t.learning_rate * factor.powi(passed as i32)
        }
        Schedule::Halve { every } => t.learning_rate * 0.5f64.powi((step / every) as i32),
    }
}

/// Weight of the variance penalty at `step` (supplemental 2.2: 10 until step 16384, then 0).
pub fn penalty_weight(cfg: &Config, step: usize) -> f64 {
    let p = &cfg.train.variance_penalty;
    if step < p.until_step {
        p.weight
    } else {
        0.0
    }
}

fn loss_fn(kind: LossKind, d: Tensor<4>, r: Tensor<4>) -> Tensor<1> {
    match kind {
        LossKind::Smape => smape_loss(d, r),
        LossKind::Relmse => relmse_loss(d, r),
        LossKind::L1 => l1_loss(d, r),
    }
}

/// Are all gradients of `model` in `grads` finite?
struct FiniteGrads<'a> {
    grads: &'a GradientsParams,
    finite: bool,
}
impl ModuleVisitor for FiniteGrads<'_> {
    fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
        if !self.finite {
            return;
        }
        if let Some(g) = self.grads.get::<D>(p.id) {
            let s: f32 = g.abs().sum().into_scalar();
            if !s.is_finite() {
                self.finite = false;
            }
        }
    }
}

/// One optimizer step over a batch given as parts, each `(inputs, target, weight, device)`,
/// with the weights (each part's share of the batch) summing to 1. The first part's device holds
/// the model; with several parts every other part runs on a replica (`fork`) and its gradients
/// come back to the model's device, where they are summed (Burn's `GradientsAccumulator`).
/// Since the loss is a mean over pixels and the parts are equal-sized image crops, the weighted
/// sum of the parts' losses is the loss of the whole batch: one part or several give the same
/// step up to float rounding (tested). Returns the new model and the configured loss of the
/// batch (without the variance penalty), or None when the step was skipped (non-finite).
pub fn train_step(
    model: Denoiser,
    optim: &mut burn::optim::ModuleOptimizer,
    parts: Vec<(crate::model::Inputs, Tensor<4>, f64, Device)>,
    cfg: &Config,
    lr: f64,
    penalty_weight: f64,
) -> (Denoiser, Option<f32>) {
    let single = parts.len() == 1;
    let main = parts[0].3.clone();
    let mut acc = burn::optim::GradientsAccumulator::<Denoiser>::new();
    let mut total = 0f32;
    for (inputs, target, weight, dev) in parts {
        let replica = if single { model.clone() } else { model.clone().fork(&dev) };
        let out = replica.forward(&inputs);
        let image_loss = loss_fn(cfg.train.loss, out.image.clone(), target).mul_scalar(weight);
        // The logged value is the configured loss alone, comparable across methods and steps;
        // the variance penalty (a regulariser of the first steps) is added for the gradient only.
        let loss_value: f32 = image_loss.clone().into_scalar();
        let mut loss = image_loss;
        if penalty_weight > 0.0 {
            if let Some(p) = replica.penalty(&out) {
                // A non-finite penalty makes the gradients non-finite: the check below skips it.
                loss = loss + p.mul_scalar(penalty_weight * weight);
            }
        }
        if !loss_value.is_finite() {
            return (model, None);
        }
        total += loss_value;
        let grads = GradientsParams::from_grads(loss.backward(), &replica);
        acc.accumulate(&model, if single { grads } else { grads.to_device(&main, &replica) });
    }
    let grads = acc.grads();
    let mut check = FiniteGrads {
        grads: &grads,
        finite: true,
    };
    model.visit(&mut check);
    if !check.finite {
        return (model, None);
    }
    let grads = clip_gradients(&model, grads, cfg.train.grad_clip_value, cfg.train.grad_clip_norm);
    (optim.step(lr, model, grads), Some(total))
}

/// Split `n` examples into `k` contiguous, nearly equal ranges (the first ones one larger).
pub fn split_even(n: usize, k: usize) -> Vec<std::ops::Range<usize>> {
    let (q, r) = (n / k, n % k);
    let mut start = 0;
    (0..k)
        .map(|i| {
            let len = q + usize::from(i < r);
            let range = start..start + len;
            start += len;
            range
        })
        .collect()
}

/// Clip every gradient value to [-value, value], then scale all gradients so that their global
/// L2 norm is at most `norm` (S-LD's training code uses both: 0.25 and 0.001).
pub fn clip_gradients(model: &Denoiser, mut grads: GradientsParams, value: Option<f64>, norm: Option<f64>) -> GradientsParams {
    struct Clip<'a> {
        grads: &'a mut GradientsParams,
        value: Option<f32>,
        scale: Option<f32>,
        sum_sq: f64,
    }
    impl ModuleVisitor for Clip<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            if let Some(mut g) = self.grads.remove::<D>(p.id) {
                if let Some(v) = self.value {
                    g = g.clamp(-v, v);
                }
                if let Some(s) = self.scale {
                    g = g.mul_scalar(s);
                }
                let sq: f32 = g.clone().powi_scalar(2).sum().into_scalar();
                self.sum_sq += sq as f64;
                self.grads.register(p.id, g);
            }
        }
    }
    if value.is_none() && norm.is_none() {
        return grads;
    }
    let mut c = Clip {
        grads: &mut grads,
        value: value.map(|v| v as f32),
        scale: None,
        sum_sq: 0.0,
    };
    model.visit(&mut c);
    if let Some(n) = norm {
        let total = c.sum_sq.sqrt();
        if total > n {
            let mut s = Clip {
                grads: &mut grads,
                value: None,
                scale: Some((n / total) as f32),
                sum_sq: 0.0,
            };
            model.visit(&mut s);
        }
    }
    grads
}

/// Mean SMAPE of the model on whole validation images, and of the noisy inputs.
pub fn validate(
    model: &Denoiser,
    val: &[(&crate::batch::Render, &crate::frame::Frame)],
    cfg: &Config,
    device: &Device,
) -> Result<(f64, f64)> {
    let (mut s, mut n) = (0.0, 0.0);
    for (noisy, reference) in val {
        let out = crate::infer::denoise_frame(model, noisy, cfg.model.user_decomposition, device, None)?.image;
        s += metrics::smape(&out, reference.color());
        n += metrics::smape(noisy.frame.color(), reference.color());
    }
    let k = val.len().max(1) as f64;
    Ok((s / k, n / k))
}

pub struct TrainReport {
    pub steps: usize,
    pub final_val: Option<f64>,
    pub noisy_val: f64,
    pub best_val: Option<f64>,
    pub skipped: usize,
    pub seconds: f64,
    /// Why training stopped before its configured steps, if it did.
    pub stopped: Option<String>,
}

/// Set by SIGINT/SIGTERM: the loop finishes its step, writes a checkpoint and stops.
fn interrupt_flag() -> Arc<AtomicBool> {
    static FLAG: std::sync::OnceLock<Arc<AtomicBool>> = std::sync::OnceLock::new();
    FLAG.get_or_init(|| {
        let flag = Arc::new(AtomicBool::new(false));
        for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            // A second signal while the checkpoint is written ends the process at once (the
            // checkpoint's files are atomic, so the previous one stays loadable).
            let _ = signal_hook::flag::register_conditional_shutdown(sig, 130, Arc::clone(&flag));
            let _ = signal_hook::flag::register(sig, Arc::clone(&flag));
        }
        flag
    })
    .clone()
}

/// The training data of a run, loaded and checked against the config.
struct Data {
    train: TrainData,
    val: TrainData,
}

fn load_data(cfg: &Config, data: Option<&Path>) -> Result<Data> {
    let ds = resolve_dataset(data, cfg)?;
    let mut warnings = Vec::new();
    let sample_based = cfg.model.method == crate::config::MethodKind::Sld;
    let user = cfg.model.user_decomposition;
    let train = TrainData::load(&ds, "train", &cfg.data.spp, None, user, sample_based, &mut warnings)?;
    let val = TrainData::load(&ds, "val", &[cfg.data.val_spp], Some(1), user, sample_based, &mut warnings)?;
    for w in warnings.iter().take(10) {
        eprintln!("warning: {w}");
    }
    if train.min_size() < cfg.train.patch_size {
        bail!(
            "train.patch_size = {} is larger than the smallest training image ({} px); lower it (--set train.patch_size=N, a multiple of 4)",
            cfg.train.patch_size,
            train.min_size()
        );
    }
    Ok(Data { train, val })
}

pub fn train(args: TrainArgs) -> Result<TrainReport> {
    let run = &args.out;
    let session = session::open(run, &args.config, args.data.as_deref(), args.resume)?;
    let cfg = &session.config;
    budget::check_clock(cfg.train.budget_clock)?;
    std::fs::create_dir_all(run).with_context(|| format!("creating {}", run.display()))?;
    // The resolved config first: the run folder is self-contained from its first moment.
    run_dir::write_atomic(&run.join("config.toml"), cfg.to_toml().as_bytes())?;
    let data = load_data(cfg, session.data.as_deref())?;
    let val_set = data.val.validation_set(cfg.data.val_spp);
    let eval_device = args.device.clone();
    let device = args.device.clone().autodiff();
    let devices: Vec<Device> = std::iter::once(device.clone())
        .chain(args.extra_devices.iter().map(|d| d.clone().autodiff()))
        .collect();
    let mut model = Denoiser::new_seeded(&cfg.model, &device, cfg.train.seed)?;
    // Clipping is done by `clip_gradients` (value, then global norm, as S-LD's training code),
    // not by Burn's per-parameter clipping.
    let mut optim = AdamConfig::new().init();
    let mut state = TrainState::default();
    if let Some(s) = session.resumed {
        let dir = run.join(&s.dir);
        model = model.load_weights(&dir.join("model.bpk"))?;
        optim = optim
            .load(dir.join("optim.bpk"))
            .map_err(|e| anyhow::anyhow!("{}: cannot load optimizer state: {e:?}", dir.display()))?;
        eprintln!("resuming {} at step {}", run.display(), s.step);
        state = s;
        state.stopped = None;
    }
    let log_path = run.join("log.csv");
    let mut rows = run_dir::read_log(&log_path, state.step)?;
    let (_, noisy_val) = validate(&model.valid(), &val_set, cfg, &eval_device)?;
    let until = args.until.unwrap_or(cfg.train.steps).min(cfg.train.steps);
    let pb = crate::progress::bar((until.min(planned(cfg, &state)).saturating_sub(state.step)) as u64, "train");
    if args.quiet {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let interrupt = interrupt_flag();
    interrupt.store(false, Ordering::SeqCst);
    let clocks = budget::Clocks::start(&state);
    let start_step = state.step;
    let log_every = (cfg.train.validate_every / 10).max(1);
    let (mut loss_acc, mut loss_n) = (0.0f64, 0usize);
    let mut last_val = None;
    let mut stopped = None;
    while state.step < until.min(planned(cfg, &state)) {
        // The schedule runs over the planned steps (the time budget's count, if any).
        let mut step_cfg = cfg.clone();
        step_cfg.train.steps = planned(cfg, &state);
        let step = state.step;
        let lr = learning_rate(&step_cfg, step);
        let pw = penalty_weight(cfg, step);
        let (inputs, targets) = data.train.examples(cfg, step);
        let mut parts = Vec::with_capacity(devices.len());
        for (range, dev) in split_even(inputs.len(), devices.len()).into_iter().zip(&devices) {
            if range.is_empty() {
                continue;
            }
            let weight = range.len() as f64 / inputs.len() as f64;
            let (batch, target) = data.train.tensors(&inputs[range.clone()], &targets[range], dev)?;
            parts.push((batch, target, weight, dev.clone()));
        }
        let (next, loss_value) = train_step(model, &mut optim, parts, cfg, lr, pw);
        model = next;
        match loss_value {
            Some(l) => {
                loss_acc += l as f64;
                loss_n += 1;
            }
            None => {
                state.skipped += 1;
                crate::progress::say(
                    &pb,
                    format!(
                        "step {step}: non-finite loss or gradient, step skipped (weights untouched; {} so far)",
                        state.skipped
                    ),
                );
            }
        }
        state.step += 1;
        clocks.update(&mut state);
        pb.inc(1);
        pb.set_message(format!(
            "step {} loss {:.4} lr {:.1e}",
            state.step,
            loss_value.unwrap_or(f32::NAN),
            lr
        ));

        let validate_now = state.step % cfg.train.validate_every == 0 || state.step == planned(cfg, &state);
        let mut val = None;
        if validate_now {
            let v = validate_and_keep_best(&model, &optim, &val_set, cfg, &eval_device, run, &mut state, &pb)?;
            val = Some(v);
            last_val = Some(v);
            // Under a time budget the step count is planned at the first validation and
            // re-planned at later ones while under 70% of the plan (before any decay of the
            // step schedule at 80%), as the measured speed settles.
            if state.planned_steps.is_none_or(|p| (state.step as f64) < 0.7 * p as f64) {
                if let Some(p) = budget::plan(cfg, &state) {
                    if state.planned_steps != Some(p) {
                        crate::progress::say(
                            &pb,
                            format!(
                                "time budget {:.1} min ({} clock): planning {p} steps",
                                cfg.train.max_minutes.unwrap_or(0.0),
                                cfg.train.budget_clock.name()
                            ),
                        );
                    }
                    state.planned_steps = Some(p);
                    pb.set_length(until.min(p).saturating_sub(start_step) as u64);
                }
            }
        }
        if state.step % log_every == 0 || validate_now {
            rows.push(LogRow {
                step: state.step,
                train_loss: if loss_n > 0 { loss_acc / loss_n as f64 } else { f64::NAN },
                val_smape: val,
                lr,
                penalty_weight: pw,
                elapsed_s: state.elapsed_s,
            });
            (loss_acc, loss_n) = (0.0, 0);
            run_dir::write_log(&log_path, &rows)?;
            if validate_now {
                plot_log(&run.join("loss.png"), &rows)?;
            }
        }
        let end = until.min(planned(cfg, &state));
        if interrupt.load(Ordering::SeqCst) {
            stopped = Some("interrupted");
        } else if budget::exhausted(cfg, &state) && state.step < end {
            stopped = Some("time budget");
        } else if state.step == end && end < cfg.train.steps {
            stopped = Some(if end == until && until < planned(cfg, &state) {
                "until"
            } else {
                "time budget"
            });
        }
        if stopped.is_some() || state.step % cfg.train.checkpoint_every == 0 || state.step == end {
            state.stopped = stopped.map(str::to_string);
            run_dir::state::save_checkpoint(run, &model, &optim, &mut state)?;
        }
        if stopped.is_some() {
            break;
        }
    }
    pb.finish_and_clear();
    if stopped == Some("interrupted") {
        bail!(
            "interrupted at step {}: checkpoint written; continue with `decompdn train --out {} --resume`",
            state.step,
            run.display()
        );
    }
    Ok(TrainReport {
        steps: state.step,
        final_val: last_val,
        noisy_val,
        best_val: state.best_val,
        skipped: state.skipped,
        seconds: state.elapsed_s,
        stopped: state.stopped.clone(),
    })
}

/// Validate, write the health line, and keep the best weights; returns the validation SMAPE.
#[allow(clippy::too_many_arguments)]
fn validate_and_keep_best(
    model: &Denoiser,
    optim: &burn::optim::ModuleOptimizer,
    val_set: &[(&crate::batch::Render, &crate::frame::Frame)],
    cfg: &Config,
    device: &Device,
    run: &Path,
    state: &mut TrainState,
    pb: &indicatif::ProgressBar,
) -> Result<f64> {
    let (v, _) = validate(&model.valid(), val_set, cfg, device)?;
    if let Some((first, _)) = val_set.first() {
        if let Some(line) = health::check(&model.valid(), first, cfg, device, run, state.step)? {
            crate::progress::say(pb, format!("step {}: validation SMAPE {v:.4}; {line}", state.step));
        }
    }
    if state.best_val.is_none_or(|b| v < b) {
        state.best_val = Some(v);
        state.best_step = Some(state.step);
        run_dir::state::save_best(run, model, optim, state)?;
    }
    Ok(v)
}

/// Training loss (blue, moving average over 5 rows) and validation SMAPE (orange) vs step.
fn plot_log(path: &Path, rows: &[LogRow]) -> Result<()> {
    let train: Vec<(f64, f64)> = rows
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let lo = i.saturating_sub(4);
            let w: Vec<f64> = rows[lo..=i].iter().map(|r| r.train_loss).filter(|v| v.is_finite()).collect();
            (r.step as f64, w.iter().sum::<f64>() / w.len().max(1) as f64)
        })
        .collect();
    let val: Vec<(f64, f64)> = rows.iter().filter_map(|r| r.val_smape.map(|v| (r.step as f64, v))).collect();
    use crate::plot::{plot, Labels, Series, COLORS};
    plot(
        path,
        &[
            Series {
                points: &train,
                color: COLORS[0],
                label: "train loss",
            },
            Series {
                points: &val,
                color: COLORS[1],
                label: "val SMAPE",
            },
        ],
        false,
        &Labels {
            title: "training and validation loss",
            x: "training step",
            y: "SMAPE (log scale)",
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{MethodKind, ModelConfig};

    fn config(sets: &[&str]) -> Config {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        Config::from_str_with(
            "[model]\nmethod = \"ours\"\ncomponents = 2\nwidth = 4\n[train]\nsteps = 100\npatch_size = 16\n",
            "t",
            &sets,
        )
        .unwrap()
    }

    #[test]
    fn batch_splits_evenly() {
        assert_eq!(split_even(8, 2), vec![0..4, 4..8]);
        assert_eq!(split_even(5, 3), vec![0..2, 2..4, 4..5]);
        assert_eq!(split_even(1, 2), vec![0..1, 1..1]);
    }

    #[test]
    fn schedules() {
        let c = config(&["train.learning_rate=1.0"]);
        assert_eq!(learning_rate(&c, 0), 1.0);
        assert_eq!(learning_rate(&c, 79), 1.0);
        assert!((learning_rate(&c, 80) - 0.1).abs() < 1e-12);
        assert!((learning_rate(&c, 95) - 0.01).abs() < 1e-12);
        let c = config(&["train.learning_rate=1.0", "train.schedule={ kind = \"halve\", every = 10 }"]);
        assert_eq!(learning_rate(&c, 9), 1.0);
        assert_eq!(learning_rate(&c, 10), 0.5);
        assert_eq!(learning_rate(&c, 35), 0.125);
        let c = config(&["train.variance_penalty={ weight = 10.0, until_step = 5 }"]);
        assert_eq!((penalty_weight(&c, 4), penalty_weight(&c, 5)), (10.0, 0.0));
    }

    #[test]
    fn non_finite_loss_skips_the_step() {
        struct Collect(Vec<f32>);
        impl ModuleVisitor for Collect {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                self.0.extend(p.val().into_data().convert::<f32>().try_into_vec::<f32>().unwrap());
            }
        }
        let dev = crate::backend::cpu().autodiff();
        let cfg = config(&["model.method=\"kpal\"", "model.components=1"]);
        let model = Denoiser::new(&cfg.model, &dev).unwrap();
        let mut optim = AdamConfig::new().init();
        let mut f = crate::frame::Frame::new(8, 8);
        for b in crate::channels::Buffer::ALL {
            f.buffers.insert(b, vec![0.5; b.channels() * 64]);
        }
        let x = crate::batch::to_inputs(&[&crate::batch::Render::pixels_only(f)], cfg.model.user_decomposition, false, &dev).unwrap();
        let mut before = Collect(Vec::new());
        model.visit(&mut before);
        let nan: Tensor<4> = Tensor::ones([1, 3, 8, 8], &dev).mul_scalar(f32::NAN);
        let (model, loss) = train_step(model, &mut optim, vec![(x.clone(), nan, 1.0, dev.clone())], &cfg, 1e-2, 0.0);
        assert!(loss.is_none(), "NaN target: the step is skipped");
        let mut after = Collect(Vec::new());
        model.visit(&mut after);
        assert_eq!(before.0, after.0, "weights untouched");
        let (model, loss) = train_step(
            model,
            &mut optim,
            vec![(x, Tensor::ones([1, 3, 8, 8], &dev), 1.0, dev.clone())],
            &cfg,
            1e-2,
            0.0,
        );
        assert!(loss.is_some_and(f32::is_finite));
        let mut stepped = Collect(Vec::new());
        model.visit(&mut stepped);
        assert_ne!(before.0, stepped.0, "a finite step changes the weights");
    }

    #[test]
    fn gradient_clipping_by_value_and_norm() {
        struct Stats<'a>(&'a GradientsParams, f32, f64);
        impl ModuleVisitor for Stats<'_> {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                if let Some(g) = self.0.get::<D>(p.id) {
                    let m: f32 = g.clone().abs().max().into_scalar();
                    let s: f32 = g.powi_scalar(2).sum().into_scalar();
                    self.1 = self.1.max(m);
                    self.2 += s as f64;
                }
            }
        }
        let dev = crate::backend::cpu().autodiff();
        let cfg = ModelConfig {
            method: MethodKind::Kpal,
            components: 1,
            width: 4,
            ..Default::default()
        };
        let model = Denoiser::new(&cfg, &dev).unwrap();
        let grads_of = || {
            let r = crate::batch::Render::pixels_only({
                let mut f = crate::frame::Frame::new(8, 8);
                for b in crate::channels::Buffer::ALL {
                    f.buffers.insert(b, (0..b.channels() * 64).map(|i| (i % 7) as f32 * 0.3).collect());
                }
                f
            });
            let x = crate::batch::to_inputs(&[&r], cfg.user_decomposition, false, &dev).unwrap();
            let loss = smape_loss(model.forward(&x).image, Tensor::ones([1, 3, 8, 8], &dev));
            GradientsParams::from_grads(loss.backward(), &model)
        };
        let g = clip_gradients(&model, grads_of(), Some(1e-4), None);
        let mut s = Stats(&g, 0.0, 0.0);
        model.visit(&mut s);
        assert!(s.1 <= 1e-4 + 1e-9 && s.1 > 0.0, "max |g| {}", s.1);
        let g = clip_gradients(&model, grads_of(), None, Some(1e-3));
        let mut s = Stats(&g, 0.0, 0.0);
        model.visit(&mut s);
        assert!((s.2.sqrt() - 1e-3).abs() < 1e-6, "norm {}", s.2.sqrt());
    }
}
