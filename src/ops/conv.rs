//! 2-D convolution on plain `f32` slices (NCHW, one group, no dilation, square kernel, stride
//! and padding): forward, input gradient, weight gradient and bias gradient.
//!
//! Every pass is im2col on a tile of output pixels (whole rows, or ranges within rows where one
//! row's patches overrun the budget) plus one gemm (the `gemm` crate, which also serves
//! burn-flex); the weight gradient does it per chunk of input channels. The tile is sized to
//! stay in L2, so the im2col copy costs one cache-resident write and read per element instead
//! of a trip to memory. The forward gemm's vectorised dimension is the tile's pixels (hundreds),
//! not the output channels (12 at cpu widths), so narrow layers keep the microkernel full. Tiles
//! run in parallel on rayon's pool; in the forward and input-gradient passes each tile owns its
//! output pixels, in the weight gradient each task its accumulator.

use super::SharedMut;
use rayon::prelude::*;

/// The shape of one convolution. Output size follows the usual floor rule.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvShape {
    pub batch: usize,
    pub cin: usize,
    pub cout: usize,
    pub h: usize,
    pub w: usize,
    pub kernel: usize,
    pub stride: usize,
    pub pad: usize,
}

/// Weights from which a kernel's rearrangement (flip, bf16 packing) runs in parallel.
pub(super) const PARALLEL_WEIGHTS: usize = 1 << 16;

/// `fill((i, row))` for every row `i` of `row_len` elements of `out`, a rearrangement of a
/// kernel of `weights` weights: in parallel from [`PARALLEL_WEIGHTS`] (590K at 256 channels, a
/// millisecond on one thread beside an 8 ms pass), on this thread below (the cpu width's 1296
/// are not worth a fork).
pub(super) fn rearrange_rows<T: Send>(out: &mut [T], row_len: usize, weights: usize, fill: impl Fn((usize, &mut [T])) + Sync + Send) {
    if weights >= PARALLEL_WEIGHTS {
        out.par_chunks_mut(row_len).enumerate().for_each(fill);
    } else {
        out.chunks_mut(row_len).enumerate().for_each(fill);
    }
}

/// Floats of one im2col tile (about 384 KiB: inside the L2 of current x86 cores).
const TILE_FLOATS: usize = 96 * 1024;
/// Fewest output pixels per tile: below this the gemm's per-call packing dominates.
const MIN_TILE_PIXELS: usize = 96;
/// Tiles per call to aim for at least, so both cores have work on small images.
const MIN_TILES: usize = 4;

impl ConvShape {
    pub fn out_h(&self) -> usize {
        (self.h + 2 * self.pad - self.kernel) / self.stride + 1
    }
    pub fn out_w(&self) -> usize {
        (self.w + 2 * self.pad - self.kernel) / self.stride + 1
    }
    /// Rows of the im2col matrix: `cin * kernel * kernel`.
    pub fn patch_len(&self) -> usize {
        self.cin * self.kernel * self.kernel
    }
    pub fn input_len(&self) -> usize {
        self.batch * self.cin * self.h * self.w
    }
    pub fn output_len(&self) -> usize {
        self.batch * self.cout * self.out_h() * self.out_w()
    }
    pub fn weight_len(&self) -> usize {
        self.cout * self.patch_len()
    }
    /// Whether the shape is one these kernels compute: a non-empty output and a kernel that fits
    /// the padded input.
    pub fn is_valid(&self) -> bool {
        self.kernel >= 1
            && self.stride >= 1
            && self.h + 2 * self.pad >= self.kernel
            && self.w + 2 * self.pad >= self.kernel
            && self.pad < self.kernel
            && self.batch * self.cin * self.cout > 0
    }
    /// A 1x1, stride-1, unpadded convolution is a plain gemm on the input: no im2col.
    pub(super) fn is_pointwise(&self) -> bool {
        self.kernel == 1 && self.stride == 1 && self.pad == 0
    }

    /// Whether the output rows are as wide as the input's at stride 1 ("same" padding, or a
    /// pointwise conv): then a tile's patches are the input planes shifted by one offset per
    /// tap, for any range of output pixels, and a tile may end inside a row.
    fn tiles_split_rows(&self) -> bool {
        self.stride == 1 && self.out_w() == self.w
    }

    /// Every tile of the output.
    pub(super) fn tiles(&self) -> Vec<Tile> {
        self.tiles_for_rows(self.patch_len())
    }

    /// [`tiles`](Self::tiles) for patch matrices of `rows` rows (a chunk of the input channels):
    /// whole output rows, or, where one row is at least twice the tile's pixel budget (the L2
    /// budget over `rows`, at least [`MIN_TILE_PIXELS`]) and
    /// [`tiles_split_rows`](Self::tiles_split_rows) allows, ranges of pixels across and within
    /// rows. (Whole rows only, a 256 px row of a 192-channel 3x3 layer was a 1.7 MiB tile, and
    /// that layer's forward fell from 113 GFLOP/s at 128 px to 97 at 256 px and 66 at 512 px on
    /// a Zen 3 with 512 KiB of L2: docs/benchmarks.md. Rows under twice the budget stay whole,
    /// as the paper-width layers' at 128 px, where shorter tiles measured no faster.)
    pub(super) fn tiles_for_rows(&self, rows: usize) -> Vec<Tile> {
        let (oh, ow) = (self.out_h(), self.out_w());
        let pixels = (TILE_FLOATS / rows).max(MIN_TILE_PIXELS);
        let per_batch = MIN_TILES.div_ceil(self.batch);
        // Tiles of a whole multiple of 16 pixels where the width allows: gemm-common then reads
        // a column-major im2col tile in place for narrow layers instead of packing it first.
        let count = (oh * ow).div_ceil(pixels).max(per_batch);
        let len = if 2 * pixels <= ow && self.tiles_split_rows() {
            (oh * ow).div_ceil(count).next_multiple_of(16)
        } else {
            let align = 16 / gcd(ow, 16);
            oh.div_ceil(count.min(oh)).next_multiple_of(align) * ow
        }
        .min(oh * ow);
        (0..self.batch)
            .flat_map(|b| {
                (0..oh * ow).step_by(len).map(move |p0| Tile {
                    b,
                    p0,
                    n: len.min(oh * ow - p0),
                })
            })
            .collect()
    }
}

