//! The learning-rate schedule and the variance penalty's schedule.

use crate::config::{Config, Schedule};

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

#[cfg(test)]
mod tests {
    use super::*;

    use crate::train::test_config as config;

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
}
