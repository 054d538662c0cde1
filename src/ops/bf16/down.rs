//! The input gradient of a 2x2 stride-2 convolution (the U-Nets' down-sampling) in bf16. Its
//! patches do not overlap, so the gradient is a 1x1 convolution of `dy` into `4 cin` channels,
//! one per (input channel, tap), spread back onto the 2x2 patches (depth to space):
//! `dx[ci][2 oy + ky][2 ox + kx] = sum over co of w[co][ci][ky][kx] dy[co][oy][ox]`.
//! The 1x1 convolution runs on the direct passes; the f32 pass it replaces scattered a col2im.

use super::direct::{self, Channels};
use super::taps;
use crate::ops::conv::ConvShape;
use crate::ops::{chunks_written, write_copy};

/// Whether [`backward_input`] computes `s`'s input gradient: 2x2, stride 2, no padding, even
/// sides, and `cout` a multiple of 32 (the 1x1 convolution's input channels, for the direct
/// passes).
pub(super) fn applies(s: &ConvShape) -> bool {
    s.kernel == 2 && s.stride == 2 && s.pad == 0 && s.h % 2 == 0 && s.w % 2 == 0 && s.cout % 32 == 0
}

/// The 1x1 convolution of `dy` (`cout` channels at the output's size) into the `4 cin`
/// channels `ci * 4 + ky * 2 + kx`.
fn gradient_shape(s: &ConvShape) -> ConvShape {
    ConvShape {
        batch: s.batch,
        cin: s.cout,
        cout: 4 * s.cin,
        h: s.h / 2,
        w: s.w / 2,
        kernel: 1,
        stride: 1,
        pad: 0,
    }
}

/// The gradient of the input, `batch x cin x h x w`.
pub(super) fn backward_input(dy: &[f32], weight: &[f32], s: &ConvShape) -> Vec<f32> {
    assert!(
        applies(s),
        "internal: not a 2x2 stride-2 convolution for the bf16 input gradient: {s:?}"
    );
    let t = gradient_shape(s);
    let patches = direct::forward(Channels::all(dy, &t), &taps::down_input_gradient(weight, s), None, false, &t);
    depth_to_space(&patches, s)
}

/// `patches` (`batch x 4 cin x h/2 x w/2`) onto the 2x2 patches of `batch x cin x h x w`.
fn depth_to_space(patches: &[f32], s: &ConvShape) -> Vec<f32> {
    let (w, ow, ohw) = (s.w, s.w / 2, s.h / 2 * (s.w / 2));
    // SAFETY: every row of every plane is written: row 2 oy + ky from taps (ky, 0) and (ky, 1)
    // of row oy, interleaved.
    unsafe {
        chunks_written(s.input_len(), s.h * w, |plane, dst| {
            // Plane (b, ci) reads planes 4 (b cin + ci) + tap of the patches.
            let tap = |t: usize| &patches[(4 * plane + t) * ohw..][..ohw];
            for (y, row) in dst.chunks_exact_mut(w).enumerate() {
                let (oy, ky) = (y / 2, y % 2);
                let (left, right) = (&tap(2 * ky)[oy * ow..][..ow], &tap(2 * ky + 1)[oy * ow..][..ow]);
                for ((pair, &l), &r) in row.chunks_exact_mut(2).zip(left).zip(right) {
                    write_copy(pair, &[l, r]);
                }
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The spreading of the patches, element by element: plane `4 ci + 2 ky + kx`'s pixel
    /// (oy, ox) lands at (2 oy + ky, 2 ox + kx) of plane ci, for two images.
    #[test]
    fn depth_to_space_puts_each_tap_at_its_place() {
        let s = ConvShape {
            batch: 2,
            cin: 3,
            cout: 32,
            h: 4,
            w: 6,
            kernel: 2,
            stride: 2,
            pad: 0,
        };
        let (oh, ow) = (2, 3);
        let patches: Vec<f32> = (0..s.batch * 4 * s.cin * oh * ow).map(|i| i as f32).collect();
        let dx = depth_to_space(&patches, &s);
        for b in 0..s.batch {
            for ci in 0..s.cin {
                for y in 0..s.h {
                    for x in 0..s.w {
                        let t = (y % 2) * 2 + x % 2;
                        let want = patches[((b * s.cin + ci) * 4 + t) * oh * ow + (y / 2) * ow + x / 2];
                        assert_eq!(dx[((b * s.cin + ci) * s.h + y) * s.w + x], want, "[{b},{ci},{y},{x}]");
                    }
                }
            }
        }
    }
}
