//! The arithmetic of the convolutions (`train.precision`, `--precision`; issue 19): f32, or
//! bf16 mixed precision, in which the convolutions' products (forward, input and weight
//! gradients) take bf16 inputs and sum in f32 ([`super::bf16`]; the passes too narrow to gain
//! stay f32, [`super::bf16::pays`]), while weights, gradients, Adam's state, the losses, the
//! variance penalty and the per-pixel kernel application stay f32.
//!
//! The choice is one per process ([`select`], made by the commands before any model runs): a
//! run trains, evaluates or denoises in one precision. The products run on the AMX tile units
//! where the CPU has them, else on AVX512-BF16 (`VDPBF16PS`; AMD Zen 4), else bf16 falls back
//! to f32 with a one-line notice (an older EPYC or Xeon, or a kernel that refuses the tile
//! state on a CPU with tiles but not AVX512-BF16); [`super::tiles::unit`].

pub use crate::config::Precision;
use std::sync::atomic::{AtomicBool, Ordering};

use super::conv::{self, ConvShape};

static BF16: AtomicBool = AtomicBool::new(false);

/// The name of what runs the bf16 products here, for messages ("none" where nothing can).
pub fn bf16_unit_name() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    if let Some(unit) = super::tiles::unit() {
        return unit.describe();
    }
    "none"
}

/// Whether bf16 can run here: on the AMX-BF16 tile units (with the OS's permission), on
/// AVX512-BF16, or on the emulation where `DECOMPDN_EMULATE_AMX` asks for it
/// ([`super::tiles::unit`]).
pub fn bf16_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        super::tiles::available()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Makes `requested` this process's precision where the CPU has it, else f32; returns the one
/// in use, and `Some(notice)` when it differs from the request or runs on the emulated units.
pub fn select(requested: Precision) -> (Precision, Option<String>) {
    let bf16 = requested == Precision::Bf16 && bf16_available();
    BF16.store(bf16, Ordering::Relaxed);
    match (requested, bf16) {
        (Precision::Bf16, false) => (
            Precision::Fp32,
            Some("note: precision bf16 needs AMX-BF16 tile units (Intel Sapphire Rapids or later) or AVX512-BF16 (AMD Zen 4 or later), which this CPU or OS does not offer: running fp32".into()),
        ),
        (Precision::Bf16, true) if bf16_emulated() => (
            Precision::Bf16,
            Some("note: precision bf16 on emulated tile units (DECOMPDN_EMULATE_AMX): the bf16 arithmetic in scalar code, for checking numerics; far slower than fp32".into()),
        ),
        (Precision::Bf16, true) => (Precision::Bf16, None),
        _ => (Precision::Fp32, None),
    }
}

/// Whether bf16 runs on the emulated tile units here (`DECOMPDN_EMULATE_AMX`, or a unit test
/// on a CPU without them).
pub fn bf16_emulated() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        super::tiles::unit() == Some(super::tiles::Unit::Emulated)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// [`select`] for work on `device`: bf16 applies to the default cpu backend's own kernels
/// (burn-flex); on any other backend the request runs fp32, with a notice.
pub fn select_for(requested: Precision, device: &burn::tensor::Device) -> (Precision, Option<String>) {
    if requested == Precision::Bf16 && !on_flex(device) {
        BF16.store(false, Ordering::Relaxed);
        let notice = "note: precision bf16 applies to the cpu backend's own kernels (burn-flex); this backend runs fp32";
        return (Precision::Fp32, Some(notice.into()));
    }
    select(requested)
}

fn on_flex(device: &burn::tensor::Device) -> bool {
    #[cfg(feature = "flex")]
    {
        device.clone().without_autodiff() == burn::tensor::Device::flex()
    }
    #[cfg(not(feature = "flex"))]
    {
        let _ = device;
        false
    }
}

/// Whether `pass` of `s` runs in bf16 now: the bf16 mode is on and the pass pays there.
#[cfg(target_arch = "x86_64")]
fn bf16(pass: low::Pass, s: &ConvShape) -> bool {
    BF16.load(Ordering::Relaxed) && low::pays(pass, s)
}

#[cfg(target_arch = "x86_64")]
use super::bf16 as low;

/// [`conv::forward`] in the current precision.
pub fn conv_forward(x: &[f32], weight: &[f32], bias: Option<&[f32]>, relu: bool, s: &ConvShape) -> Vec<f32> {
    #[cfg(target_arch = "x86_64")]
    if bf16(low::Pass::Forward, s) {
        return low::forward(x, weight, bias, relu, s);
    }
    conv::forward(x, weight, bias, relu, s)
}

/// [`conv::backward_input`] in the current precision.
pub fn conv_backward_input(dy: &[f32], weight: &[f32], s: &ConvShape) -> Vec<f32> {
    #[cfg(target_arch = "x86_64")]
    if bf16(low::Pass::InputGradient, s) {
        return low::backward_input(dy, weight, s);
    }
    conv::backward_input(dy, weight, s)
}

/// [`conv::backward_weight`] in the current precision.
pub fn conv_backward_weight(x: &[f32], dy: &[f32], s: &ConvShape) -> Vec<f32> {
    #[cfg(target_arch = "x86_64")]
    if bf16(low::Pass::WeightGradient, s) {
        return low::backward_weight(x, dy, s);
    }
    conv::backward_weight(x, dy, s)
}

/// Whether `a`, with its ReLU, and then `b` run with `a`'s output kept in bf16 as `b`'s packed
/// input ([`super::chain`]): the bf16 mode is on and [`super::bf16::chains`] says so.
#[cfg(target_arch = "x86_64")]
pub fn chained(a: &ConvShape, b: &ConvShape) -> bool {
    BF16.load(Ordering::Relaxed) && low::chains(a, b)
}
