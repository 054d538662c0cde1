//! The training loop's state and its parts: start or resume, one step, validation (with the
//! health line and the time budget's planning), the log, when to stop, checkpoints.

use super::budget::{self, planned, Clocks};
use super::schedule::{learning_rate, penalty_weight};
use super::step::{batch_part, split_even, train_step};
use super::validate::validate;
use super::{health, log::plot_log, Data, TrainArgs, TrainReport};
use crate::config::Config;
use crate::data::inputs::Render;
use crate::io::frame::Frame;
use crate::model::Denoiser;
use crate::run_dir::{self, LogRow, TrainState};
use anyhow::{bail, Context, Result};
use burn::optim::ModuleOptimizer;
use burn::prelude::*;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Why a run stopped before `train.steps`.
pub type Stop = Option<&'static str>;

/// A run in training.
pub struct Trainer<'a> {
    cfg: &'a Config,
    run: PathBuf,
    data: &'a Data,
    val_set: Vec<(&'a Render, &'a Frame)>,
    /// The training devices (autodiff); the first holds the model.
    devices: Vec<Device>,
    eval_device: Device,
    /// Taken by each optimizer step and put back (Adam updates the weights in place).
    model: Option<Denoiser>,
    optim: ModuleOptimizer,
    state: TrainState,
    rows: Vec<LogRow>,
    /// `--until`, within `train.steps`.
    until: usize,
    start_step: usize,
    noisy_val: f64,
    last_val: Option<f64>,
    /// The configured loss summed over the steps since the last log row, and their count.
    loss_acc: (f64, usize),
    /// The learning rate and penalty weight of the last step.
    rates: (f64, f64),
    stopped: Stop,
    interrupt: Arc<AtomicBool>,
    clocks: Clocks,
    pb: indicatif::ProgressBar,
}

