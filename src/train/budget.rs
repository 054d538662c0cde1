//! The time budget of a run (`train.max_minutes`, measured on `train.budget_clock`): how much
//! of it is spent, and the step count that fits in it.

use crate::config::{BudgetClock, Config};
use crate::run_dir::TrainState;

/// This process's CPU time (user + system, all threads) in seconds.
#[cfg(unix)]
pub fn process_cpu_seconds() -> f64 {
    // SAFETY: getrusage writes into the zeroed struct we own; RUSAGE_SELF is always valid.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) } != 0 {
        return 0.0;
    }
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(u.ru_utime) + tv(u.ru_stime)
}

/// Not measured off unix: `train.budget_clock = "cpu"` is refused there (see `check_clock`).
#[cfg(not(unix))]
pub fn process_cpu_seconds() -> f64 {
    0.0
}

/// Whether this platform can measure `clock`; the message names the key to change.
pub fn check_clock(clock: BudgetClock) -> anyhow::Result<()> {
    if clock == BudgetClock::Cpu && !cfg!(unix) {
        anyhow::bail!("train.budget_clock = \"cpu\" needs a unix system here; use \"wall\"");
    }
    Ok(())
}

/// Seconds of the budget spent so far, on the configured clock.
pub fn spent(cfg: &Config, state: &TrainState) -> f64 {
    match cfg.train.budget_clock {
        BudgetClock::Wall => state.elapsed_s,
        BudgetClock::Cpu => state.cpu_s,
    }
}

/// The budget in seconds, if there is one.
pub fn limit(cfg: &Config) -> Option<f64> {
    cfg.train.max_minutes.map(|m| m * 60.0)
}

/// Whether the budget is spent.
pub fn exhausted(cfg: &Config, state: &TrainState) -> bool {
    limit(cfg).is_some_and(|b| spent(cfg, state) >= b)
}

/// Under a time budget, the step count that fits from the speed so far (the spent time over
/// `step` steps, validations included), keeping 3% in reserve; within [step, train.steps].
pub fn plan(cfg: &Config, state: &TrainState) -> Option<usize> {
    let budget = limit(cfg)?;
    let per_step = spent(cfg, state) / state.step.max(1) as f64;
    let fit = ((budget * 0.97) / per_step.max(1e-9)).floor() as usize;
    Some(fit.clamp(state.step, cfg.train.steps))
}

/// The step count a run plans for: `train.steps`, or under a time budget the count fixed at
/// the first validation (recorded in last.json as `planned_steps`).
pub fn planned(cfg: &Config, state: &TrainState) -> usize {
    state.planned_steps.unwrap_or(cfg.train.steps).min(cfg.train.steps)
}

/// Tracks both clocks from the start (or resumption) of a session.
pub struct Clocks {
    wall: std::time::Instant,
    cpu: f64,
    base_wall: f64,
    base_cpu: f64,
}

impl Clocks {
    pub fn start(state: &TrainState) -> Clocks {
        Clocks {
            wall: std::time::Instant::now(),
            cpu: process_cpu_seconds(),
            base_wall: state.elapsed_s,
            base_cpu: state.cpu_s,
        }
    }

    /// Write the time spent so far (this session plus earlier ones) into `state`.
    pub fn update(&self, state: &mut TrainState) {
        state.elapsed_s = self.base_wall + self.wall.elapsed().as_secs_f64();
        state.cpu_s = self.base_cpu + (process_cpu_seconds() - self.cpu).max(0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(clock: BudgetClock) -> Config {
        let mut c = Config::from_str_with(
            "[model]\nmethod = \"kpal\"\ncomponents = 1\nwidth = 4\n[train]\nsteps = 1000\npatch_size = 8\nmax_minutes = 1.0\n",
            "t.toml",
            &[],
        )
        .unwrap();
        c.train.budget_clock = clock;
        c
    }

    #[test]
    fn plan_uses_the_configured_clock() {
        // 10 steps: 6 s of wall time but 3 s of CPU time (the process waited for a core).
        let state = TrainState {
            step: 10,
            elapsed_s: 6.0,
            cpu_s: 3.0,
            ..Default::default()
        };
        // 60 s * 0.97 / 0.6 s per step = 97 steps on the wall clock, 194 on the CPU clock.
        assert_eq!(plan(&cfg(BudgetClock::Wall), &state), Some(97));
        assert_eq!(plan(&cfg(BudgetClock::Cpu), &state), Some(194));
        let spent_wall = TrainState {
            step: 10,
            elapsed_s: 61.0,
            cpu_s: 30.0,
            ..Default::default()
        };
        assert!(exhausted(&cfg(BudgetClock::Wall), &spent_wall));
        assert!(!exhausted(&cfg(BudgetClock::Cpu), &spent_wall));
    }

    #[cfg(unix)]
    #[test]
    fn cpu_clock_advances_with_work() {
        let state = TrainState::default();
        let clocks = Clocks::start(&state);
        let mut x = 0.0f64;
        for i in 0..30_000_000u64 {
            x += (i as f64).sqrt();
        }
        std::hint::black_box(x);
        let mut s = state.clone();
        clocks.update(&mut s);
        assert!(s.cpu_s > 0.0, "CPU time did not advance: {}", s.cpu_s);
        assert!(s.elapsed_s > 0.0);
    }
}
