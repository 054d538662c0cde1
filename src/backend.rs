//! The only module that names concrete Burn devices. Everything else takes a `&Device`.

use anyhow::{bail, Result};
use burn::tensor::Device;
use clap::ValueEnum;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Default)]
pub enum BackendChoice {
    /// burn-flex on the CPU (the default; fastest correct CPU backend measured here).
    #[default]
    Cpu,
    /// burn-ndarray on the CPU (deprecated upstream; for cross-checks; needs `--features ndarray`).
    Ndarray,
    /// burn-wgpu on the default GPU adapter (needs `--features wgpu`).
    Wgpu,
    /// burn-tch on LibTorch's CPU kernels (needs `--features tch` and PyTorch 2.9.0; see docs/benchmarks.md).
    Tch,
    /// burn-cuda on the first NVIDIA GPU (needs `--features cuda` and a CUDA driver at run time).
    Cuda,
}

/// The inference device for a backend choice.
pub fn device(choice: BackendChoice) -> Result<Device> {
    match choice {
        BackendChoice::Cpu => {
            #[cfg(feature = "flex")]
            {
                Ok(Device::flex())
            }
            #[cfg(not(feature = "flex"))]
            bail!("this build has no `flex` feature; rebuild with `--features flex` or pick another --backend")
        }
        BackendChoice::Ndarray => {
            #[cfg(feature = "ndarray")]
            {
                Ok(Device::ndarray())
            }
            #[cfg(not(feature = "ndarray"))]
            bail!("--backend ndarray needs a build with `cargo build --release --features ndarray`")
        }
        BackendChoice::Wgpu => {
            #[cfg(feature = "wgpu")]
            {
                Ok(Device::wgpu(Default::default()))
            }
            #[cfg(not(feature = "wgpu"))]
            bail!("--backend wgpu needs a build with `cargo build --release --features wgpu`")
        }
        BackendChoice::Tch => {
            #[cfg(feature = "tch")]
            #[allow(deprecated)] // burn-tch is deprecated upstream; kept as a measured option
            {
                Ok(Device::libtorch())
            }
            #[cfg(not(feature = "tch"))]
            bail!("--backend tch needs a build with `cargo build --release --features tch` (and PyTorch 2.9.0; see docs/benchmarks.md)")
        }
        BackendChoice::Cuda => {
            #[cfg(feature = "cuda")]
            {
                Ok(Device::cuda(0))
            }
            #[cfg(not(feature = "cuda"))]
            bail!("--backend cuda needs a build with `cargo build --release --features cuda`")
        }
    }
}

/// `n` devices for data-parallel training: with wgpu the first `n` discrete GPUs; on the CPU
/// backends (and tch, which runs on the CPU here) `n` handles of the one CPU device, which
/// computes the same step as one device (for testing the data-parallel path; no speed-up).
pub fn devices(choice: BackendChoice, n: usize) -> Result<Vec<Device>> {
    if n == 0 {
        bail!("--devices must be at least 1");
    }
    if n == 1 {
        return Ok(vec![device(choice)?]);
    }
    match choice {
        BackendChoice::Wgpu => {
            #[cfg(feature = "wgpu")]
            {
                Ok((0..n).map(|i| Device::wgpu(burn::tensor::DeviceKind::DiscreteGpu(i))).collect())
            }
            #[cfg(not(feature = "wgpu"))]
            bail!("--backend wgpu needs a build with `cargo build --release --features wgpu`")
        }
        BackendChoice::Cuda => {
            #[cfg(feature = "cuda")]
            {
                Ok((0..n).map(Device::cuda).collect())
            }
            #[cfg(not(feature = "cuda"))]
            bail!("--backend cuda needs a build with `cargo build --release --features cuda`")
        }
        _ => {
            let d = device(choice)?;
            Ok(vec![d; n])
        }
    }
}

/// The default CPU device (tests and tools).
pub fn cpu() -> Device {
    device(BackendChoice::Cpu).expect("the default build has the flex backend")
}

/// A `[B, C, H, W]` tensor as a flat vector.
pub fn to_vec(t: burn::prelude::Tensor<4>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 tensor data")
}
