//! The convolution hot path on burn-flex, as a Burn backend extension.
//!
//! Profiling a training step (docs/benchmarks.md) put about 70% of the time in burn-flex's
//! convolution: its im2col and layout copies, not the arithmetic. [`kernel`] computes the same
//! convolutions on L2-sized im2col tiles with one gemm each, forward and backward. This module
//! wires it into Burn: the `FastConvBackend` extension (Flex, and `Autodiff<Flex>` with its own
//! backward pass) and [`ConvForward::forward_fast`] for `burn::nn::conv::Conv2d`, which takes
//! that path on a flex device and `Conv2d::forward` on every other backend (wgpu, tch, ndarray).
//! Parameters and records are those of `Conv2d`, so checkpoints are unchanged.

pub mod kernel;

use burn::nn::conv::Conv2d;
use burn::prelude::*;

#[cfg(feature = "flex")]
mod flex_ops {
    use super::kernel::{self, ConvShape};
    use burn::backend::autodiff::checkpoint::base::Checkpointer;
    use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
    use burn::backend::autodiff::grads::Gradients;
    use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
    use burn::backend::flex::{Flex, FlexTensor};
    use burn::backend::tensor::FloatTensor;
    use burn::backend::{backend_extension, Autodiff, Backend, TensorMetadata};
    use burn::nn::conv::Conv2d;
    use burn::nn::PaddingConfig2d;
    use burn::prelude::*;
    use burn::tensor::{DType, TensorData};

    #[backend_extension(Flex, Autodiff)]
    pub trait FastConvBackend: Backend {
        /// `conv2d(x, weight) + bias` for NCHW f32 tensors, a square kernel, one group, no
        /// dilation, the same stride and padding on both axes.
        fn fast_conv2d(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            bias: FloatTensor<Self>,
            stride: usize,
            pad: usize,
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
        t.as_slice::<f32>().expect("fastconv: a contiguous f32 tensor")
    }

    fn from_vec(v: Vec<f32>, shape: [usize; 4]) -> FlexTensor {
        FlexTensor::from_data(TensorData::new(v, shape))
    }

    fn conv_shape(x: &FlexTensor, weight: &FlexTensor, stride: usize, pad: usize) -> ConvShape {
        let [batch, cin, h, w] = x.shape().dims::<4>();
        let [cout, _, kernel, _] = weight.shape().dims::<4>();
        ConvShape { batch, cin, cout, h, w, kernel, stride, pad }
    }

    fn forward_flex(x: FlexTensor, weight: FlexTensor, bias: FlexTensor, stride: usize, pad: usize) -> FlexTensor {
        let (x, weight, bias) = (contiguous(x), contiguous(weight), contiguous(bias));
        let s = conv_shape(&x, &weight, stride, pad);
        let y = kernel::forward(values(&x), values(&weight), Some(values(&bias)), &s);
        from_vec(y, [s.batch, s.cout, s.out_h(), s.out_w()])
    }

    impl FastConvBackend for Flex {
        fn fast_conv2d(x: FlexTensor, weight: FlexTensor, bias: FlexTensor, stride: usize, pad: usize) -> FlexTensor {
            forward_flex(x, weight, bias, stride, pad)
        }
    }

    #[derive(Debug)]
    struct FastConv2dBackward;

    impl Backward<Flex, 3> for FastConv2dBackward {
        /// The input and weight (contiguous), stride and padding.
        type State = (FlexTensor, FlexTensor, usize, usize);

        fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
            let [node_x, node_weight, node_bias] = ops.parents;
            let dy = contiguous(grads.consume::<Flex>(&ops.node));
            let (x, weight, stride, pad) = ops.state;
            let s = conv_shape(&x, &weight, stride, pad);
            if let Some(node) = node_x {
                let dx = kernel::backward_input(values(&dy), values(&weight), &s);
                grads.register::<Flex>(node.id, from_vec(dx, [s.batch, s.cin, s.h, s.w]));
            }
            if let Some(node) = node_weight {
                let dw = kernel::backward_weight(values(&x), values(&dy), &s);
                grads.register::<Flex>(node.id, from_vec(dw, [s.cout, s.cin, s.kernel, s.kernel]));
            }
            if let Some(node) = node_bias {
                let db = kernel::backward_bias(values(&dy), &s);
                grads.register::<Flex>(node.id, FlexTensor::from_data(TensorData::new(db, [s.cout])));
            }
        }
    }