/// One tile of a convolution's output: pixels `[p0, p0 + n)` of image `b`, in the order `oy *
/// out_w + ox`, of every output channel. Whole rows, unless the shape
/// [splits rows](ConvShape::tiles_split_rows).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Tile {
    pub b: usize,
    pub p0: usize,
    pub n: usize,
}

impl Tile {
    /// `(first output row, rows)` of a tile of whole rows `ow` pixels wide.
    fn rows(&self, ow: usize) -> (usize, usize) {
        assert!(
            self.p0 % ow == 0 && self.n % ow == 0,
            "internal: {self:?} is not whole rows of {ow}"
        );
        (self.p0 / ow, self.n / ow)
    }
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

thread_local! {
    /// Each thread's im2col tile, kept across calls: a fresh one per tile cost a zero-fill (and,
    /// when new, page faults) of a few hundred KiB every time (`memset`, ~3% of a training step).
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Runs `f` on this thread's scratch buffer (a new one if it is already in use further up the
/// stack, which none of these kernels does, but a borrow error must never be the outcome).
pub(super) fn with_scratch<R>(f: impl FnOnce(&mut Vec<f32>) -> R) -> R {
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut col) => f(&mut col),
        Err(_) => f(&mut Vec::new()),
    })
}

/// A vector of `len` floats written by `fill` through the pointer it is given. `fill` must write
/// every element; none is read before. This skips the zero-fill of `vec![0.0; len]`, a full pass
/// over every output (several MiB per convolution at the paper's widths).
///
/// # Safety
/// `fill` writes all `len` elements (within `[ptr, ptr + len)`) before returning.
pub(super) unsafe fn written_vec(len: usize, fill: impl FnOnce(SharedMut)) -> Vec<f32> {
    let mut v: Vec<f32> = Vec::with_capacity(len);
    fill(SharedMut(v.as_mut_ptr()));
    // SAFETY: the caller guarantees that all `len` elements are now initialised.
    v.set_len(len);
    v
}

/// The output columns `[lo, hi)` whose input column `ox * stride + kx - pad` lies inside `[0, w)`.
fn valid_columns(s: &ConvShape, kx: usize) -> (usize, usize) {
    let ow = s.out_w();
    let lo = if kx >= s.pad { 0 } else { (s.pad - kx).div_ceil(s.stride) };
    let hi = if s.w + s.pad > kx {
        (s.w + s.pad - kx).div_ceil(s.stride)
    } else {
        0
    };
    (lo.min(ow), hi.min(ow).max(lo.min(ow)))
}

/// Fills `col` (`patch_len x tile.n`, pixel index fastest) with the input patches of the tile's
/// output pixels in one image `x` (`cin x h x w`).
fn im2col(x: &[f32], s: &ConvShape, tile: Tile, col: &mut [f32]) {
    if s.tiles_split_rows() {
        return im2col_same(x, s, tile.p0, tile.n, col);
    }
    let (k, ow) = (s.kernel, s.out_w());
    let (oy0, rows) = tile.rows(ow);
    let n = rows * ow;
    for ci in 0..s.cin {
        let plane = &x[ci * s.h * s.w..(ci + 1) * s.h * s.w];
        for ky in 0..k {
            for kx in 0..k {
                let (lo, hi) = valid_columns(s, kx);
                let dst_row = &mut col[((ci * k + ky) * k + kx) * n..][..n];
                for r in 0..rows {
                    let dst = &mut dst_row[r * ow..(r + 1) * ow];
                    let iy = ((oy0 + r) * s.stride + ky) as isize - s.pad as isize;
                    if iy < 0 || iy >= s.h as isize {
                        dst.fill(0.0);
                        continue;
                    }
                    let src = &plane[iy as usize * s.w..(iy as usize + 1) * s.w];
                    dst[..lo].fill(0.0);
                    dst[hi..].fill(0.0);
                    if hi == lo {
                        continue;
                    }
                    let ix0 = lo * s.stride + kx - s.pad;
                    if s.stride == 1 {
                        dst[lo..hi].copy_from_slice(&src[ix0..ix0 + (hi - lo)]);
                    } else {
                        for (j, d) in dst[lo..hi].iter_mut().enumerate() {
                            *d = src[ix0 + j * s.stride];
                        }
                    }
                }
            }
        }
    }
}

/// `im2col` for stride 1 with rows as wide as the input's: the patch row of tap (ky, kx) is
/// then the input plane shifted by one offset, so each is one block copy for all of the tile's
/// pixels [p0, p0 + n), after which the few columns that wrapped around a row edge are zeroed.
/// (Row by row, the copies of 8- to 32-pixel rows cost more in calls than in bytes.)
fn im2col_same(x: &[f32], s: &ConvShape, p0: usize, n: usize, col: &mut [f32]) {
    let (k, w, hw, p) = (s.kernel, s.w, s.h * s.w, s.pad);
    // The tile's output rows: the wrapped columns are zeroed in each.
    let (row0, row1) = (p0 / w, (p0 + n).div_ceil(w));
    for ci in 0..s.cin {
        let plane = &x[ci * hw..(ci + 1) * hw];
        for ky in 0..k {
            for kx in 0..k {
                let dst = &mut col[((ci * k + ky) * k + kx) * n..][..n];
                // dst[j] reads plane[p0 + j + d]: input row oy + ky - p, column ox + kx - p.
                // Where that index leaves the plane, the input row does (or the column wraps,
                // zeroed below): zeros.
                let d = (ky as isize - p as isize) * w as isize + kx as isize - p as isize;
                let lo = (-(p0 as isize + d)).clamp(0, n as isize) as usize;
                let hi = (hw as isize - p0 as isize - d).clamp(lo as isize, n as isize) as usize;
                dst[..lo].fill(0.0);
                dst[hi..].fill(0.0);
                if hi > lo {
                    let src0 = (p0 as isize + lo as isize + d) as usize;
                    dst[lo..hi].copy_from_slice(&plane[src0..src0 + (hi - lo)]);
                }
                let (c_lo, c_hi) = valid_columns(s, kx);
                for oy in row0..row1 {
                    // The tile's part of row oy's columns [0, c_lo) and [c_hi, w).
                    let (r0, r1) = (oy * w, (oy + 1) * w);
                    for (a, b) in [(r0, r0 + c_lo), (r0 + c_hi, r1)] {
                        let (a, b) = (a.max(p0), b.min(p0 + n));
                        if a < b {
                            zero_few(&mut dst[a - p0..b - p0]);
                        }
                    }
                }
            }
        }
    }
}

