//! decompdn: Deep Compositional Denoising (Zhang et al., EGSR 2021) and its baselines, in Burn.

// The API documentation is the maintainers': `cargo doc --no-deps --document-private-items`
// (as `.ci/run` builds it, warnings denied), where the public items' links to private ones
// resolve.
#![allow(rustdoc::private_intra_doc_links)]

// The pipeline, bottom up: a module imports only from modules listed before its own, never from
// a later one (scripts/import_cycles.py checks it).
// Base: devices and tensor helpers, the thread pool, progress bars, image metrics, the seeded
// RNG.
pub mod backend;
pub mod metrics;
pub mod pool;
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