    impl<C: CheckpointStrategy> FastConvBackend for Autodiff<Flex, C> {
        fn fast_conv2d(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            bias: FloatTensor<Self>,
            stride: usize,
            pad: usize,
        ) -> FloatTensor<Self> {
            let nodes = [x.node(), weight.node(), bias.node()];
            let (x, weight, bias) = (contiguous(x.into_primitive()), contiguous(weight.into_primitive()), bias.into_primitive());
            match FastConv2dBackward.prepare::<C>(nodes).compute_bound().stateful() {
                OpsKind::Tracked(prep) => {
                    let y = forward_flex(x.clone(), weight.clone(), bias, stride, pad);
                    prep.finish((x, weight, stride, pad), y)
                }
                OpsKind::UnTracked(prep) => prep.finish(forward_flex(x, weight, bias, stride, pad)),
            }
        }
    }

    /// `(stride, padding)` when `conv` is a case the kernels cover, on a flex device.
    pub(super) fn fast_case(conv: &Conv2d, x: &Tensor<4>) -> Option<(usize, usize)> {
        let on_flex = x.device().without_autodiff() == Device::flex();
        let square = conv.kernel_size[0] == conv.kernel_size[1] && conv.stride[0] == conv.stride[1];
        let pad = match &conv.padding {
            PaddingConfig2d::Valid => 0,
            PaddingConfig2d::Explicit(t, l, b, r) if t == l && l == b && b == r => *t,
            _ => return None,
        };
        let plain = conv.groups == 1 && conv.dilation == [1, 1] && conv.bias.is_some() && pad < conv.kernel_size[0];
        (on_flex && square && plain && x.dtype() == DType::F32).then_some((conv.stride[0], pad))
    }

    pub(super) fn conv(conv: &Conv2d, x: Tensor<4>, stride: usize, pad: usize) -> Tensor<4> {
        let bias = conv.bias.as_ref().expect("fast_case checked the bias").val();
        let y = <burn::backend::Dispatch as FastConvBackend>::fast_conv2d(
            x.into_dispatch(),
            conv.weight.val().into_dispatch(),
            bias.into_dispatch(),
            stride,
            pad,
        );
        Tensor::from_dispatch(y)
    }
}

/// `Conv2d::forward`, on the project's kernels where they apply.
pub trait ConvForward {
    /// `[B, Cin, H, W] -> [B, Cout, H', W']`, the same result as `Conv2d::forward`.
    fn forward_fast(&self, x: Tensor<4>) -> Tensor<4>;
}

impl ConvForward for Conv2d {
    fn forward_fast(&self, x: Tensor<4>) -> Tensor<4> {
        #[cfg(feature = "flex")]
        if let Some((stride, pad)) = flex_ops::fast_case(self, &x) {
            return flex_ops::conv(self, x, stride, pad);
        }
        self.forward(x)
    }
}

#[cfg(all(test, feature = "flex"))]
mod tests {
    use super::flex_ops::fast_case;
    use super::*;
    use burn::tensor::TensorData;
    use crate::model::blocks::{conv1, conv3, down2};

    fn pseudo(dims: [usize; 4], seed: u64, dev: &Device) -> Tensor<4> {
        let mut rng = crate::render::math::Rng::new(seed);
        let v: Vec<f32> = (0..dims.iter().product::<usize>()).map(|_| rng.f32() * 2.0 - 1.0).collect();
        Tensor::from_data(TensorData::new(v, dims), dev)
    }

    fn max_rel(a: Tensor<4>, b: Tensor<4>) -> f32 {
        let scale = b.clone().abs().max().into_scalar::<f32>().max(1e-6);
        (a - b).abs().max().into_scalar::<f32>() / scale
    }

    /// Each kind the model uses, on autodiff flex: output and every gradient equal Burn's own
    /// Conv2d path, and gradients reach x, weight and bias.
    #[test]
    fn matches_burn_conv2d_with_gradients() {
        let dev = Device::flex().autodiff();
        for (i, (conv, cin, h)) in [(conv3(5, 7, &dev), 5, 12), (conv1(6, 3, &dev), 6, 8), (down2(4, 8, &dev), 4, 10)].into_iter().enumerate() {
            assert!(fast_case(&conv, &pseudo([1, cin, h, h], 0, &dev)).is_some());
            let x = pseudo([2, cin, h, h + 2], i as u64, &dev).require_grad();
            let ours = conv.forward_fast(x.clone());
            let burns = conv.forward(x.clone());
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

    #[test]
    fn other_cases_fall_back_to_burn() {
        let dev = Device::flex();
        let x = pseudo([1, 2, 6, 6], 1, &dev);
        let no_bias = burn::nn::conv::Conv2dConfig::new([2, 3], [3, 3]).with_bias(false).init(&dev);
        assert!(fast_case(&no_bias, &x).is_none());
        let dilated = burn::nn::conv::Conv2dConfig::new([2, 3], [3, 3]).with_dilation([2, 2]).init(&dev);
        assert!(fast_case(&dilated, &x).is_none());
        assert!(max_rel(no_bias.forward_fast(x.clone()), no_bias.forward(x)) == 0.0);
    }
}