/// Zeroes a few floats (a row's padding columns, at most `pad` of them) with plain stores: the
/// compiler turns a `fill` into a `memset` call, which costs more than the one or two stores
/// (`memset` from `im2col_same` was 1.7% of an Ours-C2 inference in `perf`).
#[inline(always)]
fn zero_few(dst: &mut [f32]) {
    for v in dst {
        // SAFETY: `v` is a valid, exclusive reference; volatile only keeps this a store.
        unsafe { std::ptr::write_volatile(v, 0.0) }
    }
}

/// Adds `col` (laid out as `im2col` writes it) back into the image gradient `dx` (`cin x h x w`).
fn col2im_add(col: &[f32], s: &ConvShape, tile: Tile, dx: &mut [f32]) {
    let (k, ow) = (s.kernel, s.out_w());
    let (oy0, rows) = tile.rows(ow);
    let n = rows * ow;
    for ci in 0..s.cin {
        let plane = &mut dx[ci * s.h * s.w..(ci + 1) * s.h * s.w];
        for ky in 0..k {
            for kx in 0..k {
                let (lo, hi) = valid_columns(s, kx);
                let src_row = &col[((ci * k + ky) * k + kx) * n..][..n];
                for r in 0..rows {
                    let iy = ((oy0 + r) * s.stride + ky) as isize - s.pad as isize;
                    if iy < 0 || iy >= s.h as isize || hi == lo {
                        continue;
                    }
                    let dst = &mut plane[iy as usize * s.w..(iy as usize + 1) * s.w];
                    let ix0 = lo * s.stride + kx - s.pad;
                    for (j, v) in src_row[r * ow + lo..r * ow + hi].iter().enumerate() {
                        dst[ix0 + j * s.stride] += v;
                    }
                }
            }
        }
    }
}

/// gemm-common packs a column-major left operand into its own panel layout once the right one
/// has more than `threshold * NR` columns (48 with the default 8 and NR 6 for f32 on AVX-512).
/// An im2col tile is already column-major with 16-aligned rows (see `tiles`), and reading it in
/// place measured faster at the paper's widths (64-256 output channels): `examples/conv_bench`,
/// 134 -> 154, 167 -> 178 and 164 -> 198 GFLOP/s on the 3 U-Net levels. The setting is global
/// to the `gemm` crate; nothing else in this program multiplies matrices on the CPU (burn-flex's
/// convolutions are replaced by these; its matmul is not used by the networks).
fn read_tiles_in_place() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| gemm::set_lhs_packing_threshold_single_thread(64));
}

/// The input patches of one tile as a matrix of `patch_len` rows of the tile's pixels (pixel
/// stride 1): the tile of `x` itself for a pointwise conv, else its im2col in `col`. Returns the
/// pointer and the row (patch) stride. The pointer stays valid while `x` and `col` are untouched.
pub(super) fn patches(x: &[f32], s: &ConvShape, tile: Tile, col: &mut Vec<f32>) -> (*const f32, usize) {
    patches_of(x, s, tile, (0, s.cin), col)
}

/// [`patches`] of input channels `[c0, c1)` only: rows `c0 * k * k..c1 * k * k` of the matrix.
pub(super) fn patches_of(x: &[f32], s: &ConvShape, tile: Tile, (c0, c1): (usize, usize), col: &mut Vec<f32>) -> (*const f32, usize) {
    let hw = s.h * s.w;
    let xb = &x[(tile.b * s.cin + c0) * hw..(tile.b * s.cin + c1) * hw];
    if s.is_pointwise() {
        (xb[tile.p0..].as_ptr(), hw)
    } else {
        let sub = ConvShape { cin: c1 - c0, ..*s };
        let len = sub.patch_len() * tile.n;
        if col.len() < len {
            col.resize(len, 0.0);
        }
        // im2col writes every element of the tile.
        im2col(xb, &sub, tile, &mut col[..len]);
        (col.as_ptr(), tile.n)
    }
}

/// `dst (m x n) = [dst +] lhs (m x k) * rhs (k x n)`, strides as (row, column).
#[allow(clippy::too_many_arguments)]
unsafe fn gemm(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_strides: (usize, usize),
    accumulate: bool,
    lhs: *const f32,
    lhs_strides: (usize, usize),
    rhs: *const f32,
    rhs_strides: (usize, usize),
) {
    read_tiles_in_place();
    gemm::gemm(
        m,
        n,
        k,
        dst,
        dst_strides.1 as isize,
        dst_strides.0 as isize,
        accumulate,
        lhs,
        lhs_strides.1 as isize,
        lhs_strides.0 as isize,
        rhs,
        rhs_strides.1 as isize,
        rhs_strides.0 as isize,
        1.0,
        1.0,
        false,
        false,
        false,
        gemm::Parallelism::None,
    )
}

/// `y = conv(x, weight) + bias`, then `max(y, 0)` with `relu`. `x`: `batch x cin x h x w`;
/// `weight`: `cout x cin x k x k`; `bias`: `cout`. Returns `batch x cout x out_h x out_w`. 3x3
/// stride-1 layers with output channels in blocks of 8 or 12 run without im2col where the CPU
/// has AVX-512F (`super::direct`), the rest on [`forward_im2col`].
pub fn forward(x: &[f32], weight: &[f32], bias: Option<&[f32]>, relu: bool, s: &ConvShape) -> Vec<f32> {
    assert!(s.is_valid(), "unsupported convolution {s:?}");
    assert_eq!(
        (x.len(), weight.len()),
        (s.input_len(), s.weight_len()),
        "conv buffers do not match {s:?}"
    );
    #[cfg(target_arch = "x86_64")]
    if super::direct::forward::applies(s) {
        return super::direct::forward::forward(x, weight, bias, relu, s);
    }
    forward_im2col(x, weight, bias, relu, s)
}

