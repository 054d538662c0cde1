//! decompdn: Deep Compositional Denoising (Zhang et al., EGSR 2021) and its baselines, in Burn.

// The API documentation is the maintainers': `cargo doc --no-deps --document-private-items`
// (as `.ci/run` builds it, warnings denied), where the public items' links to private ones
// resolve.
#![allow(rustdoc::private_intra_doc_links)]

// The pipeline, bottom up: a module imports only from modules listed before its own, never from
// a later one (scripts/import_cycles.py checks it).
// Base: devices and tensor helpers, progress bars, image metrics, the seeded RNG.
pub mod backend;
pub mod metrics;
pub mod progress;
pub mod rng;
// Files: channel names, EXR, frames, dataset folders, PNG, plots.
pub mod io;
// The built-in path tracer and its dataset presets.
pub mod render;
// The run config (model, train, data sections).
pub mod config;
// Frames to network inputs: the input transform, the per-method buffers, training batches.
pub mod data;
// The CPU kernels (convolution, kernel application, resampling) on burn-flex.
pub mod ops;
// The networks: the decomposition tree, KPAL, S-LD, losses, FLOPs.
pub mod model;
// The run-folder format: config, checkpoints, logs, shipped models.
pub mod run_dir;
// Denoising a frame: learned (whole-frame and tiled), classical, OIDN; a file in, a file out.
pub mod infer;
// Training and evaluation.
pub mod eval;
pub mod train;
// The command line, one file per command.
pub mod cli;

/// See Cargo.toml: big tensor buffers are reused instead of being mapped afresh every step.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Tells the allocator to keep freed memory for reuse instead of returning it to the OS after
/// 10 ms (mimalloc's default purge delay). A training step frees and reallocates the same
/// multi-megabyte activations and gradients every time; returned pages come back zero-filled
/// by the kernel, which took a quarter of a paper-width Ours-C4 step in `perf` (`clear_page`).
/// The process keeps its peak footprint instead. Call it first thing in `main`. An explicit
/// `MIMALLOC_PURGE_DELAY` in the environment wins.
pub fn keep_freed_memory() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_some() {
        return;
    }
    /// `mi_option_purge_delay` in mimalloc's `mi_option_e` (the same index in v2 and in v3,
    /// which libmimalloc-sys builds by default, as here; it names only some of the options).
    const PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
    // SAFETY: sets one global option; called before the program starts its worker threads.
    unsafe { libmimalloc_sys::mi_option_set(PURGE_DELAY, -1) }
}

/// Runs `job` on one of the threads of rayon's global pool and returns what it returns: call it
/// in `main` around the whole command, after [`keep_freed_memory`].
///
/// The kernels (`ops`) and burn-flex split their work with rayon. Split from a thread outside
/// the pool, each parallel pass hands all of its work to the pool's threads and puts the caller
/// to sleep until they are done, then wakes it: two hand-offs between threads per pass, which
/// a training step at the cpu width (thousands of passes of 10-100 microseconds) pays every
/// time. Split from a thread of the pool, the caller runs its own part and takes back the rest
/// while it waits. On a 2-core AMD EPYC (Zen 3) that made cpu-width training steps 4-29%
/// faster (the means of four to six rounds in turn), the README's first command 19% (73 s
/// against 90 s on average; docs/benchmarks.md). Called from a thread of a rayon pool already,
/// it runs `job` in place. A panic in `job` resumes on the caller's thread.
pub fn run_on_pool<R: Send>(job: impl FnOnce() -> R + Send) -> R {
    /// The pool's threads get the main thread's usual stack (8 MiB on Linux, where a spawned
    /// thread's default is 2 MiB), as the command that ran on the main thread now runs on one.
    const STACK_BYTES: usize = 8 << 20;
    // An error only says that the global pool already exists (something used rayon first): the
    // command then runs on that pool, as it is.
    let _ = rayon::ThreadPoolBuilder::new().stack_size(STACK_BYTES).build_global();
    // `rayon::scope` runs its closure on a thread of the global pool when called from outside
    // it (and in place when called from inside).
    rayon::scope(|_| job())
}

#[cfg(test)]
mod tests {
    use rayon::prelude::*;

    /// The job runs on a thread of the global pool (not the caller's), a parallel pass inside
    /// it gives the right sum, a nested call runs in place, and the job's result and panics
    /// come back to the caller.
    #[test]
    fn run_on_pool_runs_the_job_on_a_pool_thread() {
        let caller = std::thread::current().id();
        let (index, thread, sum) = super::run_on_pool(|| {
            let sum: u64 = (0..10_000u64).into_par_iter().map(|v| v * v).sum();
            (rayon::current_thread_index(), std::thread::current().id(), sum)
        });
        assert!(index.is_some(), "the job ran outside rayon's pool");
        assert_ne!(thread, caller);
        assert_eq!(sum, (0..10_000u64).map(|v| v * v).sum::<u64>());
        // Called again from inside the pool, it runs in place.
        let nested = super::run_on_pool(|| {
            let outer = std::thread::current().id();
            super::run_on_pool(move || std::thread::current().id() == outer)
        });
        assert!(nested, "a nested call moved to another thread");
        let caught = std::panic::catch_unwind(|| super::run_on_pool(|| panic!("the job's panic")));
        let message = caught.expect_err("the panic was lost");
        assert_eq!(message.downcast_ref::<&str>(), Some(&"the job's panic"));
    }
}
