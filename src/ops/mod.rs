//! The project's own CPU kernels for burn-flex, as a Burn backend extension: convolution
//! ([`conv`]) and KPAL's per-pixel kernel application ([`kpa`]); and Adam's update on plain
//! slices ([`adam`], which `train::adam` calls on the tensors' data).
//!
//! Profiling a training step (docs/benchmarks.md) put about 70% of the time in burn-flex's
//! convolution, in its im2col and layout copies rather than the arithmetic, and much of the rest
//! in the k*k shifted products of the kernel application. Both are written here on plain slices,
//! forward and backward. This module wires them into Burn: the `FlexOps` extension (on `Flex`, and
//! on `Autodiff<Flex>` with its own backward passes), [`ConvForward::forward_fast`] for
//! `burn::nn::conv::Conv2d`, [`conv_chain`] for two of them in a row (whose intermediate the
//! bf16 mode keeps in bf16: [`chain`]) and [`try_apply_kernels`]. They take the fast path on a flex device
//! and leave every other backend (wgpu, cuda, tch, ndarray) to Burn's own ops. Parameters and records
//! are those of `Conv2d`, so checkpoints are unchanged. Every convolution through
//! [`ConvForward`] can be tallied ([`count_conv_flops`]; `model::flops` counts the networks so).

pub mod adam;
#[cfg(target_arch = "x86_64")]
pub mod bf16;
pub mod chain;
pub mod conv;
#[cfg(target_arch = "x86_64")]
mod direct;
pub mod finite;
pub mod kpa;
pub mod precision;
pub mod resample;
pub mod scales;
#[cfg(target_arch = "x86_64")]
pub mod tiles;
mod wide;

use burn::nn::conv::Conv2d;
use burn::prelude::*;

/// A raw output pointer that parallel tasks of the kernels share; each task writes a disjoint
/// region of the buffer (every use says which).
#[derive(Clone, Copy)]
struct SharedMut(*mut f32);
// SAFETY: only a pointer; the kernels that share it write disjoint regions.
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}

/// A vector of `len` elements written in parallel, chunk by chunk: `fill(k, chunk)` writes every
/// element of chunk `k` (`chunk` elements each, the last one shorter). This skips the zero-fill
/// of `vec![0.0; len]`, a serial pass over the whole buffer (which on memory fresh from the OS
/// also takes the page faults, on one thread).
///
/// # Safety
/// `fill` writes every element of the chunk it is given.
unsafe fn chunks_written<T: Send>(len: usize, chunk: usize, fill: impl Fn(usize, &mut [std::mem::MaybeUninit<T>]) + Sync) -> Vec<T> {
    use rayon::prelude::*;
    let mut v: Vec<T> = Vec::with_capacity(len);
    v.spare_capacity_mut()[..len]
        .par_chunks_mut(chunk.max(1))
        .enumerate()
        .for_each(|(k, dst)| fill(k, dst));
    // SAFETY: the caller guarantees that every chunk, and so all `len` elements, was written.
    v.set_len(len);
    v
}

/// `dst[i] = src[i]`, into memory not yet written (for [`chunks_written`]).
fn write_copy<T: Copy>(dst: &mut [std::mem::MaybeUninit<T>], src: &[T]) {
    assert_eq!(dst.len(), src.len(), "internal: copy of unequal lengths");
    // SAFETY: `dst` holds `src.len()` elements, and the two are distinct borrows. (A memcpy:
    // the element-wise loop compiled to 16-byte moves.)
    unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), dst.as_mut_ptr() as *mut T, src.len()) }
}

/// The element types whose zero is all-zero bytes, for [`write_zeros`].
trait ZeroBytes: Copy {}
impl ZeroBytes for u16 {}
impl ZeroBytes for u32 {}
impl ZeroBytes for f32 {}

/// Zeros into memory not yet written (for [`chunks_written`]): a memset.
fn write_zeros<T: ZeroBytes>(dst: &mut [std::mem::MaybeUninit<T>]) {
    // SAFETY: any bytes may be written into `MaybeUninit`s.
    unsafe { std::ptr::write_bytes(dst.as_mut_ptr(), 0, dst.len()) };
}

#[cfg(feature = "flex")]
mod flex {
    use super::chain::{self, Between, ChainGrads, ChainShape, Wanted};
    use super::conv::{self, ConvShape};
    use super::kpa::{self, KpaShape};
    use super::precision;
    use super::resample::{self, UpCatShape};
    use super::scales::{self, ScaleShape};
    use burn::backend::autodiff::checkpoint::base::Checkpointer;
    use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
    use burn::backend::autodiff::grads::Gradients;
    use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
    use burn::backend::flex::{Flex, FlexTensor};
    use burn::backend::tensor::FloatTensor;
    use burn::backend::{backend_extension, Autodiff, Backend, Dispatch, TensorMetadata};
    use burn::nn::conv::Conv2d;
    use burn::nn::PaddingConfig2d;
    use burn::prelude::*;
    use burn::tensor::{DType, TensorData};

    #[backend_extension(Flex, Autodiff)]
    pub trait FlexOps: Backend {
        /// `conv2d(x, weight) + bias` for NCHW f32 tensors, a square kernel, one group, no
        /// dilation, the same stride and padding on both axes; followed by a ReLU with `relu`.
        fn fast_conv2d(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            bias: FloatTensor<Self>,
            stride: usize,
            pad: usize,
            relu: bool,
        ) -> FloatTensor<Self>;

        /// `img: [B, C, H, W]`, `weights: [B, k*k, H, W]` -> `[B, C, H, W]`, as
        /// `model::kernels::apply_kernels`.
        /// With `splat`, the original S-LD's splat form instead (`kpa::splat_forward`).
        fn fast_apply_kernels(img: FloatTensor<Self>, weights: FloatTensor<Self>, k: usize, splat: bool) -> FloatTensor<Self>;

        /// Softmax over dim 1 of an NCHW tensor.
        fn fast_softmax_dim1(x: FloatTensor<Self>) -> FloatTensor<Self>;

        /// `cat([up2(coarse), skip], 1)` with nearest 2x up-sampling (`resample::up2_cat`).
        fn fast_up2_cat(coarse: FloatTensor<Self>, skip: FloatTensor<Self>) -> FloatTensor<Self>;

        /// 2x2 average down-sampling of an NCHW tensor of even height and width
        /// (`scales::down2`).
        fn fast_down2(x: FloatTensor<Self>) -> FloatTensor<Self>;

        /// KPAL's coarse-to-fine step, `fine - alpha up2(down2(fine)) + alpha up2(coarse)`
        /// (`scales::combine`).
        fn fast_combine_scales(fine: FloatTensor<Self>, alpha: FloatTensor<Self>, coarse: FloatTensor<Self>) -> FloatTensor<Self>;