/// [`forward`] as tiles of im2col and a gemm each (the ReLU on the tile while it is in cache).
pub(super) fn forward_im2col(x: &[f32], weight: &[f32], bias: Option<&[f32]>, relu: bool, s: &ConvShape) -> Vec<f32> {
    let (ohw, kl) = (s.out_h() * s.out_w(), s.patch_len());
    let tile_pass = |dst: SharedMut, tile: Tile| {
        with_scratch(|col| {
            let n = tile.n;
            let (lhs, patch_stride) = patches(x, s, tile, col);
            // SAFETY: the tile writes only its pixels [p0, p0 + n) of every output channel of
            // image b (the bias, or the gemm without reading dst); tiles are disjoint, and every
            // pointer stays inside its buffer.
            unsafe {
                let out_tile = dst.0.add(tile.b * s.cout * ohw + tile.p0);
                if let Some(bias) = bias {
                    for (co, &v) in bias.iter().enumerate() {
                        std::slice::from_raw_parts_mut(out_tile.add(co * ohw), n).fill(v);
                    }
                }
                gemm(
                    n,
                    s.cout,
                    kl,
                    out_tile,
                    (1, ohw),
                    bias.is_some(),
                    lhs,
                    (1, patch_stride),
                    weight.as_ptr(),
                    (1, kl),
                );
                if relu {
                    super::wide::avx2(
                        #[inline(always)]
                        || {
                            for co in 0..s.cout {
                                for v in std::slice::from_raw_parts_mut(out_tile.add(co * ohw), n) {
                                    *v = v.max(0.0);
                                }
                            }
                        },
                    )
                }
            }
        })
    };
    // SAFETY: the tiles cover every output pixel of every image once (`tiles`), and each tile
    // writes all of its pixels of every output channel.
    unsafe {
        written_vec(s.output_len(), |dst| {
            s.tiles().into_par_iter().for_each(|tile| tile_pass(dst, tile))
        })
    }
}

/// For a stride-1 convolution `s`: the kernel flipped in space with input and output channels
/// swapped, and the shape of the convolution of `dy` with it (complementary padding) that gives
/// the input gradient.
pub(super) fn flipped_transposed(weight: &[f32], s: &ConvShape) -> (Vec<f32>, ConvShape) {
    let kk = s.kernel * s.kernel;
    let mut flipped = vec![0.0f32; weight.len()];
    // One new output channel (old input channel) at a time: each of its kernels is an old
    // kernel read backwards (a flip in both axes is the reversal of the row-major taps).
    rearrange_rows(&mut flipped, s.cout * kk, weight.len(), |(ci, dst)| {
        for (co, taps) in dst.chunks_exact_mut(kk).enumerate() {
            let src = &weight[(co * s.cin + ci) * kk..][..kk];
            for (t, v) in taps.iter_mut().zip(src.iter().rev()) {
                *t = *v;
            }
        }
    });
    (flipped, transposed(s))
}

/// The stride-1 convolution of `dy` whose output is the gradient of `s`'s input, with the
/// flipped, transposed kernel ([`flipped_transposed`]).
pub(super) fn transposed(s: &ConvShape) -> ConvShape {
    ConvShape {
        cin: s.cout,
        cout: s.cin,
        h: s.out_h(),
        w: s.out_w(),
        pad: s.kernel - 1 - s.pad,
        ..*s
    }
}

/// The gradient of the input: `dy` is `batch x cout x out_h x out_w`; returns `batch x cin x h x w`.
pub fn backward_input(dy: &[f32], weight: &[f32], s: &ConvShape) -> Vec<f32> {
    assert!(s.is_valid(), "unsupported convolution {s:?}");
    assert_eq!(
        (dy.len(), weight.len()),
        (s.output_len(), s.weight_len()),
        "conv buffers do not match {s:?}"
    );
    if s.stride == 1 {
        // A stride-1 convolution's input gradient is the convolution of dy with the flipped,
        // transposed kernel and the complementary padding: the forward kernel, tiled in parallel
        // (the direct one packs the flipped kernel from `weight` itself).
        #[cfg(target_arch = "x86_64")]
        if super::direct::forward::applies(&transposed(s)) {
            return super::direct::forward::input_gradient(dy, weight, s);
        }
        let (flipped, t) = flipped_transposed(weight, s);
        let dx = forward(dy, &flipped, None, false, &t);
        debug_assert_eq!(dx.len(), s.input_len());
        return dx;
    }
    // Strided: dcol = weight^T dy per tile, scattered back. Windows of different tiles touch
    // different input rows when stride >= kernel, so those tiles run in parallel; otherwise the
    // images do.
    let (ohw, kl, chw) = (s.out_h() * s.out_w(), s.patch_len(), s.cin * s.h * s.w);
    let mut dx = vec![0.0f32; s.input_len()];
    let tile_pass = |dx_b: &mut [f32], col: &mut Vec<f32>, tile: Tile| {
        let n = tile.n;
        if col.len() < kl * n {
            col.resize(kl * n, 0.0);
        }
        // SAFETY: col holds kl x n; the gemm overwrites it; dy and weight are read inside their lengths.
        unsafe {
            let dy_tile = dy.as_ptr().add(tile.b * s.cout * ohw + tile.p0);
            gemm(
                n,
                kl,
                s.cout,
                col.as_mut_ptr(),
                (1, n),
                false,
                dy_tile,
                (1, ohw),
                weight.as_ptr(),
                (kl, 1),
            );
        }
        col2im_add(col, s, tile, dx_b);
    };
    if s.stride >= s.kernel {
        let dst = SharedMut(dx.as_mut_ptr());
        s.tiles().into_par_iter().for_each(|tile| {
            let dst = dst;
            // SAFETY: a strided conv's tiles are whole rows (`tiles_split_rows`); with stride >=
            // kernel, tile rows [oy0, oy0+rows) read and write only input rows [oy0*stride - pad,
            // (oy0+rows)*stride - pad) of image b: disjoint across tiles.
            let dx_b = unsafe { std::slice::from_raw_parts_mut(dst.0.add(tile.b * chw), chw) };
            with_scratch(|col| tile_pass(dx_b, col, tile));
        });
    } else {
        let tiles = s.tiles();
        dx.par_chunks_mut(chw).enumerate().for_each(|(b, dx_b)| {
            with_scratch(|col| {
                for &tile in tiles.iter().filter(|t| t.b == b) {
                    tile_pass(dx_b, col, tile);
                }
            })
        });
    }
    dx
}

