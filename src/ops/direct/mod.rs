//! f32 passes of 3x3, stride-1, size-preserving convolutions straight from the rows, without
//! im2col, on CPUs with AVX-512F. Narrow layers spend much of an im2col pass in the copy: a
//! patch element of a 12 -> 12 layer feeds only 12 multiply-adds. Here each task copies its
//! rows once, with their zero border, into a buffer that stays in the caches, and a kernel
//! reads every tap from that copy at a fixed offset.
//!
//! - [`forward`]: the forward pass, and with it the input gradient (a convolution of the same
//!   kind, on the flipped weights), where the output channels come in blocks of 8 or 12;
//! - [`weight`]: the weight gradient, any channel counts.
//!
//! [`conv`](super::conv) dispatches to them where they apply and runs im2col otherwise.

pub(super) mod forward;
pub(super) mod weight;