        /// `conv2d(relu(conv2d(x, wa) + ba), wb) + bb`, then a ReLU with `s.relu_b`: two
        /// convolutions in a row as one op (`chain::forward`), their shapes `s`.
        fn fast_conv_chain(
            x: FloatTensor<Self>,
            wa: FloatTensor<Self>,
            ba: FloatTensor<Self>,
            wb: FloatTensor<Self>,
            bb: FloatTensor<Self>,
            s: ChainShape,
        ) -> FloatTensor<Self>;
    }

    /// A contiguous f32 tensor (a copy only when the layout is strided).
    fn contiguous(t: FlexTensor) -> FlexTensor {
        if t.as_slice::<f32>().is_some() {
            t
        } else {
            t.to_contiguous()
        }
    }

    fn values(t: &FlexTensor) -> &[f32] {
        t.as_slice::<f32>().expect("ops: a contiguous f32 tensor")
    }

    fn from_vec<const D: usize>(v: Vec<f32>, shape: [usize; D]) -> FlexTensor {
        FlexTensor::from_data(TensorData::new(v, shape))
    }

    fn conv_shape(x: &FlexTensor, weight: &FlexTensor, stride: usize, pad: usize) -> ConvShape {
        let [batch, cin, h, w] = x.shape().dims::<4>();
        let [cout, _, kernel, _] = weight.shape().dims::<4>();
        ConvShape {
            batch,
            cin,
            cout,
            h,
            w,
            kernel,
            stride,
            pad,
        }
    }

    fn kpa_shape(img: &FlexTensor, k: usize) -> KpaShape {
        let [batch, channels, h, w] = img.shape().dims::<4>();
        KpaShape { batch, channels, h, w, k }
    }

    fn conv_forward(x: FlexTensor, weight: FlexTensor, bias: FlexTensor, stride: usize, pad: usize, relu: bool) -> FlexTensor {
        let (x, weight, bias) = (contiguous(x), contiguous(weight), contiguous(bias));
        let s = conv_shape(&x, &weight, stride, pad);
        let y = precision::conv_forward(values(&x), values(&weight), Some(values(&bias)), relu, &s);
        from_vec(y, [s.batch, s.cout, s.out_h(), s.out_w()])
    }

    fn kpa_forward(img: FlexTensor, weights: FlexTensor, k: usize, splat: bool) -> FlexTensor {
        let (img, weights) = (contiguous(img), contiguous(weights));
        let s = kpa_shape(&img, k);
        let f = if splat { kpa::splat_forward } else { kpa::forward };
        from_vec(f(values(&img), values(&weights), &s), [s.batch, s.channels, s.h, s.w])
    }

    fn softmax_forward(x: FlexTensor) -> FlexTensor {
        let x = contiguous(x);
        let [b, t, h, w] = x.shape().dims::<4>();
        from_vec(kpa::softmax_taps(values(&x), b, t, h * w), [b, t, h, w])
    }

    fn up_cat_shape(coarse: &FlexTensor, skip: &FlexTensor) -> UpCatShape {
        let [batch, cc, h, w] = coarse.shape().dims::<4>();
        let [_, cs, _, _] = skip.shape().dims::<4>();
        UpCatShape {
            batch,
            coarse: cc,
            skip: cs,
            h,
            w,
        }
    }

    fn up_cat_forward(coarse: FlexTensor, skip: FlexTensor) -> FlexTensor {
        let (coarse, skip) = (contiguous(coarse), contiguous(skip));
        let s = up_cat_shape(&coarse, &skip);
        let y = resample::up2_cat(values(&coarse), values(&skip), &s);
        from_vec(y, [s.batch, s.coarse + s.skip, 2 * s.h, 2 * s.w])
    }

    /// The shape of a down-sampling of `fine`, or of a coarse-to-fine step onto it.
    fn scale_shape(fine: &FlexTensor) -> ScaleShape {
        let [batch, channels, h, w] = fine.shape().dims::<4>();
        ScaleShape {
            batch,
            channels,
            h: h / 2,
            w: w / 2,
        }
    }

    fn down2_forward(x: &FlexTensor) -> FlexTensor {
        let s = scale_shape(x);
        from_vec(scales::down2(values(x), &s), [s.batch, s.channels, s.h, s.w])
    }

    fn combine_forward(fine: &FlexTensor, alpha: &FlexTensor, coarse: &FlexTensor) -> FlexTensor {
        let s = scale_shape(fine);
        let y = scales::combine(values(fine), values(alpha), values(coarse), &s);
        from_vec(y, [s.batch, s.channels, 2 * s.h, 2 * s.w])
    }

    fn chain_forward(
        x: FlexTensor,
        wa: &FlexTensor,
        ba: FlexTensor,
        wb: &FlexTensor,
        bb: FlexTensor,
        s: &ChainShape,
    ) -> (FlexTensor, Between) {
        let (x, ba, bb) = (contiguous(x), contiguous(ba), contiguous(bb));
        let (y, mid) = chain::forward(values(&x), (values(wa), values(&ba)), (values(wb), values(&bb)), s);
        let b = &s.b;
        (from_vec(y, [b.batch, b.cout, b.out_h(), b.out_w()]), mid)
    }

    impl FlexOps for Flex {
        fn fast_conv2d(x: FlexTensor, weight: FlexTensor, bias: FlexTensor, stride: usize, pad: usize, relu: bool) -> FlexTensor {
            conv_forward(x, weight, bias, stride, pad, relu)
        }
        fn fast_apply_kernels(img: FlexTensor, weights: FlexTensor, k: usize, splat: bool) -> FlexTensor {
            kpa_forward(img, weights, k, splat)
        }
        fn fast_softmax_dim1(x: FlexTensor) -> FlexTensor {
            softmax_forward(x)
        }
        fn fast_up2_cat(coarse: FlexTensor, skip: FlexTensor) -> FlexTensor {
            up_cat_forward(coarse, skip)
        }
        fn fast_down2(x: FlexTensor) -> FlexTensor {
            down2_forward(&contiguous(x))
        }
        fn fast_combine_scales(fine: FlexTensor, alpha: FlexTensor, coarse: FlexTensor) -> FlexTensor {
            combine_forward(&contiguous(fine), &contiguous(alpha), &contiguous(coarse))
        }
        fn fast_conv_chain(x: FlexTensor, wa: FlexTensor, ba: FlexTensor, wb: FlexTensor, bb: FlexTensor, s: ChainShape) -> FlexTensor {
            chain_forward(x, &contiguous(wa), ba, &contiguous(wb), bb, &s).0
        }
    }

    #[derive(Debug)]
    struct ConvChainBackward;

    /// What [`ConvChainBackward`] keeps: the input and both weights (contiguous), the
    /// intermediate, the output where a ReLU followed, and the shapes.
    #[derive(Debug, Clone)]
    struct ChainState {
        x: FlexTensor,
        wa: FlexTensor,
        wb: FlexTensor,
        mid: std::sync::Arc<Between>,
        y: Option<FlexTensor>,
        s: ChainShape,
    }

    impl Backward<Flex, 5> for ConvChainBackward {
        type State = ChainState;