/// Output channels up to which the weight gradient is computed as `dw = dy * patches^T`
/// (`cout` rows: one AVX-512 microkernel panel of gemm-common is 64 rows), above which as
/// `dw^T = patches * dy^T`. The first reads the big operand (the patch tile) in place and packs
/// only the small dy tile; with more rows it streams the patches once per panel, and the
/// second, which packs them once, wins. `examples/conv_passes` here (before the channel
/// chunks): 64 -> 64 channels at 128 px 5.4-6.8 ms against 8.6-10.2 ms; 256 -> 256 at 32 px
/// 10.6-12.6 ms against 8.1-9.9 ms.
const DW_BY_OUTPUT_ROWS: usize = 64;

/// Most patch rows (input channels x taps) whose weight-gradient block one task accumulates:
/// 64 channels of a 3x3 kernel, so that the block (these rows x `cout`) and the tile's patches
/// stay in L2 while the task runs over its tiles.
const DW_CHUNK_ROWS: usize = 576;

/// Fewest weight-gradient tasks: the chunks times groups of tiles, enough for both cores.
const DW_MIN_TASKS: usize = 4;

/// The gradient of the weight: returns `cout x cin x k x k`. 3x3 stride-1 layers run without
/// im2col where the CPU has AVX-512F (`super::direct::weight`), the rest on
/// [`backward_weight_im2col`].
pub fn backward_weight(x: &[f32], dy: &[f32], s: &ConvShape) -> Vec<f32> {
    assert!(s.is_valid(), "unsupported convolution {s:?}");
    assert_eq!(
        (x.len(), dy.len()),
        (s.input_len(), s.output_len()),
        "conv buffers do not match {s:?}"
    );
    #[cfg(target_arch = "x86_64")]
    if super::direct::weight::applies(s) {
        return super::direct::weight::backward_weight(x, dy, s);
    }
    backward_weight_im2col(x, dy, s)
}

/// [`backward_weight`] as tiles of im2col and a gemm each.
///
/// Each task accumulates one block of rows (a chunk of input channels, `DW_CHUNK_ROWS`) of the
/// gradient over one group of tiles, so that its accumulator stays in cache. Accumulating the
/// whole gradient tile by tile instead streamed it from L3 once per tile: 1.8 MB per 128-pixel
/// tile for the decoder's 384 -> 128 convolution, about as long as the arithmetic.
pub(super) fn backward_weight_im2col(x: &[f32], dy: &[f32], s: &ConvShape) -> Vec<f32> {
    let (ohw, cout, kk) = (s.out_h() * s.out_w(), s.cout, s.kernel * s.kernel);
    let by_output_rows = cout <= DW_BY_OUTPUT_ROWS;
    let plan = WeightGradPlan::new(s);
    // acc += the gradient block of channels [c0, c1) from one tile.
    let add_tile = |acc: &mut Vec<f32>, (c0, c1): (usize, usize), tile: Tile| {
        with_scratch(|col| {
            let (n, rows) = (tile.n, (c1 - c0) * kk);
            let (patches, patch_stride) = patches_of(x, s, tile, (c0, c1), col);
            // SAFETY: acc (cout x rows, column-major) += dy_tile (cout x n) * patches^T (n x rows),
            // or acc (rows x cout, column-major) += patches * dy_tile^T; all pointers stay in their
            // buffers. Either way the accumulator has unit row stride: gemm-common's microkernel
            // writes other layouts element by element.
            unsafe {
                let dy_tile = dy.as_ptr().add(tile.b * cout * ohw + tile.p0);
                if by_output_rows {
                    let ps = (1, patch_stride);
                    gemm(cout, rows, n, acc.as_mut_ptr(), (1, cout), true, dy_tile, (ohw, 1), patches, ps);
                } else {
                    let ps = (patch_stride, 1);
                    gemm(rows, cout, n, acc.as_mut_ptr(), (1, rows), true, patches, ps, dy_tile, (1, ohw));
                }
            }
        })
    };
    let blocks = plan.accumulate(|(c0, c1)| (c1 - c0) * kk * cout, add_tile);
    plan.gather(
        s,
        &blocks,
        |sum, rows, j, co| {
            if by_output_rows {
                sum[j * cout + co]
            } else {
                sum[co * rows + j]
            }
        },
    )
}

/// How the weight gradient is split: blocks of rows (chunks of input channels, at most
/// `DW_CHUNK_ROWS` patch rows, all of them for a pointwise conv), each summed over the tiles.
pub(super) struct WeightGradPlan {
    /// Input channels `[c0, c1)` of each block.
    pub(super) chunks: Vec<(usize, usize)>,
    /// The tiles every block is summed over (sized for one chunk's patch rows).
    pub(super) tiles: Vec<Tile>,
}

impl WeightGradPlan {
    pub(super) fn new(s: &ConvShape) -> Self {
        let kk = s.kernel * s.kernel;
        let step = if s.is_pointwise() {
            s.cin
        } else {
            (DW_CHUNK_ROWS / kk).clamp(1, s.cin)
        };
        let chunks = (0..s.cin).step_by(step).map(|c0| (c0, (c0 + step).min(s.cin))).collect();
        WeightGradPlan {
            chunks,
            tiles: s.tiles_for_rows(step * kk),
        }
    }

    /// One accumulator per chunk (`len(chunk)` floats, zeroed), `add_tile(acc, chunk, tile)`
    /// summed into it over every tile: (chunk, group of tiles) tasks, each accumulator staying in
    /// cache, the groups' sums added per chunk afterwards in their order. The groups are fixed,
    /// so the sums are the same bits on any number of threads and under any scheduling (a
    /// `fold` over the tiles, as a single chunk had before, groups the tiles as rayon's work
    /// stealing splits them, which made training runs differ in the last bits from run to run
    /// once the caller itself was a thread of the pool: `pool::run_on_pool`).
    pub(super) fn accumulate(
        &self,
        len: impl Fn((usize, usize)) -> usize + Sync,
        add_tile: impl Fn(&mut Vec<f32>, (usize, usize), Tile) + Sync,
    ) -> Vec<Vec<f32>> {
        let (chunks, groups) = (&self.chunks, self.tile_groups());
        chunk_sums(chunks.len(), groups.len(), |c, g| {
            let mut acc = vec![0.0f32; len(chunks[c])];
            for &tile in groups[g] {
                add_tile(&mut acc, chunks[c], tile);
            }
            acc
        })
    }

