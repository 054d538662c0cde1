//! Timing shared by the kernel benchmarks (`#[path]`-included: not an example of its own).

/// The median of `v`.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median seconds of 7 runs of `f` after one warm-up run.
pub fn median_of_7(f: &mut dyn FnMut()) -> f64 {
    f();
    median(
        (0..7)
            .map(|_| {
                let t = std::time::Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect(),
    )
}