        fn backward(self, ops: Ops<Self::State, 5>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
            let [node_x, node_wa, node_ba, node_wb, node_bb] = ops.parents;
            let dy = contiguous(grads.consume::<Flex>(&ops.node));
            let ChainState { x, wa, wb, mid, y, s } = ops.state;
            let want = Wanted {
                x: node_x.is_some(),
                wa: node_wa.is_some(),
                ba: node_ba.is_some(),
                wb: node_wb.is_some(),
                bb: node_bb.is_some(),
            };
            let mut g = ChainGrads::default();
            // Each buffer let go as soon as the two separate ops would let it go: the output's
            // gradient once masked by the second ReLU (reassigned, as `Conv2dBackward` does),
            // the intermediate once the first ReLU's mask is applied, before the first
            // convolution's passes.
            let mut dy_b = dy;
            let mut db_b = None;
            if let Some(y) = y {
                let (masked, bias) = conv::relu_backward_with_bias(values(&dy_b), values(&y), &s.b);
                dy_b = from_vec(masked, y.shape().dims::<4>());
                db_b = Some(bias);
            }
            let d_mid = chain::backward_second(values(&dy_b), db_b, values(&wb), &mid, &s, want, &mut g);
            drop(dy_b);
            if let Some(d_mid) = d_mid {
                let (dy_a, db_a) = chain::relu_backward_first(d_mid, &mid, &s);
                drop(mid);
                chain::backward_first(dy_a, db_a, values(&x), values(&wa), &s, want, &mut g);
            }
            let (a, b) = (&s.a, &s.b);
            let found = [
                (node_x, g.x, vec![a.batch, a.cin, a.h, a.w]),
                (node_wa, g.wa, vec![a.cout, a.cin, a.kernel, a.kernel]),
                (node_ba, g.ba, vec![a.cout]),
                (node_wb, g.wb, vec![b.cout, b.cin, b.kernel, b.kernel]),
                (node_bb, g.bb, vec![b.cout]),
            ];
            for (node, grad, shape) in found {
                if let (Some(node), Some(grad)) = (node, grad) {
                    grads.register::<Flex>(node.id, FlexTensor::from_data(TensorData::new(grad, shape)));
                }
            }
        }
    }

    #[derive(Debug)]
    struct UpCatBackward;

    impl Backward<Flex, 2> for UpCatBackward {
        /// Only the shape: the gradient does not depend on the values.
        type State = UpCatShape;

        fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
            let [node_coarse, node_skip] = ops.parents;
            let g = contiguous(grads.consume::<Flex>(&ops.node));
            let s = ops.state;
            let (dc, ds) = resample::up2_cat_backward(values(&g), &s);
            if let Some(node) = node_coarse {
                grads.register::<Flex>(node.id, from_vec(dc, [s.batch, s.coarse, s.h, s.w]));
            }
            if let Some(node) = node_skip {
                grads.register::<Flex>(node.id, from_vec(ds, [s.batch, s.skip, 2 * s.h, 2 * s.w]));
            }
        }
    }

    #[derive(Debug)]
    struct Down2Backward;

    impl Backward<Flex, 1> for Down2Backward {
        /// Only the shape: the gradient does not depend on the values.
        type State = ScaleShape;

        fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
            let [node] = ops.parents;
            let g = contiguous(grads.consume::<Flex>(&ops.node));
            let s = ops.state;
            if let Some(node) = node {
                let dx = scales::down2_backward(values(&g), &s);
                grads.register::<Flex>(node.id, from_vec(dx, [s.batch, s.channels, 2 * s.h, 2 * s.w]));
            }
        }
    }

    #[derive(Debug)]
    struct CombineScalesBackward;

    impl Backward<Flex, 3> for CombineScalesBackward {
        /// The three inputs (contiguous).
        type State = (FlexTensor, FlexTensor, FlexTensor);

        fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
            let g = contiguous(grads.consume::<Flex>(&ops.node));
            let (fine, alpha, coarse) = ops.state;
            let s = scale_shape(&fine);
            let d = scales::combine_backward(values(&g), values(&fine), values(&alpha), values(&coarse), &s);
            let shapes = [
                [s.batch, s.channels, 2 * s.h, 2 * s.w],
                [s.batch, 1, 2 * s.h, 2 * s.w],
                [s.batch, s.channels, s.h, s.w],
            ];
            for ((node, d), shape) in ops.parents.into_iter().zip(d).zip(shapes) {
                if let Some(node) = node {
                    grads.register::<Flex>(node.id, from_vec(d, shape));
                }
            }
        }
    }

    #[derive(Debug)]
    struct SoftmaxBackward;

    impl Backward<Flex, 1> for SoftmaxBackward {
        /// The output.
        type State = FlexTensor;

        fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
            let [node] = ops.parents;
            let g = contiguous(grads.consume::<Flex>(&ops.node));
            let y = ops.state;
            if let Some(node) = node {
                let [b, t, h, w] = y.shape().dims::<4>();
                let dx = kpa::softmax_taps_backward(values(&y), values(&g), b, t, h * w);
                grads.register::<Flex>(node.id, from_vec(dx, [b, t, h, w]));
            }
        }
    }

    #[derive(Debug)]
    struct Conv2dBackward;

    impl Backward<Flex, 3> for Conv2dBackward {
        /// The input and weight (contiguous), stride, padding, and the output when a ReLU
        /// followed.
        type State = (FlexTensor, FlexTensor, usize, usize, Option<FlexTensor>);

        fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
            let [node_x, node_weight, node_bias] = ops.parents;
            let mut dy = contiguous(grads.consume::<Flex>(&ops.node));
            let (x, weight, stride, pad, relu_out) = ops.state;
            let s = conv_shape(&x, &weight, stride, pad);
            let mut db = None;
            if let Some(y) = relu_out {
                let (masked, bias) = conv::relu_backward_with_bias(values(&dy), values(&y), &s);
                dy = from_vec(masked, y.shape().dims::<4>());
                db = Some(bias);
            }
            if let Some(node) = node_x {
                let dx = precision::conv_backward_input(values(&dy), values(&weight), &s);
                grads.register::<Flex>(node.id, from_vec(dx, [s.batch, s.cin, s.h, s.w]));
            }
            if let Some(node) = node_weight {
                let dw = precision::conv_backward_weight(values(&x), values(&dy), &s);
                grads.register::<Flex>(node.id, from_vec(dw, [s.cout, s.cin, s.kernel, s.kernel]));
            }
            if let Some(node) = node_bias {
                let db = db.unwrap_or_else(|| conv::backward_bias(values(&dy), &s));
                grads.register::<Flex>(node.id, from_vec(db, [s.cout]));
            }
        }
    }

    #[derive(Debug)]
    struct ApplyKernelsBackward;

    impl Backward<Flex, 2> for ApplyKernelsBackward {
        /// The image and weights (contiguous), the kernel side, and whether it is the splat form.
        type State = (FlexTensor, FlexTensor, usize, bool);

        fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
            let [node_img, node_weights] = ops.parents;
            let g = contiguous(grads.consume::<Flex>(&ops.node));
            let (img, weights, k, splat) = ops.state;
            let s = kpa_shape(&img, k);
            if let Some(node) = node_img {
                let f = if splat { kpa::splat_backward_image } else { kpa::backward_image };
                let d = f(values(&weights), values(&g), &s);
                grads.register::<Flex>(node.id, from_vec(d, [s.batch, s.channels, s.h, s.w]));
            }
            if let Some(node) = node_weights {
                let f = if splat {
                    kpa::splat_backward_weights
                } else {
                    kpa::backward_weights
                };
                let d = f(values(&img), values(&g), &s);
                grads.register::<Flex>(node.id, from_vec(d, [s.batch, k * k, s.h, s.w]));
            }
        }
    }

    impl<C: CheckpointStrategy> FlexOps for Autodiff<Flex, C> {
        fn fast_conv2d(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            bias: FloatTensor<Self>,
            stride: usize,
            pad: usize,
            relu: bool,
        ) -> FloatTensor<Self> {
            let nodes = [x.node(), weight.node(), bias.node()];
            let (x, weight, bias) = (
                contiguous(x.into_primitive()),
                contiguous(weight.into_primitive()),
                bias.into_primitive(),
            );
            match Conv2dBackward.prepare::<C>(nodes).compute_bound().stateful() {
                OpsKind::Tracked(prep) => {
                    let y = conv_forward(x.clone(), weight.clone(), bias, stride, pad, relu);
                    prep.finish((x, weight, stride, pad, relu.then(|| y.clone())), y)
                }
                OpsKind::UnTracked(prep) => prep.finish(conv_forward(x, weight, bias, stride, pad, relu)),
            }
        }

        fn fast_apply_kernels(img: FloatTensor<Self>, weights: FloatTensor<Self>, k: usize, splat: bool) -> FloatTensor<Self> {
            let nodes = [img.node(), weights.node()];
            let (img, weights) = (contiguous(img.into_primitive()), contiguous(weights.into_primitive()));
            match ApplyKernelsBackward.prepare::<C>(nodes).compute_bound().stateful() {
                OpsKind::Tracked(prep) => {
                    let y = kpa_forward(img.clone(), weights.clone(), k, splat);
                    prep.finish((img, weights, k, splat), y)
                }
                OpsKind::UnTracked(prep) => prep.finish(kpa_forward(img, weights, k, splat)),
            }
        }

        fn fast_up2_cat(coarse: FloatTensor<Self>, skip: FloatTensor<Self>) -> FloatTensor<Self> {
            let nodes = [coarse.node(), skip.node()];
            let (coarse, skip) = (coarse.into_primitive(), skip.into_primitive());
            match UpCatBackward.prepare::<C>(nodes).compute_bound().stateful() {
                OpsKind::Tracked(prep) => {
                    let s = up_cat_shape(&coarse, &skip);
                    prep.finish(s, up_cat_forward(coarse, skip))
                }
                OpsKind::UnTracked(prep) => prep.finish(up_cat_forward(coarse, skip)),
            }
        }

        fn fast_down2(x: FloatTensor<Self>) -> FloatTensor<Self> {
            let nodes = [x.node()];
            let x = contiguous(x.into_primitive());
            let y = down2_forward(&x);
            match Down2Backward.prepare::<C>(nodes).compute_bound().stateful() {
                OpsKind::Tracked(prep) => prep.finish(scale_shape(&x), y),
                OpsKind::UnTracked(prep) => prep.finish(y),
            }
        }

        fn fast_combine_scales(fine: FloatTensor<Self>, alpha: FloatTensor<Self>, coarse: FloatTensor<Self>) -> FloatTensor<Self> {
            let nodes = [fine.node(), alpha.node(), coarse.node()];
            let (fine, alpha, coarse) = (
                contiguous(fine.into_primitive()),
                contiguous(alpha.into_primitive()),
                contiguous(coarse.into_primitive()),
            );
            let y = combine_forward(&fine, &alpha, &coarse);
            match CombineScalesBackward.prepare::<C>(nodes).compute_bound().stateful() {
                OpsKind::Tracked(prep) => prep.finish((fine, alpha, coarse), y),
                OpsKind::UnTracked(prep) => prep.finish(y),
            }
        }

        fn fast_conv_chain(
            x: FloatTensor<Self>,
            wa: FloatTensor<Self>,
            ba: FloatTensor<Self>,
            wb: FloatTensor<Self>,
            bb: FloatTensor<Self>,
            s: ChainShape,
        ) -> FloatTensor<Self> {
            let nodes = [x.node(), wa.node(), ba.node(), wb.node(), bb.node()];
            let (x, wa, wb) = (
                contiguous(x.into_primitive()),
                contiguous(wa.into_primitive()),
                contiguous(wb.into_primitive()),
            );
            let (ba, bb) = (ba.into_primitive(), bb.into_primitive());
            match ConvChainBackward.prepare::<C>(nodes).compute_bound().stateful() {
                OpsKind::Tracked(prep) => {
                    let (y, mid) = chain_forward(x.clone(), &wa, ba, &wb, bb, &s);
                    let kept = s.relu_b.then(|| y.clone());
                    let state = ChainState {
                        x,
                        wa,
                        wb,
                        mid: std::sync::Arc::new(mid),
                        y: kept,
                        s,
                    };
                    prep.finish(state, y)
                }
                OpsKind::UnTracked(prep) => prep.finish(chain_forward(x, &wa, ba, &wb, bb, &s).0),
            }
        }

        fn fast_softmax_dim1(x: FloatTensor<Self>) -> FloatTensor<Self> {
            let nodes = [x.node()];
            let y = softmax_forward(x.into_primitive());
            match SoftmaxBackward.prepare::<C>(nodes).compute_bound().stateful() {
                OpsKind::Tracked(prep) => prep.finish(y.clone(), y),
                OpsKind::UnTracked(prep) => prep.finish(y),
            }
        }
    }

    pub(super) fn on_flex<const D: usize>(t: &Tensor<D>) -> bool {
        t.device().without_autodiff() == Device::flex() && t.dtype() == DType::F32
    }

    /// `(stride, padding)` when `conv` is a case the kernels cover, on a flex device.
    pub(super) fn conv_case(conv: &Conv2d, x: &Tensor<4>) -> Option<(usize, usize)> {
        let s = case_shape(conv, x.dims())?;
        on_flex(x).then_some((s.stride, s.pad))
    }

    /// The shapes of `a`, its ReLU, then `b` (and a ReLU with `relu_b`) as one op, when both are
    /// cases the kernels cover and `b` reads `a`'s output, on a flex device.
    pub(super) fn chain_case(a: &Conv2d, b: &Conv2d, x: &Tensor<4>, relu_b: bool) -> Option<ChainShape> {
        let sa = case_shape(a, x.dims())?;
        let sb = case_shape(b, [sa.batch, sa.cout, sa.out_h(), sa.out_w()])?;
        on_flex(x).then_some(ChainShape { a: sa, b: sb, relu_b })
    }

    /// The shape of `conv` on an input of `dims` when the kernels cover it: a square kernel and
    /// stride, the same padding on every side, one group, no dilation, a bias.
    fn case_shape(conv: &Conv2d, [batch, cin, h, w]: [usize; 4]) -> Option<ConvShape> {
        let square = conv.kernel_size[0] == conv.kernel_size[1] && conv.stride[0] == conv.stride[1];
        let pad = match &conv.padding {
            PaddingConfig2d::Valid => 0,
            PaddingConfig2d::Explicit(t, l, b, r) if t == l && l == b && b == r => *t,
            _ => return None,
        };
        let plain = conv.groups == 1 && conv.dilation == [1, 1] && conv.bias.is_some();
        let [cout, wcin, kernel, _] = conv.weight.dims();
        let shape = ConvShape {
            batch,
            cin,
            cout,
            h,
            w,
            kernel,
            stride: conv.stride[0],
            pad,
        };
        // Shapes the kernels do not cover (an input smaller than the kernel, a channel
        // mismatch) go to Burn, which reports them in its own terms.
        let fits = shape.is_valid() && wcin == cin;
        (square && plain && fits).then_some(shape)
    }

    pub(super) fn conv_chain(a: &Conv2d, b: &Conv2d, x: Tensor<4>, s: ChainShape) -> Tensor<4> {
        let bias = |c: &Conv2d| c.bias.as_ref().expect("chain_case checked the bias").val().into_dispatch();
        let y = <Dispatch as FlexOps>::fast_conv_chain(
            x.into_dispatch(),
            a.weight.val().into_dispatch(),
            bias(a),
            b.weight.val().into_dispatch(),
            bias(b),
            s,
        );
        Tensor::from_dispatch(y)
    }

    pub(super) fn conv2d(conv: &Conv2d, x: Tensor<4>, stride: usize, pad: usize, relu: bool) -> Tensor<4> {
        let bias = conv.bias.as_ref().expect("conv_case checked the bias").val();
        let y = <Dispatch as FlexOps>::fast_conv2d(
            x.into_dispatch(),
            conv.weight.val().into_dispatch(),
            bias.into_dispatch(),
            stride,
            pad,
            relu,
        );
        Tensor::from_dispatch(y)
    }

    pub(super) fn up2_cat(coarse: &Tensor<4>, skip: &Tensor<4>) -> Option<Tensor<4>> {
        let ([b, _, h, w], [bs, _, hs, ws]) = (coarse.dims(), skip.dims());
        let fits = b == bs && hs == 2 * h && ws == 2 * w;
        (fits && on_flex(coarse) && on_flex(skip)).then(|| {
            let y = <Dispatch as FlexOps>::fast_up2_cat(coarse.clone().into_dispatch(), skip.clone().into_dispatch());
            Tensor::from_dispatch(y)
        })
    }

    pub(super) fn softmax_dim1(x: Tensor<4>) -> Tensor<4> {
        Tensor::from_dispatch(<Dispatch as FlexOps>::fast_softmax_dim1(x.into_dispatch()))
    }

    pub(super) fn down2(x: &Tensor<4>) -> Option<Tensor<4>> {
        let [_, _, h, w] = x.dims();
        (h % 2 == 0 && w % 2 == 0 && h * w > 0 && on_flex(x))
            .then(|| Tensor::from_dispatch(<Dispatch as FlexOps>::fast_down2(x.clone().into_dispatch())))
    }

    pub(super) fn combine_scales(fine: &Tensor<4>, alpha: &Tensor<4>, coarse: &Tensor<4>) -> Option<Tensor<4>> {
        let [b, c, h, w] = coarse.dims();
        let fits = fine.dims() == [b, c, 2 * h, 2 * w] && alpha.dims() == [b, 1, 2 * h, 2 * w] && b * c * h * w > 0;
        (fits && on_flex(fine) && on_flex(alpha) && on_flex(coarse)).then(|| {
            let y = <Dispatch as FlexOps>::fast_combine_scales(
                fine.clone().into_dispatch(),
                alpha.clone().into_dispatch(),
                coarse.clone().into_dispatch(),
            );
            Tensor::from_dispatch(y)
        })
    }

    pub(super) fn apply_kernels(img: &Tensor<4>, weights: &Tensor<4>, k: usize, splat: bool) -> Option<Tensor<4>> {
        let [b, _, h, w] = img.dims();
        let fits = weights.dims() == [b, k * k, h, w] && k % 2 == 1;
        (fits && on_flex(img) && on_flex(weights)).then(|| {
            let (img, weights) = (img.clone().into_dispatch(), weights.clone().into_dispatch());
            let y = <Dispatch as FlexOps>::fast_apply_kernels(img, weights, k, splat);
            Tensor::from_dispatch(y)
        })
    }
}