    /// The tiles in consecutive groups, each summed by one task per chunk: enough groups for
    /// `DW_MIN_TASKS` tasks in all (at most one per tile), none empty and none more than one tile
    /// longer than another (a ceiling split left 9 tiles as 3 + 3 + 3 + 0: three tasks for two
    /// cores).
    fn tile_groups(&self) -> Vec<&[Tile]> {
        let (n, groups) = (self.tiles.len(), DW_MIN_TASKS.div_ceil(self.chunks.len()).min(self.tiles.len()));
        (0..groups).map(|g| &self.tiles[g * n / groups..(g + 1) * n / groups]).collect()
    }

    /// The weight gradient (`cout x cin x k x k`) from the chunks' sums: `at(sum, rows, j, co)`
    /// reads patch row `j` (of the chunk's `rows`) of output channel `co` from a chunk's sum.
    pub(super) fn gather(&self, s: &ConvShape, blocks: &[Vec<f32>], at: impl Fn(&[f32], usize, usize, usize) -> f32) -> Vec<f32> {
        let (kl, kk) = (s.patch_len(), s.kernel * s.kernel);
        let mut dw = vec![0.0f32; s.weight_len()];
        for (&(c0, c1), sum) in self.chunks.iter().zip(blocks) {
            let rows = (c1 - c0) * kk;
            for co in 0..s.cout {
                for (j, d) in dw[co * kl + c0 * kk..][..rows].iter_mut().enumerate() {
                    *d = at(sum, rows, j, co);
                }
            }
        }
        dw
    }
}

/// Per chunk of a weight gradient, the sum of its groups' partial sums: `task(c, g)` (run in
/// parallel over every chunk `c < chunks` and group `g < groups`) gives group `g`'s sum for
/// chunk `c`, and they are added in the groups' order, so the bits do not depend on the
/// threads or the scheduling ([`WeightGradPlan::accumulate`], `super::direct::weight`).
pub(super) fn chunk_sums(chunks: usize, groups: usize, task: impl Fn(usize, usize) -> Vec<f32> + Sync) -> Vec<Vec<f32>> {
    let add = |mut a: Vec<f32>, b: Vec<f32>| {
        a.iter_mut().zip(&b).for_each(|(a, b)| *a += b);
        a
    };
    let tasks: Vec<(usize, usize)> = (0..chunks).flat_map(|c| (0..groups).map(move |g| (c, g))).collect();
    let partial: Vec<Vec<f32>> = tasks.par_iter().map(|&(c, g)| task(c, g)).collect();
    let mut partial = partial.into_iter();
    (0..chunks)
        .map(|_| partial.by_ref().take(groups).reduce(add).expect("groups >= 1"))
        .collect()
}

/// The sum of `v` in 16 f32 lanes (which the compiler vectorises), the lanes added in f64.
/// A plain f64 running sum is one dependent add per element: the bias gradient of one
/// 64-channel 128 px convolution took 0.5 ms that way, as long as its ReLU mask.
fn lane_sum(v: &[f32]) -> f64 {
    let mut lanes = [0.0f32; 16];
    let chunks = v.chunks_exact(16);
    let rest: f64 = chunks.remainder().iter().map(|&x| x as f64).sum();
    for c in chunks {
        for (l, &x) in lanes.iter_mut().zip(c) {
            *l += x;
        }
    }
    lanes.iter().map(|&l| l as f64).sum::<f64>() + rest
}

/// The gradient of the bias from per-plane (image, output channel) sums.
fn bias_from_planes(sums: &[f64], s: &ConvShape) -> Vec<f32> {
    (0..s.cout)
        .map(|co| (0..s.batch).map(|b| sums[b * s.cout + co]).sum::<f64>() as f32)
        .collect()
}

/// The gradient of the bias: the sum of `dy` over images and pixels, per output channel.
pub fn backward_bias(dy: &[f32], s: &ConvShape) -> Vec<f32> {
    let ohw = s.out_h() * s.out_w();
    assert_eq!(dy.len(), s.output_len(), "bias gradient buffer does not match {s:?}");
    let sums: Vec<f64> = dy.par_chunks(ohw).map(lane_sum).collect();
    bias_from_planes(&sums, s)
}

/// Through a ReLU, from its output `y`: `dy` where `y > 0`, else 0, and with it the bias
/// gradient of the convolution before the ReLU, in one pass over `dy`.
pub fn relu_backward_with_bias(dy: &[f32], y: &[f32], s: &ConvShape) -> (Vec<f32>, Vec<f32>) {
    let ohw = s.out_h() * s.out_w();
    assert_eq!(y.len(), s.output_len(), "relu buffers do not match {s:?}");
    // SAFETY: the mask writes every element of its plane (`out`, `g` and `y`'s plane are all
    // `ohw` long).
    unsafe {
        relu_backward_by(dy, s, |p, g, out| {
            for ((o, &g), &v) in out.iter_mut().zip(g).zip(&y[p * ohw..][..ohw]) {
                o.write(if v > 0.0 { g } else { 0.0 });
            }
        })
    }
}

