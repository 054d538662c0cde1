//! The convolution passes of [`conv`] in bf16 (the mixed-precision mode of issue
//! 19; `super::precision` chooses it), on the block products of [`super::tiles`]: the AMX tile
//! units, or AVX512-BF16. Operands are rounded to bf16 (nearest even) as they are packed into
//! the tiles' layouts; `TDPBF16PS` or `VDPBF16PS` sums in f32; outputs, gradients and
//! accumulators stay f32.
//!
//! Three ways to feed the tiles: [`direct`] for stride 1 and input channels a multiple of 32
//! (the input packed once onto a bordered grid, every tap's tiles read from it at an offset: no
//! im2col); [`split`] for stride 1 and up to 8 input channels past such a multiple (the U-Nets'
//! 3 + 64: the few as a 1x1 convolution of their taps, the rest direct, both on the direct
//! passes); and [`im2col`] for every other shape (the f32 passes' tiles and im2col, packed in
//! cache). The input gradient of a stride-1 convolution is the forward pass on the flipped
//! kernel, as in f32 (where the convolution splits, that of its direct part, and for the few
//! channels a 1x1 convolution of `dy` added back tap by tap). The 2x2 stride-2 down-sampling runs its passes as 1x1 convolutions on
//! the direct passes where their channels allow ([`down::applies`]), else on im2col (the
//! forward pass and the weight gradient) or in f32 (the input gradient, as for every other
//! strided convolution).
//!
//! Two convolutions in a row whose first has its ReLU (a U-Net level's two, a residual block's:
//! `super::chain`) can keep the intermediate in bf16 ([`chain`], where [`chains`]): the first
//! pass stores its rounded sums as the second's packed input, which the second reads with no
//! packing pass, and the backward passes read it from there too.
//!
//! Not every pass pays in bf16: on narrow layers (the cpu width's 12 and 24 channels, 1x1
//! heads with under 32 outputs) the packing costs more than the tiles save, and those passes
//! stay f32 in the bf16 mode ([`pays`]; measured with `examples/bf16_conv`, docs/benchmarks.md).
//!
//! Callers check [`super::tiles::available`] first (the units, or their emulation).