/// Whether `t` is an f32 tensor on the flex CPU device (with autodiff or without): where the
/// project's kernels run.
pub fn is_flex_f32<const D: usize>(t: &Tensor<D>) -> bool {
    #[cfg(feature = "flex")]
    return flex::on_flex(t);
    #[cfg(not(feature = "flex"))]
    return false;
}

/// `softmax(x, 1)` for `[B, C, H, W]`; on flex the project's kernel (`kpa::softmax_taps`).
pub fn softmax_dim1(x: Tensor<4>) -> Tensor<4> {
    #[cfg(feature = "flex")]
    if flex::on_flex(&x) {
        return flex::softmax_dim1(x);
    }
    burn::tensor::activation::softmax(x, 1)
}

/// 2x2 average down-sampling `[B, C, H, W] -> [B, C, H/2, W/2]` as the project's pass
/// (`scales::down2`), when `x` is on flex with an even height and width; else None (for Burn's
/// `avg_pool2d`).
pub fn try_down2(x: &Tensor<4>) -> Option<Tensor<4>> {
    #[cfg(feature = "flex")]
    return flex::down2(x);
    #[cfg(not(feature = "flex"))]
    return None;
}

/// KPAL's coarse-to-fine step, `fine - alpha up2(down2(fine)) + alpha up2(coarse)`, as the
/// project's pass (`scales::combine`) when all three are on flex and `fine` `[B, C, 2H, 2W]`,
/// `alpha` `[B, 1, 2H, 2W]` and `coarse` `[B, C, H, W]`, none of them empty; else None (for
/// Burn's ops).
pub fn try_combine_scales(fine: &Tensor<4>, alpha: &Tensor<4>, coarse: &Tensor<4>) -> Option<Tensor<4>> {
    #[cfg(feature = "flex")]
    return flex::combine_scales(fine, alpha, coarse);
    #[cfg(not(feature = "flex"))]
    return None;
}

/// Nearest-neighbour 2x up-sampling (Burn's interpolate). `[B, C, H, W] -> [B, C, 2H, 2W]`
pub fn up2(x: Tensor<4>) -> Tensor<4> {
    use burn::tensor::module::interpolate;
    use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
    let [_, _, h, w] = x.dims();
    interpolate(
        x,
        InterpolateOptions::new(InterpolateMode::Nearest).with_output_size([2 * h, 2 * w]),
    )
}

