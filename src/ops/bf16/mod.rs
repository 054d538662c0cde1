//! The convolution passes of [`conv`](super::conv) in bf16 on the AMX tile units (the
//! mixed-precision mode of issue 19; `super::precision` chooses it). Operands are rounded to
//! bf16 (nearest even) as they are packed into the tiles' layouts; `TDPBF16PS` sums in f32;
//! outputs, gradients and accumulators stay f32.
//!
//! Two ways to feed the tiles: [`direct`] for stride 1 and input channels a multiple of 32
//! (the input packed once onto a bordered grid, every tap's tiles read from it at an offset: no
//! im2col), and [`im2col`] for every other shape (the f32 passes' tiles and im2col, packed in
//! cache). The input gradient of a stride-1 convolution is the forward pass on the flipped
//! kernel, as in f32; the strided one (the 2x2 down-sampling, a few percent of a step) stays f32.
//!
//! Not every pass pays in bf16: on narrow layers (the cpu width's 12 and 24 channels, 1x1
//! heads with under 32 outputs) the packing costs more than the tiles save, and those passes
//! stay f32 in the bf16 mode ([`pays`]; measured with `examples/bf16_conv`, docs/benchmarks.md).
//!
//! Callers check [`super::amx::available`] first (the units, or their emulation).

