//! decompdn: Deep Compositional Denoising (Zhang et al., EGSR 2021) and its baselines, in Burn.

pub mod backend;
pub mod batch;
pub mod channels;
pub mod classical;
pub mod cli;
pub mod config;
pub mod curves;
pub mod dataset;
pub mod denoise;
pub mod eval;
pub mod exr_io;
pub mod flexops;
pub mod frame;
pub mod infer;
pub mod inspect;
pub mod metrics;
pub mod model;
pub mod oidn;
pub mod plot;
pub mod png_out;
pub mod progress;
pub mod render;
pub mod run_dir;
pub mod train;
pub mod transform;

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
    /// `mi_option_purge_delay` in mimalloc v2's `mi_option_e` (libmimalloc-sys names only
    /// some of the options).
    const PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;
    // SAFETY: sets one global option; called before the program starts its worker threads.
    unsafe { libmimalloc_sys::mi_option_set(PURGE_DELAY, -1) }
}