/// `cat([up2(coarse), skip], 1)` (the U-Net decoder's skip join): one op
/// on flex when `skip` is `coarse`'s batch at twice its size, else Burn's interpolate and cat.
pub fn up2_cat(coarse: Tensor<4>, skip: Tensor<4>) -> Tensor<4> {
    #[cfg(feature = "flex")]
    if let Some(y) = flex::up2_cat(&coarse, &skip) {
        return y;
    }
    Tensor::cat(vec![up2(coarse), skip], 1)
}

/// `Conv2d::forward`, on the project's kernels where they apply.
pub trait ConvForward {
    /// `[B, Cin, H, W] -> [B, Cout, H', W']`, the same result as `Conv2d::forward`.
    fn forward_fast(&self, x: Tensor<4>) -> Tensor<4>;
    /// `relu(forward(x))`, one fused op on flex (no separate pass or graph node for the ReLU).
    fn forward_fast_relu(&self, x: Tensor<4>) -> Tensor<4>;
}

impl ConvForward for Conv2d {
    fn forward_fast(&self, x: Tensor<4>) -> Tensor<4> {
        let out = conv_fast(self, x, false);
        tally_conv(self, out.dims());
        out
    }

    fn forward_fast_relu(&self, x: Tensor<4>) -> Tensor<4> {
        let out = conv_fast(self, x, true);
        tally_conv(self, out.dims());
        out
    }
}

/// `relu(a(x))` read only by `b`, then a ReLU with `relu_b`: two convolutions in a row (a U-Net
/// level's two, a residual block's) as one op on flex, whose intermediate the bf16 mode keeps
/// as bf16 ([`chain`]); elsewhere the two convolutions as [`ConvForward`] runs them.
pub fn conv_chain(a: &Conv2d, b: &Conv2d, x: Tensor<4>, relu_b: bool) -> Tensor<4> {
    #[cfg(feature = "flex")]
    if let Some(s) = chain_shape(a, b, &x, relu_b) {
        let y = flex::conv_chain(a, b, x, s);
        tally_conv(a, [s.a.batch, s.a.cout, s.a.out_h(), s.a.out_w()]);
        tally_conv(b, y.dims());
        return y;
    }
    let mid = a.forward_fast_relu(x);
    if relu_b {
        b.forward_fast_relu(mid)
    } else {
        b.forward_fast(mid)
    }
}

/// The shapes [`conv_chain`] runs as one op on `x`, where it does: on a flex device, both
/// convolutions cases the kernels cover, `b` reading `a`'s output.
pub fn chain_shape(a: &Conv2d, b: &Conv2d, x: &Tensor<4>, relu_b: bool) -> Option<chain::ChainShape> {
    #[cfg(feature = "flex")]
    return flex::chain_case(a, b, x, relu_b);
    #[cfg(not(feature = "flex"))]
    {
        let _ = (a, b, x, relu_b);
        None
    }
}

fn conv_fast(conv: &Conv2d, x: Tensor<4>, relu: bool) -> Tensor<4> {
    #[cfg(feature = "flex")]
    if let Some((stride, pad)) = flex::conv_case(conv, &x) {
        return flex::conv2d(conv, x, stride, pad, relu);
    }
    let y = conv.forward(x);
    if relu {
        burn::tensor::activation::relu(y)
    } else {
        y
    }
}

thread_local! {
    /// The convolution FLOPs counted on this thread (None: not counting).
    static CONV_FLOPS: std::cell::Cell<Option<f64>> = const { std::cell::Cell::new(None) };
}

/// 2 FLOPs per multiply-add of `conv` for an output of `dims`, when counting.
fn tally_conv(conv: &Conv2d, [b, oc, oh, ow]: [usize; 4]) {
    CONV_FLOPS.with(|c| {
        if let Some(n) = c.get() {
            let [cout, cin_per_group, kh, kw] = conv.weight.dims();
            debug_assert_eq!(oc, cout);
            let macs = (cout * cin_per_group * kh * kw) as f64 * (b * oh * ow) as f64;
            c.set(Some(n + 2.0 * macs));
        }
    });
}

/// Run `f` and count the FLOPs of every convolution it runs on this thread through
/// [`ConvForward`] (every convolution of the networks; 2 FLOPs per multiply-add).
pub fn count_conv_flops<R>(f: impl FnOnce() -> R) -> (R, f64) {
    let outer = CONV_FLOPS.with(|c| c.replace(Some(0.0)));
    let r = f();
    let n = CONV_FLOPS.with(|c| c.replace(outer.map(|o| o + c.get().unwrap_or(0.0))));
    (r, n.unwrap_or(0.0))
}

/// Per-pixel kernels on the project's kernel (see `model::kernels::apply_kernels`), when both
/// tensors are f32 on a flex device, the kernel side is odd and the shapes agree; `None` otherwise.
pub fn try_apply_kernels(img: &Tensor<4>, weights: &Tensor<4>, k: usize) -> Option<Tensor<4>> {
    #[cfg(feature = "flex")]
    return flex::apply_kernels(img, weights, k, false);
    #[cfg(not(feature = "flex"))]
    {
        let _ = (img, weights, k);
        None
    }
}

/// The original S-LD's splat filter on the project's kernel (see `model::sld::splat`), under
/// the same conditions as [`try_apply_kernels`].
pub fn try_splat(img: &Tensor<4>, weights: &Tensor<4>, k: usize) -> Option<Tensor<4>> {
    #[cfg(feature = "flex")]
    return flex::apply_kernels(img, weights, k, true);
    #[cfg(not(feature = "flex"))]
    {
        let _ = (img, weights, k);
        None
    }
}

#[cfg(all(test, feature = "flex"))]
mod tests {
    use super::flex::conv_case;
    use super::*;
    use crate::model::blocks::{conv1, conv3, down2};
    use crate::model::seeded;
    use burn::tensor::TensorData;

    fn pseudo(dims: [usize; 4], seed: u64, dev: &Device) -> Tensor<4> {
        let mut rng = crate::rng::Rng::new(seed);
        let v: Vec<f32> = (0..dims.iter().product::<usize>()).map(|_| rng.f32() * 2.0 - 1.0).collect();
        Tensor::from_data(TensorData::new(v, dims), dev)
    }

    fn max_rel(a: Tensor<4>, b: Tensor<4>) -> f32 {
        let scale = b.clone().abs().max().into_scalar::<f32>().max(1e-6);
        (a - b).abs().max().into_scalar::<f32>() / scale
    }