/// Defines `fn NAME(args)` (or `unsafe fn`, either with a visibility) running `BODY`, an `#[inline(always)]` function of
/// the same arguments, compiled for AVX-512F where the CPU has it, so that the packing loops
/// vectorise 16 wide as before (every AMX or AVX512-BF16 CPU has AVX-512F), and as plain code elsewhere (the
/// emulated tile units, `super::tiles::emulated`, run on any CPU).
macro_rules! avx512_where_present {
    (@emit [$($unsafe:tt)?] $(#[$m:meta])* [$vis:vis] $name:ident($($arg:ident: $ty:ty),* $(,)?) => $body:ident) => {
        $(#[$m])*
        // For a safe `BODY` the second `unsafe` block below has nothing unsafe in it.
        #[allow(unused_unsafe)]
        $vis $($unsafe)? fn $name($($arg: $ty),*) {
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
    ($(#[$m:meta])* $vis:vis fn $($rest:tt)*) => {
        avx512_where_present!(@emit [] $(#[$m])* [$vis] $($rest)*);
    };
    ($(#[$m:meta])* $vis:vis unsafe fn $($rest:tt)*) => {
        avx512_where_present!(@emit [unsafe] $(#[$m])* [$vis] $($rest)*);
    };
}

/// The lane offsets `0, stride, ..., 15 stride` of a 16-lane AVX-512 gather, as 32-bit indices
/// (the tap matrices' and the weight gradient's strided gathers).
///
/// # Safety
/// The CPU must have AVX-512F.
#[target_feature(enable = "avx512f")]
unsafe fn lane_offsets(stride: usize) -> std::arch::x86_64::__m512i {
    use std::arch::x86_64::*;
    assert!(15 * stride <= i32::MAX as usize, "internal: a stride too long for a 32-bit gather");
    _mm512_mullo_epi32(
        _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
        _mm512_set1_epi32(stride as i32),
    )
}

mod chain;
mod direct;
mod down;
mod im2col;
mod pixel_pairs;
mod split;
mod taps;

use super::conv::{self, ConvShape};
// The f32 convolution's direct pass (not this module's `direct`).
use super::direct::{forward as f32_direct, weight as f32_direct_weight};
use super::tiles::Unit;
pub use chain::{backward_weight_from_kept, chains, forward_from_kept, forward_kept, relu_backward_kept};
pub use direct::PairGrid;
use direct::{Channels, Output};

/// A pass of a convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pass {
    Forward,
    InputGradient,
    WeightGradient,
}

/// Whether `pass` of `s` runs faster in bf16 than in f32 on this process's unit, by the
/// measurements of `examples/bf16_conv` (docs/benchmarks.md).
///
/// On the AMX tile units: forward and input gradient when either side has 32 channels or more
/// (12 -> 12 at 32 px: forward 111 against 91 GFLOP/s, input gradient 132 against 92, in f32's
/// favour); the weight gradient unless the kernel is 1x1 with under 32 outputs (64 -> 25: 126
/// against 81).
///
/// On AVX512-BF16, where the products are only twice as fast as f32's, the padding of a side to
/// blocks of 32 costs more, so a side counts only where it fills its blocks to 75% or more
/// ([`fills`]: 48 and 72 channels do, 36 does not): forward and input gradient when the
/// convolution they run (for the input gradient, the one from `cout` to `cin` channels) has
/// such an output side and a kernel wider than 1x1, or a 1x1 kernel with both sides filled
/// (72 -> 24: forward 112 against 83 GFLOP/s in f32's favour; the input gradient of 10 -> 64,
/// 77 against 59; 1x1 64 -> 25, 93 against 80; but S-LD's per-sample 1x1 64 -> 64, forward 91-105
/// against 122-137 and input gradient 122-135 against 130-161 in bf16's favour);
/// the weight gradient when either side fills (12 -> 12 at 32 px: 68 against 54 in f32's
/// favour), but where f32 runs it on its direct pass (3x3 layers: `ops::direct::weight`) only
/// with 64 channels a side or more (2026-12-24, on the Zen 5: 48 -> 48 at 64 px 421 GFLOP/s in
/// f32 against 392, 72 -> 24 at 128 px 464 against 454, 10 -> 64 at 128 px 364 against 304 in
/// f32's favour; 64 -> 64 at 128 px 460 against 806 in bf16's), and never with under 16 output
/// channels (the heads of one to four outputs, padded to a block of 16 or 32: 64 -> 1 for 4
/// images at 128 px 11 GFLOP/s in f32 against 2, 64 -> 4 for 8 images 48 against 8). The input
/// gradient of a kernel wider than 1x1 also needs the side it sums over (`cout`) to have 16
/// channels or more, and to fill its blocks where f32 runs that gradient on its direct pass
/// (`ops::direct::forward`, 2026-12-24: on the Zen 5, the median call in a
/// cpu-width KPAL-C `bench`, 72 -> 24 for 2 images at 64 px 688 us in f32 against 773 in bf16;
/// the layers whose direct pass has blocks of 8, as 64 -> 16, follow that one measurement).
/// And every pass of a layer narrower than 64 channels on a side needs rows of 32 output pixels
/// or more ([`large_enough`]; the same `bench`: 72 -> 24 at 16 px for 8 images, input gradient
/// 167 us in f32 against 220, weight gradient 377 against 478; weight gradients of 48 -> 48 at
/// 8 px 94 against 101, 24 -> 48 at 2x2 stride 2 from 16 px 41 against 44, that layer's forward
/// 13 against 22 for 2 images, the input gradient of 48 -> 48 at 8 px 69 against 81; but at 64 px
/// 72 -> 24's weight gradient 1393 against 899, 48 -> 48's at 32 px 312 against 274, and the
/// down-sampling's from 64 px 196 against 175, in bf16's favour).
///
/// A convolution that [`split`] divides is judged by its bf16 part: the U-Nets' 67 -> 64 as
/// 64 -> 64, the cpu width's 36 -> 12 as 32 -> 12, whose input and weight gradients lose in
/// bf16 (in a cpu-width Ours-C4 `bench`, the fastest call of each, 8 images at 32 px: input
/// gradient 0.417 ms in f32 against 0.551 in bf16, weight gradient 0.826 against 0.855; 2
/// images, 0.134 against 0.172 and 0.225 against 0.238).
pub fn pays(pass: Pass, s: &ConvShape) -> bool {
    super::tiles::unit().is_some_and(|unit| pays_on(unit, pass, s))
}

/// The shape [`pays`] judges `s` by: its bf16 part where [`split`] divides it.
fn judged(s: &ConvShape) -> ConvShape {
    split::split(s).map_or(*s, |r| split::shapes(s, r).1)
}

/// Whether `channels` is at least one block of 32 and fills its blocks to 75% or more.
fn fills(channels: usize) -> bool {
    channels >= 32 && 4 * channels >= 3 * channels.next_multiple_of(32)
}

/// Whether a layer is large enough for bf16 to pay on AVX512-BF16 at all: rows of 32 output
/// pixels or more, or 64 channels or more on both sides ([`pays`]).
fn large_enough(s: &ConvShape) -> bool {
    s.out_w() >= 32 || s.cin.min(s.cout) >= 64
}

/// Whether f32 runs the input gradient of `s` on its direct pass (`ops::direct`).
fn f32_direct_input_gradient(s: &ConvShape) -> bool {
    s.stride == 1 && f32_direct::applies(&conv::transposed(s))
}

/// [`pays`] on `unit` (the emulation stands in for the tile units) for the convolution `whole`,
/// judged by `s` ([`judged`]) but for the f32 pass it would otherwise run.
fn pays_on(unit: Unit, pass: Pass, whole: &ConvShape) -> bool {
    let s = &judged(whole);
    match (unit, pass) {
        (Unit::Avx512Bf16, _) if !large_enough(s) => false,
        (Unit::Avx512Bf16, Pass::Forward) => fills(s.cout) && (s.kernel > 1 || fills(s.cin)),
        (Unit::Avx512Bf16, Pass::InputGradient) => {
            fills(s.cin)
                && if s.kernel > 1 {
                    s.cout >= 16 && (fills(s.cout) || !f32_direct_input_gradient(whole))
                } else {
                    fills(s.cout)
                }
        }
        (Unit::Avx512Bf16, Pass::WeightGradient) => {
            if f32_direct_weight::applies(whole) {
                s.cin.min(s.cout) >= 64
            } else {
                fills(s.cout) || (fills(s.cin) && s.cout >= 16)
            }
        }
        (_, Pass::Forward | Pass::InputGradient) => s.cin.max(s.cout) >= 32,
        (_, Pass::WeightGradient) => s.kernel > 1 || s.cout >= 32,
    }
}

fn check(s: &ConvShape, a: usize, b: usize, want: (usize, usize)) {
    assert!(s.is_valid(), "unsupported convolution {s:?}");
    assert_eq!((a, b), want, "conv buffers do not match {s:?}");
    assert!(super::tiles::available(), "internal: bf16 convolution without a bf16 unit");
}

/// `y = conv(x, weight) + bias`, then `max(y, 0)` with `relu`: [`conv::forward`] in bf16.
pub fn forward(x: &[f32], weight: &[f32], bias: Option<&[f32]>, relu: bool, s: &ConvShape) -> Vec<f32> {
    check(s, x.len(), weight.len(), (s.input_len(), s.weight_len()));
    if let Some(r) = split::split(s) {
        split::forward(x, weight, bias, relu, s, r)
    } else if down::applies(Pass::Forward, s) {
        down::forward(x, weight, bias, relu, s)
    } else if direct::applies(s) {
        direct::forward(&Channels::all(x, s), &taps::forward(weight, s), bias, relu, s, Output::Result)
    } else {
        im2col::forward(x, weight, bias, relu, s)
    }
}

/// The gradient of the input ([`conv::backward_input`]): bf16 for stride 1 and the 2x2
/// stride-2 down-sampling ([`down`]), f32 otherwise.
pub fn backward_input(dy: &[f32], weight: &[f32], s: &ConvShape) -> Vec<f32> {
    check(s, dy.len(), weight.len(), (s.output_len(), s.weight_len()));
    if down::applies(Pass::InputGradient, s) {
        return down::backward_input(dy, weight, s);
    }
    if s.stride != 1 {
        return conv::backward_input(dy, weight, s);
    }
    if let Some(r) = split::split(s) {
        return split::backward_input(dy, weight, s, r);
    }
    let t = conv::transposed(s);
    if direct::applies(&t) {
        // The flipped kernel's tap matrices straight from the weights.
        return direct::forward(
            &Channels::all(dy, &t),
            &taps::input_gradient(weight, s),
            None,
            false,
            &t,
            Output::Result,
        );
    }
    let (flipped, t) = conv::flipped_transposed(weight, s);
    forward(dy, &flipped, None, false, &t)
}

/// The gradient of the weight ([`conv::backward_weight`]) in bf16: `cout x cin x k x k`.
pub fn backward_weight(x: &[f32], dy: &[f32], s: &ConvShape) -> Vec<f32> {
    check(s, x.len(), dy.len(), (s.input_len(), s.output_len()));
    if let Some(r) = split::split(s) {
        split::backward_weight(x, dy, s, r)
    } else if down::applies(Pass::WeightGradient, s) {
        down::backward_weight(x, dy, s)
    } else if direct::applies(s) {
        direct::backward_weight(&Channels::all(x, s), dy, s)
    } else {
        im2col::backward_weight(x, dy, s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::tiles::{self, from_bf16, to_bf16};

    /// Which passes run bf16 on each unit, for the layers that `examples/bf16_conv` measured
    /// (docs/benchmarks.md): the winners there, pass by pass.
    #[test]
    fn passes_that_pay_follow_the_measurements() {
        let shape = |cin, cout, kernel| ConvShape {
            batch: 1,
            cin,
            cout,
            h: 32,
            w: 32,
            kernel,
            stride: if kernel == 2 { 2 } else { 1 },
            pad: kernel / 2 * usize::from(kernel != 2),
        };
        let all = |unit, s: &ConvShape| [Pass::Forward, Pass::InputGradient, Pass::WeightGradient].map(|p| pays_on(unit, p, s));
        let avx512f = std::arch::is_x86_feature_detected!("avx512f");
        // (cin, cout, kernel), AMX tiles, AVX512-BF16: forward, input gradient, weight gradient.
        let table = [
            ((64, 64, 3), [true; 3], [true; 3]),
            // The weight gradients of 3x3 layers with under 64 channels a side run on f32's
            // direct pass where the CPU has AVX-512F (this one's, and 48 -> 48's, 72 -> 24's
            // and 64 -> 16's below).
            ((10, 64, 3), [true; 3], [true, false, !avx512f]),
            ((64, 25, 1), [true, true, false], [false, false, true]),
            ((64, 64, 1), [true; 3], [true; 3]),
            ((64, 128, 2), [true; 3], [true; 3]),
            ((12, 12, 3), [false, false, true], [false; 3]),
            ((48, 48, 3), [true; 3], [true, true, !avx512f]),
            // These two's input gradients run on f32's direct pass too.
            ((72, 24, 3), [true; 3], [false, !avx512f, !avx512f]),
            ((64, 16, 3), [true; 3], [false, !avx512f, !avx512f]),
            ((36, 12, 3), [true; 3], [false; 3]),
            ((67, 64, 3), [true; 3], [true; 3]),
            ((32, 12, 3), [true; 3], [false; 3]),
            ((24, 40, 3), [true; 3], [false; 3]),
            ((64, 1, 1), [true, true, false], [false; 3]),
            ((64, 4, 1), [true, true, false], [false; 3]),
        ];
        for ((cin, cout, kernel), amx, avx512) in table {
            let s = shape(cin, cout, kernel);
            assert_eq!(all(Unit::Amx, &s), amx, "AMX, {cin} -> {cout}, {kernel}x{kernel}");
            assert_eq!(all(Unit::Emulated, &s), amx, "emulated, {cin} -> {cout}, {kernel}x{kernel}");
            assert_eq!(all(Unit::Avx512Bf16, &s), avx512, "AVX512-BF16, {cin} -> {cout}, {kernel}x{kernel}");
        }
        // Rows under 32 output pixels: narrow layers stay f32 on AVX512-BF16 (not those of 64
        // channels a side or more); the tiles' rules do not change.
        for ((cin, cout, px), avx512) in [
            ((48, 48, 8), false),
            ((72, 24, 16), false),
            ((64, 64, 16), true),
            ((256, 256, 8), true),
        ] {
            let s = ConvShape {
                h: px,
                w: px,
                ..shape(cin, cout, 3)
            };
            assert_eq!(all(Unit::Avx512Bf16, &s), [avx512; 3], "AVX512-BF16, {cin} -> {cout} at {px} px");
            assert_eq!(all(Unit::Amx, &s), [true; 3], "AMX, {cin} -> {cout} at {px} px");
        }
    }

    fn pseudo(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = crate::rng::Rng::new(seed);
        (0..n).map(|_| rng.range(-1.0, 1.0)).collect()
    }

    /// Two convolutions chained ([`chains`]: the first's output kept as the second's packed
    /// input) give the bits of the two run one after the other: the second's output, its
    /// weight gradient from the kept input, and the first's ReLU mask and bias gradient. The
    /// first convolution direct or split (3 and 8 channels split off), with the same padding
    /// as the second and another (5x5 into 3x3, 3x3 into 5x5: other bordered rows), one or two
    /// images, the second with and without its own ReLU. And the shapes that do not chain.
    #[test]
    fn chained_passes_give_the_separate_passes_bits() {
        if !tiles::available() {
            eprintln!("DECOMPDN_NO_BF16 is set: the bf16 convolution is not run");
            return;
        }
        let conv = |batch, cin, cout, h, w, kernel| ConvShape {
            batch,
            cin,
            cout,
            h,
            w,
            kernel,
            stride: 1,
            pad: kernel / 2,
        };
        let cases = [
            (conv(2, 64, 64, 5, 32, 3), 3, true),
            (conv(1, 67, 64, 4, 32, 3), 3, false),
            (conv(2, 40, 64, 3, 64, 3), 3, true),
            (conv(1, 32, 96, 3, 32, 5), 3, false),
            (conv(1, 96, 32, 4, 32, 3), 5, true),
        ];
        let bits = |v: &[f32]| -> Vec<u32> { v.iter().map(|x| x.to_bits()).collect() };
        for (i, (a, kb, relu_b)) in cases.into_iter().enumerate() {
            let b = conv(a.batch, a.cout, 64, a.out_h(), a.out_w(), kb);
            assert!(chains(&a, &b), "case {i}: {a:?} chains into {b:?}");
            let seed = 10 * i as u64;
            let (x, wa, ba) = (
                pseudo(a.input_len(), seed),
                pseudo(a.weight_len(), seed + 1),
                pseudo(a.cout, seed + 2),
            );
            let (wb, bb, dy) = (
                pseudo(b.weight_len(), seed + 3),
                pseudo(b.cout, seed + 4),
                pseudo(b.output_len(), seed + 5),
            );
            let mid = forward(&x, &wa, Some(&ba), true, &a);
            let kept = forward_kept(&x, &wa, Some(&ba), &a, &b);
            let y = forward_from_kept(&kept, &wb, Some(&bb), relu_b, &b);
            assert_eq!(bits(&y), bits(&forward(&mid, &wb, Some(&bb), relu_b, &b)), "case {i}: output");
            let dw = backward_weight_from_kept(&kept, &dy, &b);
            assert_eq!(bits(&dw), bits(&backward_weight(&mid, &dy, &b)), "case {i}: weight gradient");
            let d_mid = pseudo(a.output_len(), seed + 6);
            let (masked, db) = relu_backward_kept(&d_mid, &kept, &a);
            let (want_masked, want_db) = conv::relu_backward_with_bias(&d_mid, &mid, &a);
            assert_eq!(bits(&masked), bits(&want_masked), "case {i}: ReLU mask");
            assert_eq!(bits(&db), bits(&want_db), "case {i}: bias gradient");
            assert!(
                mid.iter().any(|&v| v == 0.0) && mid.iter().any(|&v| v > 0.0),
                "case {i}: the ReLU clips some"
            );
        }
        let next = |a: &ConvShape| conv(a.batch, a.cout, 64, a.out_h(), a.out_w(), 3);
        for a in [conv(1, 64, 64, 4, 48, 3), conv(1, 64, 48, 4, 32, 3), conv(1, 12, 12, 4, 32, 3)] {
            assert!(
                !chains(&a, &next(&a)),
                "{a:?}: rows or channels not whole blocks, or a narrow layer"
            );
        }
        let a = conv(1, 64, 64, 4, 32, 3);
        assert!(
            !chains(&a, &conv(1, 64, 64, 4, 64, 3)),
            "a second convolution that reads another size"
        );
        let strided = ConvShape {
            stride: 2,
            pad: 0,
            kernel: 2,
            ..a
        };
        assert!(!chains(&strided, &next(&strided)), "the down-sampling does not chain");
    }

    /// An output past the streaming threshold (`direct::stream_bytes`: 2 MiB, 128 channels at
    /// 64 x 64, or 32 MiB at 64 x 1024 on a Zen 4; streaming stores on AVX512-BF16, plain ones
    /// elsewhere) equals the f32 pass on the same bf16-rounded operands, ReLU included.
    #[test]
    fn a_streamed_output_matches_the_f32_pass() {
        if !tiles::available() {
            eprintln!("DECOMPDN_NO_BF16 is set: the bf16 convolution is not run");
            return;
        }
        let s = ConvShape {
            batch: 1,
            cin: 32,
            cout: 128,
            h: 64,
            w: (direct::stream_bytes() / (128 * 64 * 4)).max(64),
            kernel: 1,
            stride: 1,
            pad: 0,
        };
        assert!(
            s.output_len() * 4 >= direct::stream_bytes(),
            "the output must cross the streaming threshold"
        );
        let round = |v: Vec<f32>| -> Vec<f32> { v.iter().map(|&x| from_bf16(to_bf16(x))).collect() };
        let (x, wt, bias) = (round(pseudo(s.input_len(), 1)), round(pseudo(s.weight_len(), 2)), pseudo(s.cout, 3));
        let got = forward(&x, &wt, Some(&bias), true, &s);
        let want = conv::forward(&x, &wt, Some(&bias), true, &s);
        let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        assert!(worst <= 1e-4 * want.iter().fold(1.0f32, |m, v| m.max(v.abs())), "max error {worst}");
        assert!(
            want.iter().any(|&v| v == 0.0) && want.iter().any(|&v| v > 0.0),
            "the ReLU clips some outputs"
        );
    }

    /// The three passes against the f32 passes of `conv` (themselves tested against naive loops)
    /// and against the f32 passes on bf16-rounded inputs (where [`split`] runs the first input
    /// channels' input gradient in f32, for `cout` not a multiple of 32, those unrounded). The
    /// latter differ only in the order of the f32 sums: within 1e-4 of the largest output. Against f32 inputs, bf16 keeps 8 bits
    /// of mantissa: within 2e-2 of the largest output on these uniform inputs (the errors of
    /// hundreds of products partly cancel). Shapes cover the three paths (direct: 32 and 64 input
    /// channels, rows of 32 output pixels stored straight from the tiles or not, weight
    /// gradients over several chunks of positions and parts per block; split: 33, 35, 36, 40,
    /// 67 and 69 input channels, with outputs the input's size, smaller (no padding) and of one
    /// column (a 5x5 kernel's taps mostly outside), 8 channels split off (tap channels of three
    /// and seven blocks of 32, more than the other channels), and 5 (two blocks, which share
    /// one matrix of the pointwise weights); im2col: the rest), odd sizes, 12, 33 and 64 output
    /// channels (16- and 32-row blocks, padded columns), strides, 1x1, 2x2 (the down-sampling,
    /// on the direct passes with whole rows of 32 and without, and on im2col), 5x5 and padding.
    #[test]
    fn matches_f32_passes() {
        // The CPU's units where it has them, else the emulated ones (`tiles::emulated`), so
        // that the packed layouts are checked on every CPU.
        if !tiles::available() {
            eprintln!("DECOMPDN_NO_BF16 is set: the bf16 convolution is not run");
            return;
        }
        eprintln!("bf16 kernels on {}", tiles::unit().unwrap().describe());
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
            (2, 24, 64, 6, 10, 2, 2, 0),
            (1, 32, 64, 4, 64, 2, 2, 0),
            (2, 8, 32, 4, 64, 2, 2, 0),
            (1, 16, 32, 40, 64, 2, 2, 0),
            (1, 32, 67, 4, 32, 3, 1, 1),
            (1, 80, 3, 8, 13, 1, 1, 0),
            (1, 3, 40, 12, 12, 5, 1, 2),
            (1, 6, 20, 11, 9, 3, 2, 1),
            (2, 35, 40, 9, 11, 3, 1, 1),
            (1, 67, 64, 4, 32, 3, 1, 1),
            (2, 36, 12, 5, 7, 1, 1, 0),
            (1, 67, 32, 6, 6, 3, 2, 1),
            (1, 32, 32, 32, 32, 3, 1, 1),
            (1, 64, 64, 40, 56, 3, 1, 1),
            (2, 35, 32, 7, 9, 3, 1, 0),
            (2, 40, 64, 6, 9, 5, 1, 1),
            (1, 33, 32, 5, 1, 5, 1, 2),
            (2, 40, 32, 6, 8, 3, 1, 1),
            (1, 69, 32, 5, 32, 3, 1, 1),
            (2, 67, 40, 5, 9, 3, 1, 1),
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
            // The input gradient of the input channels below `r` (`split`) runs f32 where
            // `cout` is not a multiple of 32: left unrounded in its reference.
            let r = split::split(&s).filter(|_| cout % 32 != 0).unwrap_or(0);
            // `rounded`'s elements of an input channel below `r`, taken from `exact`.
            let exact_below_r = |rounded: Vec<f32>, exact: &[f32], per: usize| -> Vec<f32> {
                rounded
                    .iter()
                    .zip(exact)
                    .enumerate()
                    .map(|(i, (&a, &e))| if (i / per) % cin < r { e } else { a })
                    .collect()
            };
            let (dx_exact, dw_exact) = (conv::backward_input(&dy, &wt, &s), conv::backward_weight(&x, &dy, &s));
            let dw_rounded = conv::backward_weight(&round(&x), &round(&dy), &s);
            let dx_rounded = conv::backward_input(&round(&dy), &round(&wt), &s);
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
                    exact_below_r(dx_rounded, &dx_exact, h * w),
                    dx_exact.clone(),
                ),
                ("weight gradient", backward_weight(&x, &dy, &s), dw_rounded, dw_exact.clone()),
            ];
            for (name, got, rounded, exact) in cases {
                // The strided input gradient is f32 by design (but the down-sampling's): it
                // must equal the f32 pass.
                let f32_by_design = name == "input gradient" && stride != 1 && !down::applies(Pass::InputGradient, &s);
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