impl<'a> Trainer<'a> {
    /// A new model, or the resumed run's weights, optimizer state and counters.
    /// `init`: weights to start a new run from (`train.init_from`, resolved by [`init_weights`]).
    pub fn start(
        args: &TrainArgs,
        cfg: &'a Config,
        data: &'a Data,
        resumed: Option<TrainState>,
        init: Option<&InitWeights>,
    ) -> Result<Trainer<'a>> {
        let run = args.out.clone();
        let device = args.device.clone().autodiff();
        let devices: Vec<Device> = std::iter::once(device.clone())
            .chain(args.extra_devices.iter().map(|d| d.clone().autodiff()))
            .collect();
        let mut model = Denoiser::new_seeded(&cfg.model, &device, cfg.train.seed)?;
        // Clipping is done by `clip_gradients` (value, then global norm, as S-LD's training
        // code), not by Burn's per-parameter clipping.
        let mut optim = super::adam::optimizer();
        let mut state = TrainState::default();
        if let Some(init) = init {
            model = init.load_into(model)?;
        }
        if let Some(s) = resumed {
            let dir = run.join(&s.dir);
            model = model.load_weights(&dir.join("model.bpk"))?;
            optim = optim
                .load(dir.join("optim.bpk"))
                .map_err(|e| anyhow::anyhow!("{}: cannot load optimizer state: {e:?}", dir.display()))?;
            eprintln!("resuming {} at step {}", run.display(), s.step);
            state = s;
            state.stopped = None;
        }
        let rows = run_dir::read_log(&run.join("log.csv"), state.step)?;
        let val_set = data.val.validation_set(cfg.data.val_spp);
        let noisy_val = validate(&model.valid(), &val_set, &args.device)?.noisy_smape;
        let until = args.until.unwrap_or(cfg.train.steps).min(cfg.train.steps);
        let pb = crate::progress::bar((until.min(planned(cfg, &state)).saturating_sub(state.step)) as u64, "train");
        if args.quiet {
            pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
        }
        let interrupt = super::interrupt_flag();
        interrupt.store(false, Ordering::SeqCst);
        Ok(Trainer {
            cfg,
            run,
            data,
            val_set,
            devices,
            eval_device: args.device.clone(),
            model: Some(model),
            optim,
            start_step: state.step,
            clocks: Clocks::start(&state),
            state,
            rows,
            until,
            noisy_val,
            last_val: None,
            loss_acc: (0.0, 0),
            rates: (0.0, 0.0),
            stopped: None,
            interrupt,
            pb,
        })
    }

    fn model(&self) -> &Denoiser {
        self.model.as_ref().expect("internal: the model is back after each step")
    }

    /// The step this session ends at: `--until`, or the planned count.
    fn end(&self) -> usize {
        self.until.min(planned(self.cfg, &self.state))
    }

    pub fn done(&self) -> bool {
        self.state.step >= self.end()
    }

    /// One optimizer step on the batch of the current step.
    pub fn step(&mut self) -> Result<()> {
        let cfg = self.cfg;
        // The schedule runs over the planned steps (the time budget's count, if any).
        let mut step_cfg = cfg.clone();
        step_cfg.train.steps = planned(cfg, &self.state);
        let step = self.state.step;
        let (lr, pw) = (learning_rate(&step_cfg, step), penalty_weight(cfg, step));
        self.rates = (lr, pw);
        let (inputs, targets) = self.data.train.examples(cfg, step);
        let model = self.model.take().expect("internal: the model is back after each step");
        let mut parts = Vec::with_capacity(self.devices.len());
        for (range, dev) in split_even(inputs.len(), self.devices.len()).into_iter().zip(&self.devices) {
            if range.is_empty() {
                continue;
            }
            let weight = range.len() as f64 / inputs.len() as f64;
            let features = cfg.trains_prefilter_towards_references();
            match batch_part(&model, &inputs[range.clone()], &targets[range], weight, features, dev) {
                Ok(part) => parts.push(part),
                Err(e) => {
                    self.model = Some(model);
                    return Err(e);
                }
            }
        }
        let (next, loss) = train_step(model, &mut self.optim, parts, cfg, lr, pw);
        self.model = Some(next);
        match loss {
            Some(l) => {
                self.loss_acc.0 += l as f64;
                self.loss_acc.1 += 1;
            }
            None => {
                self.state.skipped += 1;
                crate::progress::say(
                    &self.pb,
                    format!(
                        "step {step}: non-finite loss or gradient, step skipped (weights untouched; {} so far)",
                        self.state.skipped
                    ),
                );
            }
        }
        self.state.step += 1;
        self.clocks.update(&mut self.state);
        self.pb.inc(1);
        self.pb.set_message(format!(
            "step {} loss {:.4} lr {:.1e}",
            self.state.step,
            loss.unwrap_or(f32::NAN),
            lr
        ));
        Ok(())
    }

    /// Every `validate_every` steps and at the planned end; also when the time budget runs
    /// out before the first validation, so that the run has best weights.
    pub fn validation_due(&self) -> bool {
        let s = &self.state;
        s.step % self.cfg.train.validate_every == 0
            || s.step == planned(self.cfg, s)
            || (s.best_val.is_none() && budget::exhausted(self.cfg, s))
    }

    /// Validate, write the health line, keep the best weights, and (under a time budget) plan
    /// the step count; returns the validation SMAPE.
    pub fn validate(&mut self) -> Result<f64> {
        let model = self.model().valid();
        let validation = validate(&model, &self.val_set, &self.eval_device)?;
        let v = validation.smape;
        let features = validation
            .features
            .map(|f| format!("; prefilter MAE as rendered -> prefiltered: {}", f.summary()))
            .unwrap_or_default();
        if let Some((first, _)) = self.val_set.first() {
            if let Some(line) = health::check(&model, first, &self.eval_device, &self.run, self.state.step)? {
                crate::progress::say(
                    &self.pb,
                    format!("step {}: validation SMAPE {v:.4}{features}; {line}", self.state.step),
                );
            }
        }
        if self.state.best_val.is_none_or(|b| v < b) {
            self.state.best_val = Some(v);
            self.state.best_step = Some(self.state.step);
            let model = self.model.as_ref().expect("internal: the model is back after each step");
            run_dir::state::save_best(&self.run, model, &self.optim, &mut self.state)?;
        }
        self.last_val = Some(v);
        self.plan();
        Ok(v)
    }

    /// Under a time budget the step count is planned at the first validation and re-planned
    /// at later ones while under 70% of the plan (before any decay of the step schedule at
    /// 80%), as the measured speed settles.
    fn plan(&mut self) {
        let s = &self.state;
        if !s.planned_steps.is_none_or(|p| (s.step as f64) < 0.7 * p as f64) {
            return;
        }
        let Some(p) = budget::plan(self.cfg, s) else {
            return;
        };
        if s.planned_steps != Some(p) {
            let t = &self.cfg.train;
            crate::progress::say(
                &self.pb,
                format!(
                    "time budget {:.1} min ({} clock): planning {p} steps",
                    t.max_minutes.unwrap_or(0.0),
                    t.budget_clock.name()
                ),
            );
        }
        self.state.planned_steps = Some(p);
        self.pb.set_length(self.until.min(p).saturating_sub(self.start_step) as u64);
    }

    /// A log row every tenth of `validate_every` and at each validation (then the plot too).
    pub fn log(&mut self, validated: Option<f64>) -> Result<()> {
        let log_every = (self.cfg.train.validate_every / 10).max(1);
        if self.state.step % log_every != 0 && validated.is_none() {
            return Ok(());
        }
        let (sum, n) = self.loss_acc;
        self.rows.push(LogRow {
            step: self.state.step,
            train_loss: if n > 0 { sum / n as f64 } else { f64::NAN },
            val_smape: validated,
            lr: self.rates.0,
            penalty_weight: self.rates.1,
            elapsed_s: self.state.elapsed_s,
        });
        self.loss_acc = (0.0, 0);
        run_dir::write_log(&self.run.join("log.csv"), &self.rows)?;
        if validated.is_some() {
            plot_log(&self.run.join("loss.png"), &self.rows)?;
        }
        Ok(())
    }

    /// Interrupted (SIGINT/SIGTERM), out of time, or at `--until` before `train.steps`.
    pub fn stop_reason(&self) -> Stop {
        let (cfg, s) = (self.cfg, &self.state);
        let end = self.end();
        if self.interrupt.load(Ordering::SeqCst) {
            Some("interrupted")
        } else if budget::exhausted(cfg, s) && s.step < end {
            Some("time budget")
        } else if s.step == end && end < cfg.train.steps {
            Some(if end == self.until && self.until < planned(cfg, s) {
                "until"
            } else {
                "time budget"
            })
        } else {
            None
        }
    }

    /// A checkpoint every `checkpoint_every` steps, at the end, and whenever training stops.
    pub fn checkpoint_if_due(&mut self, stopped: Stop) -> Result<()> {
        self.stopped = stopped;
        let s = &self.state;
        if stopped.is_some() || s.step % self.cfg.train.checkpoint_every == 0 || s.step == self.end() {
            self.state.stopped = stopped.map(str::to_string);
            let model = self.model.as_ref().expect("internal: the model is back after each step");
            run_dir::state::save_checkpoint(&self.run, model, &self.optim, &mut self.state)?;
        }
        Ok(())
    }

    /// The report; an interrupted run is an error that says how to resume.
    pub fn finish(self) -> Result<TrainReport> {
        self.pb.finish_and_clear();
        if self.stopped == Some("interrupted") {
            bail!(
                "interrupted at step {}: checkpoint written; continue with `decompdn train --out {} --resume`",
                self.state.step,
                self.run.display()
            );
        }
        Ok(TrainReport {
            steps: self.state.step,
            final_val: self.last_val,
            noisy_val: self.noisy_val,
            best_val: self.state.best_val,
            skipped: self.state.skipped,
            seconds: self.state.elapsed_s,
            stopped: self.state.stopped.clone(),
        })
    }
}

