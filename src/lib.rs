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
pub mod font;
pub mod frame;
pub mod infer;
pub mod inspect;
pub mod metrics;
pub mod model;
pub mod plot;
pub mod png_out;
pub mod progress;
pub mod render;
pub mod run;
pub mod train;

/// See Cargo.toml: big tensor buffers are reused instead of being mapped afresh every step.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
