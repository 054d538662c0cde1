//! The U-Net decoder's skip join on plain `f32` slices: `cat([up2(coarse), skip], 1)`, nearest
//! 2x up-sampling of the coarse features written straight into the concatenated tensor, and its
//! gradient. Burn computes the same as two ops (interpolate, then cat), each a full pass that
//! allocates its output, and burn-flex's nearest interpolation is a generic gather; together
//! they were about 5% of an Ours-C2 inference at cpu width in `perf`.
//!
//! Layouts are NCHW: `coarse` is `batch x cc x h x w`, `skip` is `batch x cs x 2h x 2w`, the
//! result `batch x (cc + cs) x 2h x 2w`.

use super::{chunks_written, write_copy};

/// The shape of one join.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct UpCatShape {
    pub batch: usize,
    /// Channels of the coarse (up-sampled) input, first in the result.
    pub coarse: usize,
    /// Channels of the skip input, after them.
    pub skip: usize,
    /// Size of the coarse input; the result is `2h x 2w`.
    pub h: usize,
    pub w: usize,
}

impl UpCatShape {
    fn fine_plane(&self) -> usize {
        4 * self.h * self.w
    }
    pub fn output_len(&self) -> usize {
        self.batch * (self.coarse + self.skip) * self.fine_plane()
    }
}

/// `cat([up2(coarse), skip], 1)`.
pub fn up2_cat(coarse: &[f32], skip: &[f32], s: &UpCatShape) -> Vec<f32> {
    let (hw, fine) = (s.h * s.w, s.fine_plane());
    assert_eq!(
        (coarse.len(), skip.len()),
        (s.batch * s.coarse * hw, s.batch * s.skip * fine),
        "up2_cat buffers do not match {s:?}"
    );
    let channels = s.coarse + s.skip;
    // SAFETY: every element of each fine plane is written: both rows of each coarse row's
    // pixels, or the skip plane whole.
    unsafe {
        chunks_written(s.output_len(), fine, |plane, dst| {
            let (b, c) = (plane / channels, plane % channels);
            if c < s.coarse {
                let src = &coarse[(b * s.coarse + c) * hw..][..hw];
                super::wide::avx2(
                    #[inline(always)]
                    || {
                        for (row, pairs) in src.chunks_exact(s.w).zip(dst.chunks_exact_mut(4 * s.w)) {
                            let (top, bottom) = pairs.split_at_mut(2 * s.w);
                            for (t, &v) in top.chunks_exact_mut(2).zip(row) {
                                t[0].write(v);
                                t[1].write(v);
                            }
                            // SAFETY: every element of `top` was written just above.
                            let top = &*(top as *const [std::mem::MaybeUninit<f32>] as *const [f32]);
                            write_copy(bottom, top);
                        }
                    },
                )
            } else {
                write_copy(dst, &skip[(b * s.skip + c - s.coarse) * fine..][..fine]);
            }
        })
    }
}

/// The gradients of [`up2_cat`] from the result's gradient `g`: for `coarse`, the sum of each
/// 2x2 block of its channels; for `skip`, its channels as they are.
pub fn up2_cat_backward(g: &[f32], s: &UpCatShape) -> (Vec<f32>, Vec<f32>) {
    let (hw, fine) = (s.h * s.w, s.fine_plane());
    assert_eq!(g.len(), s.output_len(), "up2_cat gradient does not match {s:?}");
    let channels = s.coarse + s.skip;
    let plane = |b: usize, c: usize| &g[(b * channels + c) * fine..][..fine];
    // SAFETY: each coarse plane's pixels are all written, each from its four fine pixels.
    let d_coarse = unsafe {
        chunks_written(s.batch * s.coarse * hw, hw, |p, dst| {
            let src = plane(p / s.coarse, p % s.coarse);
            super::wide::avx2(
                #[inline(always)]
                || {
                    for (row, fine_rows) in dst.chunks_exact_mut(s.w).zip(src.chunks_exact(4 * s.w)) {
                        let (top, bottom) = fine_rows.split_at(2 * s.w);
                        for ((d, t), b) in row.iter_mut().zip(top.chunks_exact(2)).zip(bottom.chunks_exact(2)) {
                            d.write((t[0] + t[1]) + (b[0] + b[1]));
                        }
                    }
                },
            )
        })
    };
    // SAFETY: each skip plane is copied whole.
    let d_skip = unsafe {
        chunks_written(s.batch * s.skip * fine, fine, |p, dst| {
            write_copy(dst, plane(p / s.skip, s.coarse + p % s.skip));
        })
    };
    (d_coarse, d_skip)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against the definition, element by element, on odd sizes and two images.
    #[test]
    fn up2_cat_and_its_gradient_match_the_definition() {
        let s = UpCatShape {
            batch: 2,
            coarse: 3,
            skip: 2,
            h: 3,
            w: 5,
        };
        let (hh, ww, ch) = (2 * s.h, 2 * s.w, s.coarse + s.skip);
        let coarse: Vec<f32> = (0..s.batch * s.coarse * s.h * s.w).map(|i| i as f32 * 0.5 - 7.0).collect();
        let skip: Vec<f32> = (0..s.batch * s.skip * hh * ww).map(|i| 100.0 + i as f32).collect();
        let out = up2_cat(&coarse, &skip, &s);
        let at = |b: usize, c: usize, y: usize, x: usize| ((b * ch + c) * hh + y) * ww + x;
        for b in 0..s.batch {
            for y in 0..hh {
                for x in 0..ww {
                    for c in 0..s.coarse {
                        let want = coarse[((b * s.coarse + c) * s.h + y / 2) * s.w + x / 2];
                        assert_eq!(out[at(b, c, y, x)], want, "coarse {b},{c},{y},{x}");
                    }
                    for c in 0..s.skip {
                        let want = skip[((b * s.skip + c) * hh + y) * ww + x];
                        assert_eq!(out[at(b, s.coarse + c, y, x)], want, "skip {b},{c},{y},{x}");
                    }
                }
            }
        }
        let g: Vec<f32> = (0..s.output_len()).map(|i| ((i * 37) % 11) as f32 - 5.0).collect();
        let (dc, ds) = up2_cat_backward(&g, &s);
        for b in 0..s.batch {
            for c in 0..s.coarse {
                for y in 0..s.h {
                    for x in 0..s.w {
                        let want: f32 = (0..4).map(|k| g[at(b, c, 2 * y + k / 2, 2 * x + k % 2)]).sum();
                        assert_eq!(dc[((b * s.coarse + c) * s.h + y) * s.w + x], want, "d coarse {b},{c},{y},{x}");
                    }
                }
            }
            for c in 0..s.skip {
                for y in 0..hh {
                    for x in 0..ww {
                        assert_eq!(ds[((b * s.skip + c) * hh + y) * ww + x], g[at(b, s.coarse + c, y, x)]);
                    }
                }
            }
        }
    }
}