/// Where a fine-tuned run's first weights come from (`train.init_from`, checked).
pub struct InitWeights {
    /// The best checkpoint of the run named.
    pub path: std::path::PathBuf,
    /// The parts of this config's model that run's lacks (a new `model.feature_prefilter`, a
    /// new `model.demodulation_blend` head): its weights load into everything else.
    pub adds: crate::model::NewParts,
}

impl InitWeights {
    /// `model` with these weights, saying what it starts from (and which parts are new).
    fn load_into(&self, model: Denoiser) -> Result<Denoiser> {
        let context = || format!("train.init_from: loading {}", self.path.display());
        let model = model.load_weights_adding(&self.path, self.adds).with_context(context)?;
        let new: Vec<&str> = [(self.adds.prefilter, "feature prefilter"), (self.adds.blend_head, "blend head")]
            .into_iter()
            .filter_map(|(added, name)| added.then_some(name))
            .collect();
        if new.is_empty() {
            eprintln!("starting from the weights of {}", self.path.display());
        } else {
            let starts = if new.len() == 1 {
                "starts from its init"
            } else {
                "start from their init"
            };
            eprintln!(
                "starting from the weights of {} (a model without the new {}, which {starts})",
                self.path.display(),
                new.join(" and ")
            );
        }
        Ok(model)
    }
}

