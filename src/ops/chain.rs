//! Two convolutions in a row as one op: `relu(conv(x, Wa) + ba)`, read only by `conv(., Wb) +
//! bb` (then a ReLU with `relu_b`): the two 3x3 convolutions of a U-Net level, and of a residual
//! block. Where the bf16 mode runs both on its direct passes (`super::bf16::chains`, on
//! x86_64), the intermediate is kept as bf16 pairs on the second convolution's packed grid
//! (`super::bf16::PairGrid`): the first pass stores it there, the second reads it with no
//! packing pass, and the backward passes read it from there (the second's weight gradient, the
//! first's ReLU mask); it is never written in f32. Otherwise (fp32, narrow layers, other shapes)
//! it is kept in f32 between the two passes of the current precision: the same arithmetic as
//! the two convolutions run as separate ops, bit for bit (and in bf16 too, but for outputs of
//! the first at most 2^-134, which only the emulated units give: `super::bf16::chain`).

#[cfg(target_arch = "x86_64")]
use super::bf16;
use super::conv::{self, ConvShape};
use super::precision;

/// The two convolutions: `b` reads `a`'s output, after `a`'s ReLU.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChainShape {
    pub a: ConvShape,
    pub b: ConvShape,
    /// Whether `b` is followed by a ReLU too.
    pub relu_b: bool,
}

impl ChainShape {
    /// Whether `b` reads `a`'s output.
    pub fn is_valid(&self) -> bool {
        let (a, b) = (&self.a, &self.b);
        a.is_valid() && b.is_valid() && (b.batch, b.cin, b.h, b.w) == (a.batch, a.cout, a.out_h(), a.out_w())
    }
}

/// The intermediate `relu(conv(x, Wa) + ba)`, as the second convolution reads it.
pub enum Between {
    /// f32, `a`'s output as it is.
    F32(Vec<f32>),
    /// bf16 pairs on `b`'s packed grid.
    #[cfg(target_arch = "x86_64")]
    Pairs(bf16::PairGrid),
}

impl std::fmt::Debug for Between {
    /// The form and size, not the values.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Between::F32(m) => write!(f, "Between::F32({} floats)", m.len()),
            #[cfg(target_arch = "x86_64")]
            Between::Pairs(m) => write!(f, "Between::Pairs({m:?})"),
        }
    }
}

/// The output of `b` (`s.b.output_len()` floats) and the intermediate the backward pass needs.
pub fn forward(x: &[f32], (wa, ba): (&[f32], &[f32]), (wb, bb): (&[f32], &[f32]), s: &ChainShape) -> (Vec<f32>, Between) {
    assert!(s.is_valid(), "internal: convolutions that do not follow each other: {s:?}");
    #[cfg(target_arch = "x86_64")]
    if precision::chained(&s.a, &s.b) {
        let mid = bf16::forward_kept(x, wa, Some(ba), &s.a, &s.b);
        let y = bf16::forward_from_kept(&mid, wb, Some(bb), s.relu_b, &s.b);
        return (y, Between::Pairs(mid));
    }
    let mid = precision::conv_forward(x, wa, Some(ba), true, &s.a);
    let y = precision::conv_forward(&mid, wb, Some(bb), s.relu_b, &s.b);
    (y, Between::F32(mid))
}

/// The gradients [`backward_second`] and [`backward_first`] compute, each where it was asked for.
#[derive(Debug, Default)]
pub struct ChainGrads {
    pub x: Option<Vec<f32>>,
    pub wa: Option<Vec<f32>>,
    pub ba: Option<Vec<f32>>,
    pub wb: Option<Vec<f32>>,
    pub bb: Option<Vec<f32>>,
}

/// Which gradients to compute, in [`ChainGrads`]' order.
#[derive(Clone, Copy, Debug)]
pub struct Wanted {
    pub x: bool,
    pub wa: bool,
    pub ba: bool,
    pub wb: bool,
    pub bb: bool,
}

/// The second convolution's gradients (`g.wb`, `g.bb`) from `dy_b`, the gradient at its output
/// before its ReLU (the op's output gradient where `!s.relu_b`, else that masked by
/// [`conv::relu_backward_with_bias`], which gives the bias gradient `db_b` with it), and `mid`
/// the intermediate [`forward`] returned; returns the intermediate's gradient where the first
/// convolution's are wanted, for [`relu_backward_first`]. In steps so that the caller can let each
/// gradient go when the separate ops would (the output's once masked, `dy_b` before the first
/// convolution's passes, the intermediate before them: [`relu_backward_first`]). A first form,
/// one step holding every buffer to its end, peaked at 880 MiB of RSS against 786 for the two
/// separate ops (`bench configs/paper/ours-c4.toml --set train.batch_size=1 --infer-size 32
/// --precision fp32`). Holding the output's gradient and the intermediate through the first
/// convolution's passes still cost 26 MiB more live bytes than the two ops at the peak (649
/// against 623 MiB, counted by a throwaway counting allocator); letting them go gives 624.
pub fn backward_second(
    dy_b: &[f32],
    db_b: Option<Vec<f32>>,
    wb: &[f32],
    mid: &Between,
    s: &ChainShape,
    want: Wanted,
    g: &mut ChainGrads,
) -> Option<Vec<f32>> {
    if want.bb {
        g.bb = Some(db_b.unwrap_or_else(|| conv::backward_bias(dy_b, &s.b)));
    }
    if want.wb {
        g.wb = Some(match mid {
            Between::F32(m) => precision::conv_backward_weight(m, dy_b, &s.b),
            #[cfg(target_arch = "x86_64")]
            Between::Pairs(m) => bf16::backward_weight_from_kept(m, dy_b, &s.b),
        });
    }
    (want.x || want.wa || want.ba).then(|| precision::conv_backward_input(dy_b, wb, &s.b))
}

/// The gradient at the first convolution's output before its ReLU, and its bias gradient, from
/// the intermediate's, `d_mid` ([`backward_second`]), masked by `mid`, the intermediate
/// [`forward`] returned; `d_mid` is let go here, and `mid` can be after it.
pub fn relu_backward_first(d_mid: Vec<f32>, mid: &Between, s: &ChainShape) -> (Vec<f32>, Vec<f32>) {
    match mid {
        Between::F32(m) => conv::relu_backward_with_bias(&d_mid, m, &s.a),
        #[cfg(target_arch = "x86_64")]
        Between::Pairs(m) => bf16::relu_backward_kept(&d_mid, m, &s.a),
    }
}

/// The first convolution's gradients (`g.x`, `g.wa`, `g.ba`) from `dy_a` and `db_a`
/// ([`relu_backward_first`]), `x` and `wa` as they were.
pub fn backward_first(dy_a: Vec<f32>, db_a: Vec<f32>, x: &[f32], wa: &[f32], s: &ChainShape, want: Wanted, g: &mut ChainGrads) {
    g.ba = want.ba.then_some(db_a);
    if want.x {
        g.x = Some(precision::conv_backward_input(&dy_a, wa, &s.a));
    }
    if want.wa {
        g.wa = Some(precision::conv_backward_weight(x, &dy_a, &s.a));
    }
}
