//! The one place that builds indicatif progress bars. Bars are hidden when stderr is not a
//! terminal (CI logs, tests), so output stays clean there.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;

/// A bar over `len` units of work with a message slot for live figures.
pub fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    if !std::io::stderr().is_terminal() {
        pb.set_draw_target(ProgressDrawTarget::hidden());
    }
    pb.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {per_sec} eta {eta} {msg}")
            .expect("static template")
            .progress_chars("=> "),
    );
    pb.set_prefix(what.to_string());
    pb
}

/// Print a line above the bar, or to stderr when the bar is hidden (logs, `nohup`): messages
/// are never lost with the bar.
pub fn say(pb: &ProgressBar, msg: impl AsRef<str>) {
    if pb.is_hidden() {
        eprintln!("{}", msg.as_ref());
    } else {
        pb.println(msg.as_ref());
    }
}

/// A one-line progress report for logs: "12/296 scenes, 41% of the work, 3.10 M paths/s,
/// eta 14 min 3 s".
pub fn eta_line(pb: &ProgressBar, done: usize, total: usize, what: &str, unit: &str) -> String {
    let frac = pb.position() as f64 / pb.length().unwrap_or(1).max(1) as f64;
    let eta = pb.eta().as_secs();
    format!(
        "{done}/{total} {what}, {:.0}% of the work, {:.2} M {unit}/s, eta {} min {} s",
        frac * 100.0,
        pb.per_sec() / 1e6,
        eta / 60,
        eta % 60
    )
}