/// [`relu_backward_with_bias`] with the ReLU's output read by `mask(p, dy_p, out_p)`, which
/// writes into `out_p` plane `p` (image, output channel) of `dy` where the output is positive,
/// zero elsewhere (`super::bf16`'s outputs kept as bf16 pairs read it from there).
///
/// # Safety
/// `mask` must write every element of the plane it is given.
pub(crate) unsafe fn relu_backward_by(
    dy: &[f32],
    s: &ConvShape,
    mask: impl Fn(usize, &[f32], &mut [std::mem::MaybeUninit<f32>]) + Sync,
) -> (Vec<f32>, Vec<f32>) {
    let ohw = s.out_h() * s.out_w();
    assert_eq!(dy.len(), s.output_len(), "relu buffers do not match {s:?}");
    let mut masked: Vec<f32> = Vec::with_capacity(dy.len());
    let sums: Vec<f64> = masked.spare_capacity_mut()[..dy.len()]
        .par_chunks_mut(ohw.max(1))
        .enumerate()
        .map(|(p, out)| {
            mask(p, &dy[p * ohw..][..ohw], out);
            // SAFETY: `mask` writes every element of its plane (its contract, above).
            lane_sum(unsafe { &*(out as *const [std::mem::MaybeUninit<f32>] as *const [f32]) })
        })
        .collect();
    // SAFETY: every plane was written by `mask`, and the planes cover all `dy.len()` elements.
    unsafe { masked.set_len(dy.len()) };
    (masked, bias_from_planes(&sums, s))
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// A 3x3 stride-1 convolution with padding 1 (the U-Nets' layers).
    pub(in crate::ops) fn shape3(batch: usize, cin: usize, cout: usize, h: usize, w: usize) -> ConvShape {
        ConvShape {
            batch,
            cin,
            cout,
            h,
            w,
            kernel: 3,
            stride: 1,
            pad: 1,
        }
    }

    pub(in crate::ops) fn pseudo(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = crate::rng::Rng::new(seed);
        (0..n).map(|_| rng.f32() * 2.0 - 1.0).collect()
    }

    /// The textbook loops: the reference everything else is checked against.
    pub(in crate::ops) fn naive_forward(x: &[f32], wt: &[f32], bias: &[f32], s: &ConvShape) -> Vec<f32> {
        let (oh, ow, k) = (s.out_h(), s.out_w(), s.kernel);
        let mut y = vec![0.0f32; s.output_len()];
        for b in 0..s.batch {
            for co in 0..s.cout {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let mut acc = bias[co] as f64;
                        for ci in 0..s.cin {
                            for ky in 0..k {
                                for kx in 0..k {
                                    let iy = (oy * s.stride + ky) as isize - s.pad as isize;
                                    let ix = (ox * s.stride + kx) as isize - s.pad as isize;
                                    if iy >= 0 && ix >= 0 && (iy as usize) < s.h && (ix as usize) < s.w {
                                        let xv = x[((b * s.cin + ci) * s.h + iy as usize) * s.w + ix as usize];
                                        acc += (xv * wt[((co * s.cin + ci) * k + ky) * k + kx]) as f64;
                                    }
                                }
                            }
                        }
                        y[((b * s.cout + co) * oh + oy) * ow + ox] = acc as f32;
                    }
                }
            }
        }
        y
    }

    /// Gradients of `sum(y * g)` by the same loops run backwards.
    pub(in crate::ops) fn naive_backward(x: &[f32], wt: &[f32], g: &[f32], s: &ConvShape) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (oh, ow, k) = (s.out_h(), s.out_w(), s.kernel);
        let (mut dx, mut dw, mut db) = (vec![0.0f64; x.len()], vec![0.0f64; wt.len()], vec![0.0f64; s.cout]);
        for b in 0..s.batch {
            for co in 0..s.cout {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let gv = g[((b * s.cout + co) * oh + oy) * ow + ox] as f64;
                        db[co] += gv;
                        for ci in 0..s.cin {
                            for ky in 0..k {
                                for kx in 0..k {
                                    let iy = (oy * s.stride + ky) as isize - s.pad as isize;
                                    let ix = (ox * s.stride + kx) as isize - s.pad as isize;
                                    if iy >= 0 && ix >= 0 && (iy as usize) < s.h && (ix as usize) < s.w {
                                        let xi = ((b * s.cin + ci) * s.h + iy as usize) * s.w + ix as usize;
                                        let wi = ((co * s.cin + ci) * k + ky) * k + kx;
                                        dx[xi] += gv * wt[wi] as f64;
                                        dw[wi] += gv * x[xi] as f64;
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        let f = |v: Vec<f64>| v.into_iter().map(|v| v as f32).collect();
        (f(dx), f(dw), f(db))
    }

    fn assert_close(name: &str, got: &[f32], want: &[f32], s: &ConvShape) {
        assert_eq!(got.len(), want.len(), "{name} length for {s:?}");
        let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((g - w).abs() <= 1e-5 * scale, "{name}[{i}] = {g}, naive {w} for {s:?}");
        }
    }

    /// The model's three kinds (3x3 pad 1, 1x1, 2x2 stride 2) and odd ones: odd sizes, stride 2
    /// with overlapping windows, 5x5 pad 2, a kernel as large as the padded input, big tiles,
    /// over 64 output channels, over 576 patch rows.
    #[test]
    fn matches_naive_loops_forward_and_backward() {
        let shape = |batch, cin, cout, h, w, kernel, stride, pad| ConvShape {
            batch,
            cin,
            cout,
            h,
            w,
            kernel,
            stride,
            pad,
        };
        let cases = [
            shape(2, 3, 5, 9, 7, 3, 1, 1),
            shape(1, 4, 2, 8, 8, 1, 1, 0),
            shape(3, 2, 6, 8, 6, 2, 2, 0),
            shape(2, 3, 4, 7, 9, 2, 2, 0),
            shape(2, 3, 2, 9, 8, 3, 2, 1),
            shape(1, 2, 3, 6, 5, 5, 1, 2),
            shape(1, 2, 2, 3, 3, 5, 1, 1),
            shape(2, 1, 3, 5, 4, 1, 2, 0),
            shape(1, 5, 7, 40, 37, 3, 1, 1),
            // The direct pass's kind (on AVX-512F, `super::direct`): forward (24 outputs) and
            // input gradient (a convolution into 12 channels), a last block of 1 of 32 pixels.
            shape(1, 12, 24, 10, 97, 3, 1, 1),
            // Its blocks of 8: 8 outputs, an input gradient into 16 channels, no upper half.
            shape(1, 16, 8, 11, 112, 3, 1, 1),
            // Its rows of 16 in pairs, forward and input gradient (into 12 channels).
            shape(1, 12, 24, 5, 16, 3, 1, 1),
            shape(2, 2, 3, 7, 1, 5, 1, 2),
            shape(1, 3, 2, 2, 3, 5, 1, 2),
            // More output channels than DW_BY_OUTPUT_ROWS: the other weight-gradient orientation.
            shape(1, 3, 70, 40, 16, 3, 1, 1),
            shape(5, 4, 65, 4, 4, 2, 2, 0),
            shape(1, 5, 66, 3, 4, 1, 1, 0),
            // More patch rows than DW_CHUNK_ROWS: the weight gradient in channel chunks (64 + 6).
            shape(2, 70, 5, 6, 7, 3, 1, 1),
            shape(1, 66, 65, 5, 4, 3, 1, 1),
            // Rows of twice a tile's pixel budget and more: tiles of pixels within rows, in the
            // forward and the weight gradient (630 and 576 patch rows), the input gradient, and
            // the forward and weight gradient of a 5x5 kernel (750 and 575 patch rows).
            shape(1, 70, 5, 3, 352, 3, 1, 1),
            shape(2, 3, 70, 3, 352, 3, 1, 1),
            shape(1, 30, 3, 4, 352, 5, 1, 2),
        ];
        for (i, s) in cases.iter().enumerate() {
            assert!(s.is_valid(), "{s:?}");
            let seed = 10 * i as u64;
            let (x, wt, bias, g) = (
                pseudo(s.input_len(), seed),
                pseudo(s.weight_len(), seed + 1),
                pseudo(s.cout, seed + 2),
                pseudo(s.output_len(), seed + 3),
            );
            let y = naive_forward(&x, &wt, &bias, s);
            assert_close("y", &forward(&x, &wt, Some(&bias), false, s), &y, s);
            let relu: Vec<f32> = y.iter().map(|v| v.max(0.0)).collect();
            assert_close("relu(y)", &forward(&x, &wt, Some(&bias), true, s), &relu, s);
            let (dx, dw, db) = naive_backward(&x, &wt, &g, s);
            assert_close("dx", &backward_input(&g, &wt, s), &dx, s);
            assert_close("dw", &backward_weight(&x, &g, s), &dw, s);
            assert_close("dw by im2col", &backward_weight_im2col(&x, &g, s), &dw, s);
            // The same bits on one thread and on several, in whichever order the tasks run.
            let bits = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let dw = pool.install(|| backward_weight(&x, &g, s));
                dw.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            };
            let one = bits(1);
            assert!(bits(2) == one && bits(3) == one, "dw differs between thread counts for {s:?}");
            assert_close("db", &backward_bias(&g, s), &db, s);
            // Through a ReLU: the mask of its output, and the bias gradient of the masked dy.
            let relu_y: Vec<f32> = y.iter().map(|v| v.max(0.0)).collect();
            let (masked, db_relu) = relu_backward_with_bias(&g, &relu_y, s);
            let want: Vec<f32> = g.iter().zip(&relu_y).map(|(&g, &v)| if v > 0.0 { g } else { 0.0 }).collect();
            assert_eq!(masked, want, "relu mask for {s:?}");
            let (_, _, db_want) = naive_backward(&x, &wt, &want, s);
            assert_close("db through the relu", &db_relu, &db_want, s);
        }
    }

    /// The weight gradient's groups of tiles: every tile once and in order, none empty, sizes
    /// within one of each other, at least `DW_MIN_TASKS` tasks where there are tiles enough.
    #[test]
    fn weight_gradient_groups_are_balanced() {
        for (cin, h, chunks) in [
            (64, 128, 1),
            (128, 64, 2),
            (48, 32, 1),
            (24, 64, 1),
            (67, 128, 2),
            (256, 32, 4),
            (8, 2, 1),
        ] {
            let s = ConvShape {
                batch: 1,
                cin,
                cout: 256,
                h,
                w: h,
                kernel: 3,
                stride: 1,
                pad: 1,
            };
            let plan = WeightGradPlan::new(&s);
            assert_eq!(plan.chunks.len(), chunks, "{s:?}");
            let groups = plan.tile_groups();
            let flat: Vec<_> = groups.iter().flat_map(|g| g.iter().copied()).collect();
            assert_eq!(flat, plan.tiles, "{s:?}");
            let sizes: Vec<usize> = groups.iter().map(|g| g.len()).collect();
            let (lo, hi) = (sizes.iter().min().unwrap(), sizes.iter().max().unwrap());
            assert!(*lo >= 1 && hi - lo <= 1, "{s:?}: {sizes:?}");
            assert!(
                groups.len() * chunks >= DW_MIN_TASKS.min(plan.tiles.len() * chunks),
                "{s:?}: {sizes:?}"
            );
        }
    }

    /// Every output pixel in exactly one tile; tiles near the L2 budget (one row or one
    /// 16-alignment step over), 16-pixel aligned where the width allows; whole rows unless a
    /// row is twice the pixel budget at stride 1 with rows as wide as the input's, then
    /// ranges of pixels within the budget; whole rows always for a strided conv.
    #[test]
    fn tiles_cover_every_output_pixel_once() {
        let shape = |cin, w, kernel, stride, pad| ConvShape {
            batch: 3,
            cin,
            cout: 64,
            h: 130,
            w,
            kernel,
            stride,
            pad,
        };
        // (shape, whole rows, rows the budget may be overrun by)
        for (s, whole_rows, over) in [
            (shape(64, 97, 3, 1, 1), true, 16),
            (shape(64, 128, 3, 1, 1), true, 1),
            (shape(64, 8, 3, 1, 1), true, 2),
            (shape(192, 256, 3, 1, 1), false, 0),
            (shape(192, 200, 3, 1, 1), false, 0),
            (shape(192, 128, 3, 1, 1), true, 1),
            (shape(192, 600, 2, 2, 0), true, 4),
            (shape(96, 400, 3, 1, 0), true, 8),
        ] {
            let (ohw, ow) = (s.out_h() * s.out_w(), s.out_w());
            let tiles = s.tiles();
            assert!(tiles.len() >= MIN_TILES);
            for b in 0..s.batch {
                let mut pixels: Vec<usize> = tiles.iter().filter(|t| t.b == b).flat_map(|t| t.p0..t.p0 + t.n).collect();
                pixels.sort();
                assert_eq!(pixels, (0..ohw).collect::<Vec<_>>(), "{s:?}");
            }
            let budget = (TILE_FLOATS / s.patch_len()).max(MIN_TILE_PIXELS);
            for t in &tiles {
                let rows_whole = t.p0 % ow == 0 && t.n % ow == 0;
                assert_eq!(rows_whole, whole_rows || t.n == ohw, "{s:?}: {t:?}");
                let slack = if whole_rows { over * ow } else { 15 };
                assert!(t.n <= budget + slack, "{s:?}: {t:?} over the budget of {budget}");
                assert!(t.p0 + t.n == ohw || t.n % 16 == 0, "{s:?}: {t:?} unaligned");
            }
        }
    }
}