    /// Each kind the model uses, with and without the fused ReLU, on autodiff flex: output and
    /// every gradient equal Burn's own Conv2d (+ relu) path, and gradients reach x, weight and
    /// bias.
    #[test]
    fn matches_burn_conv2d_with_gradients() {
        let dev = Device::flex().autodiff();
        let kinds = seeded(&dev, 30, || {
            [(conv3(5, 7, &dev), 5, 12), (conv1(6, 3, &dev), 6, 8), (down2(4, 8, &dev), 4, 10)]
        });
        for (i, ((conv, cin, h), relu)) in kinds.into_iter().flat_map(|k| [(k.clone(), false), (k, true)]).enumerate() {
            assert!(conv_case(&conv, &pseudo([1, cin, h, h], 0, &dev)).is_some());
            let x = pseudo([2, cin, h, h + 2], i as u64, &dev).require_grad();
            let (ours, burns) = if relu {
                (
                    conv.forward_fast_relu(x.clone()),
                    burn::tensor::activation::relu(conv.forward(x.clone())),
                )
            } else {
                (conv.forward_fast(x.clone()), conv.forward(x.clone()))
            };
            assert!(max_rel(ours.clone(), burns.clone()) < 1e-5);
            let g = pseudo(ours.dims(), 100 + i as u64, &dev);
            let ga = (ours * g.clone()).sum().backward();
            let gb = (burns * g).sum().backward();
            let grad = |t: &Tensor<4>, gr| t.grad(gr).expect("a gradient");
            assert!(max_rel(grad(&x, &ga), grad(&x, &gb)) < 1e-5, "dx, case {i}");
            let w = conv.weight.val();
            assert!(max_rel(grad(&w, &ga), grad(&w, &gb)) < 1e-5, "dw, case {i}");
            let b = conv.bias.as_ref().unwrap().val();
            let (bb, ba) = (b.grad(&gb).unwrap(), b.grad(&ga).unwrap());
            let scale = bb.clone().abs().max().into_scalar::<f32>();
            assert!((ba - bb).abs().max().into_scalar::<f32>() <= 1e-5 * scale, "db, case {i}");
        }
    }

    /// Two convolutions as one op ([`conv_chain`]) give the bits of the two as separate ops, the
    /// output and the gradients of the input, both weights and both biases, with and without
    /// the second ReLU, with an input that needs no gradient (a network's own input), a first
    /// convolution whose parameters need none, and only the second's parameters tracked, in this
    /// process's precision (f32: the lib tests select no other; the bf16 chain is compared in
    /// `tests/bf16.rs`); without autodiff too. A second convolution that does not read the
    /// first's output is left to Burn (which reports the mismatch).
    #[test]
    fn a_chain_of_two_convolutions_matches_the_two() {
        let dev = Device::flex().autodiff();
        let (a, b) = seeded(&dev, 40, || (conv3(5, 8, &dev), conv3(8, 6, &dev)));
        let bits = |t: Tensor<4>| -> Vec<u32> { t.into_data().try_into_vec::<f32>().unwrap().iter().map(|v| v.to_bits()).collect() };
        let bits1 = |t: Tensor<1>| -> Vec<u32> { t.into_data().try_into_vec::<f32>().unwrap().iter().map(|v| v.to_bits()).collect() };
        // (second ReLU, the input needs a gradient, the first convolution's parameters do).
        for (relu_b, x_grad, a_grad) in [
            (false, true, true),
            (true, true, true),
            (true, false, true),
            (true, true, false),
            (false, false, false),
        ] {
            let case = format!("relu_b {relu_b}, dx {x_grad}, first {a_grad}");
            let x = pseudo([2, 5, 9, 11], 7, &dev);
            let x = if x_grad { x.require_grad() } else { x };
            let a = if a_grad { a.clone() } else { a.clone().no_grad() };
            assert!(chain_shape(&a, &b, &x, relu_b).is_some(), "{case}: one op");
            let ours = conv_chain(&a, &b, x.clone(), relu_b);
            let mid = a.forward_fast_relu(x.clone());
            let two = if relu_b { b.forward_fast_relu(mid) } else { b.forward_fast(mid) };
            assert_eq!(bits(ours.clone()), bits(two.clone()), "{case}: output");
            let g = pseudo(ours.dims(), 8, &dev);
            let (ga, gb) = ((ours * g.clone()).sum().backward(), (two * g).sum().backward());
            match (x.grad(&ga), x.grad(&gb)) {
                (Some(ours), Some(theirs)) => assert_eq!(bits(ours), bits(theirs), "{case}: dx"),
                (None, None) => assert!(!x_grad, "{case}: no dx"),
                _ => panic!("{case}: dx from one side only"),
            }
            for (name, conv, tracked) in [("a", &a, a_grad), ("b", &b, true)] {
                let (w, bias) = (conv.weight.val(), conv.bias.as_ref().unwrap().val());
                if !tracked {
                    assert!(w.grad(&ga).is_none() && bias.grad(&ga).is_none(), "{case}: no gradient of {name}");
                    continue;
                }
                assert_eq!(bits(w.grad(&ga).unwrap()), bits(w.grad(&gb).unwrap()), "{case}: dw {name}");
                assert_eq!(bits1(bias.grad(&ga).unwrap()), bits1(bias.grad(&gb).unwrap()), "{case}: db {name}");
            }
        }
        let plain = Device::flex();
        let (a, b) = seeded(&plain, 41, || (conv3(5, 8, &plain), conv3(8, 6, &plain)));
        let x = pseudo([1, 5, 6, 7], 9, &plain);
        assert_eq!(
            bits(conv_chain(&a, &b, x.clone(), true)),
            bits(b.forward_fast_relu(a.forward_fast_relu(x.clone())))
        );
        let other = seeded(&plain, 42, || conv3(7, 6, &plain));
        assert!(chain_shape(&a, &other, &x, true).is_none(), "7 input channels after 8 outputs");
    }

    #[test]
    fn other_cases_fall_back_to_burn() {
        let dev = Device::flex();
        let x = pseudo([1, 2, 6, 6], 1, &dev);
        let no_bias = seeded(&dev, 31, || {
            burn::nn::conv::Conv2dConfig::new([2, 3], [3, 3]).with_bias(false).init(&dev)
        });
        assert!(conv_case(&no_bias, &x).is_none());
        let dilated = seeded(&dev, 32, || {
            burn::nn::conv::Conv2dConfig::new([2, 3], [3, 3]).with_dilation([2, 2]).init(&dev)
        });
        assert!(conv_case(&dilated, &x).is_none());
        let conv = seeded(&dev, 33, || conv3(2, 3, &dev));
        assert!(conv_case(&conv, &x).is_some());
        assert!(conv_case(&conv, &pseudo([1, 4, 6, 6], 2, &dev)).is_none(), "channel mismatch");
        let big = seeded(&dev, 34, || burn::nn::conv::Conv2dConfig::new([2, 3], [9, 9]).init(&dev));
        assert!(conv_case(&big, &x).is_none(), "kernel larger than the input");
        assert!(max_rel(no_bias.forward_fast(x.clone()), no_bias.forward(x)) == 0.0);
    }