/// The best checkpoint of the run `train.init_from` names, after checking that its model is
/// this config's (the weights would not fit another) up to `model.demodulate_albedo`, or this
/// config's without its feature prefilter or blend head (parts added to a trained model).
pub(super) fn init_weights(from: &std::path::Path, cfg: &Config) -> Result<InitWeights> {
    let their = from.join("config.toml");
    if !their.exists() {
        bail!(
            "train.init_from = {}: not a run folder (no config.toml); name a folder made by `decompdn train`",
            from.display()
        );
    }
    let theirs = Config::load(&their, &[]).with_context(|| format!("train.init_from = {}", from.display()))?;
    // model.demodulate_albedo changes what the kernels filter, not a weight: a run trained
    // without it starts one with it (and the reverse).
    let weights_of = |m: &crate::config::ModelConfig| crate::config::ModelConfig {
        demodulate_albedo: false,
        ..m.clone()
    };
    let (mine, theirs) = (weights_of(&cfg.model), weights_of(&theirs.model));
    let adds = crate::model::NewParts::possible(&mine)
        .into_iter()
        .find(|new| weights_of(&new.removed_from(&mine)) == theirs);
    let Some(adds) = adds else {
        let (a, b) = (toml_table(&theirs)?, toml_table(&mine)?);
        let keys: Vec<String> = a
            .keys()
            .chain(b.keys())
            .filter(|k| a.get(*k) != b.get(*k))
            .map(|k| format!("model.{k}"))
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect();
        bail!(
            "train.init_from = {}: its model differs from this config's in {}; fine-tuning needs the same [model] section (or the same plus model.feature_prefilter or model.demodulation_blend; model.demodulate_albedo may differ)",
            from.display(),
            keys.join(", ")
        );
    };
    let weights = crate::run_dir::state::best_dir(from).join("model.bpk");
    if !weights.exists() {
        bail!(
            "train.init_from = {}: no best checkpoint ({} missing); train that run until its first validation",
            from.display(),
            weights.display()
        );
    }
    Ok(InitWeights { path: weights, adds })
}

fn toml_table<T: serde::Serialize>(v: &T) -> Result<toml::Table> {
    Ok(toml::Table::try_from(v)?)
}