/// Defines `fn NAME(args)` (or `unsafe fn`) running `BODY`, an `#[inline(always)]` function of
/// the same arguments, compiled for AVX-512F where the CPU has it, so that the packing loops
/// vectorise 16 wide as before (every AMX CPU has AVX-512F), and as plain code elsewhere (the
/// emulated tile units, `super::amx::emulated`, run on any CPU).
macro_rules! avx512_where_present {
    (@emit [$($unsafe:tt)?] $(#[$m:meta])* $name:ident($($arg:ident: $ty:ty),* $(,)?) => $body:ident) => {
        $(#[$m])*
        // For a safe `BODY` the second `unsafe` block below has nothing unsafe in it.
        #[allow(unused_unsafe)]
        $($unsafe)? fn $name($($arg: $ty),*) {
            #[target_feature(enable = "avx512f")]
            unsafe fn wide($($arg: $ty),*) {
                $body($($arg),*)
            }
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F (just checked); the caller keeps `BODY`'s contract.
                unsafe { wide($($arg),*) }
            } else {
                // SAFETY: as above, `BODY`'s contract is the caller's.
                unsafe { $body($($arg),*) }
            }
        }
    };
    ($(#[$m:meta])* fn $($rest:tt)*) => {
        avx512_where_present!(@emit [] $(#[$m])* $($rest)*);
    };
    ($(#[$m:meta])* unsafe fn $($rest:tt)*) => {
        avx512_where_present!(@emit [unsafe] $(#[$m])* $($rest)*);
    };
}

mod direct;
mod im2col;

use super::conv::{self, ConvShape};

/// A pass of a convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pass {
    Forward,
    InputGradient,
    WeightGradient,
}

/// Whether `pass` of `s` runs faster in bf16 than in f32 (by the measurements of
/// `examples/bf16_conv`): forward and input gradient when either side has 32 channels or more
/// (12 -> 12 at 32 px: forward 111 against 91 GFLOP/s, input gradient 132 against 92, in f32's
/// favour); the weight gradient unless the kernel is 1x1 with under 32 outputs (64 -> 25: 126
/// against 81).
pub fn pays(pass: Pass, s: &ConvShape) -> bool {
    match pass {
        Pass::Forward | Pass::InputGradient => s.cin.max(s.cout) >= 32,
        Pass::WeightGradient => s.kernel > 1 || s.cout >= 32,
    }
}

fn check(s: &ConvShape, a: usize, b: usize, want: (usize, usize)) {
    assert!(s.is_valid(), "unsupported convolution {s:?}");
    assert_eq!((a, b), want, "conv buffers do not match {s:?}");
    assert!(super::amx::available(), "internal: bf16 convolution without AMX");
}

/// `y = conv(x, weight) + bias`, then `max(y, 0)` with `relu`: [`conv::forward`] in bf16.
pub fn forward(x: &[f32], weight: &[f32], bias: Option<&[f32]>, relu: bool, s: &ConvShape) -> Vec<f32> {
    check(s, x.len(), weight.len(), (s.input_len(), s.weight_len()));
    if direct::applies(s) {
        direct::forward(x, weight, bias, relu, s)
    } else {
        im2col::forward(x, weight, bias, relu, s)
    }
}

/// The gradient of the input ([`conv::backward_input`]): bf16 for stride 1, f32 otherwise.
pub fn backward_input(dy: &[f32], weight: &[f32], s: &ConvShape) -> Vec<f32> {
    check(s, dy.len(), weight.len(), (s.output_len(), s.weight_len()));
    if s.stride != 1 {
        return conv::backward_input(dy, weight, s);
    }
    let (flipped, t) = conv::flipped_transposed(weight, s);
    forward(dy, &flipped, None, false, &t)
}

/// The gradient of the weight ([`conv::backward_weight`]) in bf16: `cout x cin x k x k`.
pub fn backward_weight(x: &[f32], dy: &[f32], s: &ConvShape) -> Vec<f32> {
    check(s, x.len(), dy.len(), (s.input_len(), s.output_len()));
    if direct::applies(s) {
        direct::backward_weight(x, dy, s)
    } else {
        im2col::backward_weight(x, dy, s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::amx::{self, from_bf16, to_bf16};

    fn pseudo(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = crate::rng::Rng::new(seed);
        (0..n).map(|_| rng.range(-1.0, 1.0)).collect()
    }

    /// The three passes against the f32 passes of `conv` (themselves tested against naive loops)
    /// and against the f32 passes on bf16-rounded inputs. The latter differ only in the order
    /// of the f32 sums: within 1e-4 of the largest output. Against f32 inputs, bf16 keeps 8 bits
    /// of mantissa: within 2e-2 of the largest output on these uniform inputs (the errors of
    /// hundreds of products partly cancel). Shapes cover both paths (direct: 32 and 64 input
    /// channels, rows of 32 output pixels stored straight from the tiles or not; im2col: the rest), odd sizes, 12, 33 and 64 output channels (16- and 32-row
    /// blocks, padded columns), strides, 1x1, 2x2, 5x5 and padding.
    #[test]
    fn matches_f32_passes() {
        // The hardware where the CPU has it, else the emulated units (`amx::emulated`), so
        // that the packed layouts are checked on every CPU.
        if !amx::available() {
            eprintln!("DECOMPDN_NO_AMX is set: the bf16 convolution is not run");
            return;
        }
        eprintln!("bf16 kernels on {:?} tile units", amx::unit().unwrap());
        let round = |v: &[f32]| -> Vec<f32> { v.iter().map(|&x| from_bf16(to_bf16(x))).collect() };
        let shapes = [
            (2, 5, 12, 9, 11, 3, 1, 1),
            (1, 64, 64, 16, 16, 3, 1, 1),
            (2, 32, 33, 7, 13, 3, 1, 1),
            (2, 64, 12, 5, 6, 1, 1, 0),
            (1, 32, 40, 12, 9, 5, 1, 2),
            (1, 32, 32, 6, 6, 3, 1, 0),
            (2, 32, 64, 3, 32, 3, 1, 1),
            (1, 64, 32, 2, 64, 1, 1, 0),
            (2, 7, 33, 10, 10, 2, 2, 0),
            (1, 64, 32, 8, 8, 2, 2, 0),
            (1, 80, 3, 8, 13, 1, 1, 0),
            (1, 3, 40, 12, 12, 5, 1, 2),
            (1, 6, 20, 11, 9, 3, 2, 1),
        ];
        for (batch, cin, cout, h, w, kernel, stride, pad) in shapes {
            let s = ConvShape {
                batch,
                cin,
                cout,
                h,
                w,
                kernel,
                stride,
                pad,
            };
            let x = pseudo(s.input_len(), 1);
            let wt = pseudo(s.weight_len(), 2);
            let bias = pseudo(cout, 3);
            let dy = pseudo(s.output_len(), 4);
            let cases: [(&str, Vec<f32>, Vec<f32>, Vec<f32>); 3] = [
                (
                    "forward",
                    forward(&x, &wt, Some(&bias), true, &s),
                    conv::forward(&round(&x), &round(&wt), Some(&bias), true, &s),
                    conv::forward(&x, &wt, Some(&bias), true, &s),
                ),
                (
                    "input gradient",
                    backward_input(&dy, &wt, &s),
                    conv::backward_input(&round(&dy), &round(&wt), &s),
                    conv::backward_input(&dy, &wt, &s),
                ),
                (
                    "weight gradient",
                    backward_weight(&x, &dy, &s),
                    conv::backward_weight(&round(&x), &round(&dy), &s),
                    conv::backward_weight(&x, &dy, &s),
                ),
            ];
            for (name, got, rounded, exact) in cases {
                // The strided input gradient is f32 by design: it must equal the f32 pass.
                let f32_by_design = name == "input gradient" && stride != 1;
                let (tol, want): (f32, &Vec<f32>) = if f32_by_design { (1e-6, &exact) } else { (1e-4, &rounded) };
                let scale = exact.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
                for (tol, reference) in [(tol, want), (2e-2, &exact)] {
                    let worst = got.iter().zip(reference.iter()).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
                    assert!(worst <= tol * scale, "{name} {s:?}: max error {worst} > {tol} x {scale}");
                }
            }
        }
    }
}