    /// The fused kernel application and splat equal the composed ones (model::kernels,
    /// model::sld), output and both gradients, with the image also requiring a gradient as
    /// Ours' components do.
    #[test]
    fn kernel_ops_match_composed_ops() {
        use crate::model::{kernels::apply_kernels_composed, sld::splat_composed};
        type Op = fn(&Tensor<4>, &Tensor<4>, usize) -> Option<Tensor<4>>;
        type Composed = fn(Tensor<4>, Tensor<4>, usize) -> Tensor<4>;
        let ops: [(&str, Op, Composed); 2] = [
            ("apply", try_apply_kernels, apply_kernels_composed),
            ("splat", try_splat, splat_composed),
        ];
        let dev = Device::flex().autodiff();
        let (b, c, h, w, k) = (2, 3, 7, 9, 5);
        for (i, (name, fast, composed)) in ops.into_iter().enumerate() {
            let img = pseudo([b, c, h, w], 1 + i as u64, &dev).require_grad();
            let weights = pseudo([b, k * k, h, w], 2 + i as u64, &dev).require_grad();
            let ours = fast(&img, &weights, k).expect("the flex path");
            let reference = composed(img.clone(), weights.clone(), k);
            assert!(max_rel(ours.clone(), reference.clone()) < 1e-5, "{name}");
            let g = pseudo([b, c, h, w], 3, &dev);
            let (ga, gb) = ((ours * g.clone()).sum().backward(), (reference * g).sum().backward());
            assert!(max_rel(img.grad(&ga).unwrap(), img.grad(&gb).unwrap()) < 1e-5, "{name} d img");
            assert!(
                max_rel(weights.grad(&ga).unwrap(), weights.grad(&gb).unwrap()) < 1e-5,
                "{name} d weights"
            );
            assert!(
                fast(&img, &weights, 3).is_none(),
                "{name}: a shape mismatch takes the composed path"
            );
        }
    }

    /// Output and both gradients equal Burn's interpolate + cat; a size mismatch falls back.
    #[test]
    fn up2_cat_matches_burn_with_gradients() {
        let dev = Device::flex().autodiff();
        let coarse = pseudo([2, 3, 4, 5], 6, &dev).require_grad();
        let skip = pseudo([2, 2, 8, 10], 7, &dev).require_grad();
        let ours = up2_cat(coarse.clone(), skip.clone());
        let burns = Tensor::cat(vec![crate::model::blocks::up2(coarse.clone()), skip.clone()], 1);
        assert_eq!(ours.dims(), [2, 5, 8, 10]);
        assert!(max_rel(ours.clone(), burns.clone()) == 0.0);
        let g = pseudo([2, 5, 8, 10], 8, &dev);
        let (ga, gb) = ((ours * g.clone()).sum().backward(), (burns * g).sum().backward());
        assert!(max_rel(coarse.grad(&ga).unwrap(), coarse.grad(&gb).unwrap()) < 1e-6);
        assert!(max_rel(skip.grad(&ga).unwrap(), skip.grad(&gb).unwrap()) == 0.0);
        assert!(super::flex::up2_cat(&coarse, &pseudo([2, 2, 8, 9], 9, &dev)).is_none());
    }

    /// KPAL's down-sampling and coarse-to-fine step give Burn's composition's bits (the same
    /// f32 operations), and so do their gradients; on autodiff and on plain flex; odd sizes and
    /// mismatched shapes fall back.
    #[test]
    fn scale_ops_match_burn_with_gradients() {
        use crate::model::kernels::{combine_step, down_avg_composed};
        let bits = |t: Tensor<4>| -> Vec<u32> { t.into_data().try_into_vec::<f32>().unwrap().iter().map(|v| v.to_bits()).collect() };
        let dev = Device::flex().autodiff();
        let fine = pseudo([2, 3, 8, 10], 11, &dev).require_grad();
        let alpha = pseudo([2, 1, 8, 10], 12, &dev).require_grad();
        let coarse = pseudo([2, 3, 4, 5], 13, &dev).require_grad();
        let ours = try_down2(&fine).expect("the flex path");
        let burns = down_avg_composed(fine.clone());
        assert_eq!(bits(ours.clone()), bits(burns.clone()), "down2");
        let g = pseudo([2, 3, 4, 5], 14, &dev);
        let (ga, gb) = ((ours * g.clone()).sum().backward(), (burns * g).sum().backward());
        assert_eq!(bits(fine.grad(&ga).unwrap()), bits(fine.grad(&gb).unwrap()), "d down2");
        let ours = try_combine_scales(&fine, &alpha, &coarse).expect("the flex path");
        let burns = combine_step(fine.clone(), alpha.clone(), coarse.clone());
        assert_eq!(bits(ours.clone()), bits(burns.clone()), "combine");
        let g = pseudo([2, 3, 8, 10], 15, &dev);
        let (ga, gb) = ((ours * g.clone()).sum().backward(), (burns * g).sum().backward());
        for (name, x) in [("fine", &fine), ("alpha", &alpha), ("coarse", &coarse)] {
            assert_eq!(bits(x.grad(&ga).unwrap()), bits(x.grad(&gb).unwrap()), "d {name}");
        }
        let plain = Device::flex();
        let (f, a, c) = (
            pseudo([1, 2, 6, 4], 16, &plain),
            pseudo([1, 1, 6, 4], 17, &plain),
            pseudo([1, 2, 3, 2], 18, &plain),
        );
        assert_eq!(bits(try_down2(&f).unwrap()), bits(down_avg_composed(f.clone())));
        assert_eq!(
            bits(try_combine_scales(&f, &a, &c).unwrap()),
            bits(combine_step(f.clone(), a.clone(), c.clone()))
        );
        assert!(try_down2(&pseudo([1, 2, 5, 4], 19, &plain)).is_none(), "an odd height");
        assert!(
            try_combine_scales(&f, &pseudo([1, 2, 6, 4], 20, &plain), &c).is_none(),
            "alpha of two channels"
        );
        assert!(
            try_combine_scales(&f, &a, &pseudo([1, 2, 3, 3], 21, &plain)).is_none(),
            "coarse not half the size"
        );
        let empty = |dims: [usize; 4]| Tensor::<4>::zeros(dims, &plain);
        assert!(
            try_combine_scales(&empty([1, 0, 6, 4]), &a, &empty([1, 0, 3, 2])).is_none(),
            "no channels"
        );
    }

    #[test]
    fn softmax_dim1_matches_burn_with_gradient() {
        let dev = Device::flex().autodiff();
        let x = (pseudo([2, 9, 5, 6], 4, &dev) * 10.0).require_grad();
        let (ours, burns) = (softmax_dim1(x.clone()), burn::tensor::activation::softmax(x.clone(), 1));
        assert!(max_rel(ours.clone(), burns.clone()) < 1e-5);
        let g = pseudo([2, 9, 5, 6], 5, &dev);
        let (ga, gb) = ((ours * g.clone()).sum().backward(), (burns * g).sum().backward());
        assert!(max_rel(x.grad(&ga).unwrap(), x.grad(&gb).unwrap()) < 1e-5);
    }
}
