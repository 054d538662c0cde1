//! The bf16 passes without im2col, for stride 1 and input channels a multiple of 32 (every
//! 3x3 and 1x1 convolution of the paper-width U-Net, and the 64 feature channels of its first,
//! through [`super::split`]): the input is packed once per
//! call onto a zero-bordered grid, and every tap of the kernel reads its tiles from that grid at
//! a fixed offset, so that the tile loads themselves do the im2col.
//!
//! The grid: each image's input with its zero border (`pad`), rows of `wp = w + 2 pad`. Output
//! pixel (oy, ox) sits at `g = oy * wp + ox` and its tap (ky, kx) reads the bordered input at `g
//! + ky * wp + kx`; the `wp - out_w` positions of each row past `out_w` are computed and dropped
//! (2 of 130 at 128 px, 2 of 34 at 32 px).
//!
//! - forward: `C (cout x g) = sum over taps of W_tap (cout x cin) * X (cin x g + offset)`, the
//!   input packed as VNNI pairs of channels (`B` tiles read 16 channel pairs by 16 grid
//!   positions straight from it), the weights as one `A` matrix per tap; the output stored in
//!   f32, or, for a convolution that [`super::chain`]s into the next, rounded and stored as
//!   that one's packed input ([`forward_to_grid`], read by [`forward_from_grid`]);
//! - weight gradient: `dW_tap^T (cin x cout) = X (cin x g + offset) * dy^T (g x cout)`, the input
//!   as plain bf16 rows (`A` tiles read 16 channels by 32 positions at any offset), `dy` as VNNI
//!   pairs of neighbouring positions: the output pixels where rows are whole blocks of 32, else
//!   every grid position (zero at the dropped ones; [`Positions`]). Each task owns one 32 x 32
//!   block of channels over a part of the positions (the parts' sums are added at the end) and
//!   keeps its nine taps' accumulators over a chunk of positions at a time, so that the chunk of
//!   both operands stays in L2 across the taps.

use crate::ops::conv::{written_vec, ConvShape};
use crate::ops::tiles::{bf16_high, block_sum, fence, pair, round_up, Store, Tiles};
use crate::ops::{chunks_written, write_zeros, SharedMut, ZeroBytes};
use rayon::prelude::*;
use std::borrow::Cow;
use std::mem::MaybeUninit;

/// The input of a pass here: `s.cin` consecutive channels, from channel `first`, of images of
/// `total` channels each in `data` (all of them, or the channels past a few that
/// [`super::split`] runs as their taps, without a copy).
#[derive(Clone, Copy)]
pub(super) struct Channels<'a> {
    pub data: &'a [f32],
    pub total: usize,
    pub first: usize,
}

impl<'a> Channels<'a> {
    /// Every channel of `x`, the input of `s`.
    pub fn all(x: &'a [f32], s: &ConvShape) -> Self {
        Channels {
            data: x,
            total: s.cin,
            first: 0,
        }
    }

    /// Channel `c` (of the `s.cin` taken) of image `b`: `h x w` floats.
    fn plane(&self, s: &ConvShape, b: usize, c: usize) -> &'a [f32] {
        let hw = s.h * s.w;
        &self.data[(b * self.total + self.first + c) * hw..][..hw]
    }
}

/// The input of these passes, read a row at a time as it is packed: `s.cin` channels of
/// `s.h x s.w` per image, `s` the pass's shape. [`Channels`] reads them in place;
/// [`super::down`] reads a 2x2 stride-2 convolution's input as the channels of a 1x1 one.
pub(super) trait Input: Sync {
    /// Row `iy` of channels `2 pair` and `2 pair + 1` of image `b`, as VNNI pairs (`s.w`
    /// elements; the forward pass's `B`).
    fn write_pairs(&self, s: &ConvShape, b: usize, pair: usize, iy: usize, dst: &mut [MaybeUninit<u32>]);

    /// Row `iy` of channel `c` of image `b` in bf16 (`s.w` elements; the weight gradient's `A`).
    fn write_bf16(&self, s: &ConvShape, b: usize, c: usize, iy: usize, dst: &mut [MaybeUninit<u16>]);
}

impl Input for Channels<'_> {
    fn write_pairs(&self, s: &ConvShape, b: usize, pair: usize, iy: usize, dst: &mut [MaybeUninit<u32>]) {
        let row = |c: usize| &self.plane(s, b, c)[iy * s.w..][..s.w];
        pair_row(dst, row(2 * pair), row(2 * pair + 1));
    }

    fn write_bf16(&self, s: &ConvShape, b: usize, c: usize, iy: usize, dst: &mut [MaybeUninit<u16>]) {
        bf16_row(dst, &self.plane(s, b, c)[iy * s.w..][..s.w]);
    }
}

/// The packed input of convolution `shape` (`shape.cin` channels of `shape.h x shape.w` per
/// image): per image, `shape.cin / 2` planes of `len` VNNI pairs of channels, the bordered
/// rows `wp` pairs apart, pixel `(iy, ix)` at `(iy + pad) wp + pad + ix`, zero elsewhere.
pub struct PairGrid {
    data: Vec<u32>,
    pub shape: ConvShape,
    wp: usize,
    len: usize,
}

impl std::fmt::Debug for PairGrid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PairGrid")
            .field("shape", &self.shape)
            .field("wp", &self.wp)
            .field("len", &self.len)
            .finish()
    }
}

impl PairGrid {
    /// `data` laid out as the type says.
    pub(super) fn new(data: Vec<u32>, shape: ConvShape, wp: usize, len: usize) -> Self {
        assert!(
            shape.cin % 2 == 0 && wp == shape.w + 2 * shape.pad && data.len() == shape.batch * shape.cin / 2 * len,
            "internal: a pair grid that does not match {shape:?}"
        );
        PairGrid { data, shape, wp, len }
    }

    /// Every plane, image-major (the direct forward pass's packed input).
    pub(super) fn pairs(&self) -> &[u32] {
        &self.data
    }

    /// Row `iy` of the plane of channels `2 pair`, `2 pair + 1` of image `b`: `shape.w` pairs.
    pub(super) fn row(&self, b: usize, pair: usize, iy: usize) -> &[u32] {
        let s = &self.shape;
        let plane = &self.data[(b * s.cin / 2 + pair) * self.len..][..self.len];
        &plane[(iy + s.pad) * self.wp + s.pad..][..s.w]
    }
}

impl Input for PairGrid {
    // Copies of the kept rows: [`forward_from_grid`] reads the planes in place instead.
    fn write_pairs(&self, s: &ConvShape, b: usize, pair: usize, iy: usize, dst: &mut [MaybeUninit<u32>]) {
        debug_assert_eq!((s.cin, s.h, s.w), (self.shape.cin, self.shape.h, self.shape.w));
        for (d, &p) in dst.iter_mut().zip(self.row(b, pair, iy)) {
            d.write(p);
        }
    }

    fn write_bf16(&self, s: &ConvShape, b: usize, c: usize, iy: usize, dst: &mut [MaybeUninit<u16>]) {
        debug_assert_eq!((s.cin, s.h, s.w), (self.shape.cin, self.shape.h, self.shape.w));
        let shift = 16 * (c % 2);
        for (d, &p) in dst.iter_mut().zip(self.row(b, c / 2, iy)) {
            d.write((p >> shift) as u16);
        }
    }
}

/// What a forward pass's output is to its caller: the pass's result, which outputs of
/// [`stream_bytes`] or more leave with streaming stores, or an intermediate the caller reads
/// right back (the down-sampling's patches to rearrange, the split's tap channels' gradient to
/// add back tap by tap), kept in the caches with plain stores.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Output {
    Result,
    Intermediate,
}

/// Whether these passes compute `s`.
pub(super) fn applies(s: &ConvShape) -> bool {
    s.stride == 1 && s.cin % 32 == 0
}

/// The bordered grid of one image (see the module's documentation).
#[derive(Clone, Copy, Debug)]
struct Grid {
    /// Row length of the bordered input (and of the output grid).
    wp: usize,
    out_h: usize,
    out_w: usize,
    /// Output grid positions computed per image: `out_h * wp`, rounded up to 32.
    g: usize,
    /// Elements of one packed input plane of `u32` pairs, and of one of `u16`s: at least every
    /// position a tap of a computed output reads, rounded so that a plane spans an odd number of
    /// cache lines: a tile's 16 rows are 16 planes apart, and with an odd stride in lines they
    /// map to 16 different sets of L1 (with an even one, to as few as 2).
    len32: usize,
    len16: usize,
    /// Offsets of the taps, `ky * wp + kx`, in (ky, kx) order.
    taps: [usize; 49],
    kk: usize,
}

impl Grid {
    fn new(s: &ConvShape) -> Grid {
        let (wp, k) = (s.w + 2 * s.pad, s.kernel);
        assert!(k <= 7, "internal: direct bf16 convolution for kernels up to 7x7");
        let g = round_up(s.out_h() * wp, 32);
        let mut taps = [0; 49];
        for ky in 0..k {
            for kx in 0..k {
                taps[ky * k + kx] = ky * wp + kx;
            }
        }
        Grid {
            wp,
            out_h: s.out_h(),
            out_w: s.out_w(),
            g,
            len32: odd_lines(g + (k - 1) * wp + k, 16),
            len16: odd_lines(g + (k - 1) * wp + k, 32),
            taps,
            kk: k * k,
        }
    }
}

/// The smallest length of at least `min` elements that is an odd number of cache lines of
/// `per_line` elements.
fn odd_lines(min: usize, per_line: usize) -> usize {
    (min.div_ceil(per_line) | 1) * per_line
}

avx512_where_present! {
    /// `dst[i] = pair(lo[i], hi[i])`.
    pub(super) fn pair_row(dst: &mut [MaybeUninit<u32>], lo: &[f32], hi: &[f32]) => pair_row_body
}

#[inline(always)]
fn pair_row_body(dst: &mut [MaybeUninit<u32>], lo: &[f32], hi: &[f32]) {
    for ((d, &l), &h) in dst.iter_mut().zip(lo).zip(hi) {
        d.write(pair(l, h));
    }
}

avx512_where_present! {
    /// `dst[i] = bf16(src[i])`.
    pub(super) fn bf16_row(dst: &mut [MaybeUninit<u16>], src: &[f32]) => bf16_row_body
}

#[inline(always)]
fn bf16_row_body(dst: &mut [MaybeUninit<u16>], src: &[f32]) {
    for (d, &v) in dst.iter_mut().zip(src) {
        d.write((bf16_high(v) >> 16) as u16);
    }
}

/// Where the rows of one image's data sit in a plane of the grid: `rows` rows of `row_len`
/// elements, the first at `first`, rows `wp` apart, in planes of `len` elements.
#[derive(Clone, Copy)]
struct Placement {
    rows: usize,
    row_len: usize,
    first: usize,
    wp: usize,
    len: usize,
}

impl Placement {
    /// The input on the bordered grid, in planes of `len`.
    fn input(s: &ConvShape, grid: &Grid, len: usize) -> Self {
        Placement {
            rows: s.h,
            row_len: s.w,
            first: s.pad * grid.wp + s.pad,
            wp: grid.wp,
            len,
        }
    }

    /// The output (or its gradient) on the output grid.
    fn output(grid: &Grid) -> Self {
        Placement {
            rows: grid.out_h,
            row_len: grid.out_w,
            first: 0,
            wp: grid.wp,
            len: grid.g,
        }
    }
}

/// `planes` planes placed by `at`: plane `p`'s row `iy` written by `row(p, iy, dst)` at its
/// place, every other element (the border, the dropped columns, the tail) zero. Only those are
/// zeroed: a zero-fill of the whole buffer first was a pass as long as the packing.
fn placed_planes<T: ZeroBytes + Send>(planes: usize, at: Placement, row: impl Fn(usize, usize, &mut [MaybeUninit<T>]) + Sync) -> Vec<T> {
    placed_planes_by(planes, at.len, |_| at, row)
}

/// [`placed_planes`] with plane `p` placed by `at(p)`, every plane `len` elements long.
fn placed_planes_by<T: ZeroBytes + Send>(
    planes: usize,
    len: usize,
    at: impl Fn(usize) -> Placement + Sync,
    row: impl Fn(usize, usize, &mut [MaybeUninit<T>]) + Sync,
) -> Vec<T> {
    // SAFETY: every element of every plane is written: the rows at their place, zeros elsewhere.
    unsafe {
        chunks_written(planes * len, len, |p, dst| {
            let at = at(p);
            debug_assert_eq!(at.len, len);
            let mut end = 0;
            for iy in 0..at.rows {
                let start = at.first + iy * at.wp;
                write_zeros(&mut dst[end..start]);
                row(p, iy, &mut dst[start..start + at.row_len]);
                end = start + at.row_len;
            }
            write_zeros(&mut dst[end..]);
        })
    }
}

/// `x` (`batch x cin x h x w`) on the grid as VNNI pairs of channels, then the pointwise
/// channels of `extra` at the output's pixels: `[batch][(cin + extra channels) / 2][len]`.
fn pack_channel_pairs(x: &impl Input, extra: Option<&Pointwise>, s: &ConvShape, grid: &Grid) -> Vec<u32> {
    let (pairs, more) = (s.cin / 2, extra.map_or(0, |e| e.shape.cin / 2));
    let (input, output) = (Placement::input(s, grid, grid.len32), Placement::output(grid));
    let at = |plane: usize| {
        if plane % (pairs + more) < pairs {
            input
        } else {
            Placement { len: grid.len32, ..output }
        }
    };
    placed_planes_by(s.batch * (pairs + more), grid.len32, at, |plane, iy, dst| {
        let (b, q) = (plane / (pairs + more), plane % (pairs + more));
        match extra {
            Some(e) if q >= pairs => e.input.write_pairs(&e.shape, b, q - pairs, iy, dst),
            _ => x.write_pairs(s, b, q, iy, dst),
        }
    })
}

/// Input channels of a forward pass that are already at the output's pixels, read at no tap
/// offset: a 1x1 convolution at the output's size, summed with the pass's own
/// ([`super::split`]'s tap channels, in one pass with the others).
pub(super) struct Pointwise<'a> {
    /// `shape.cin` channels (a multiple of 32) of `shape.h x shape.w`, the pass's output size.
    pub input: &'a dyn Input,
    /// The 1x1 convolution: `input`'s channels to the pass's `cout`, stride 1, no padding.
    pub shape: ConvShape,
    /// Its weights as [`super::taps::forward`] packs them: `[coutp][shape.cin]`.
    pub weights: &'a [u16],
}

/// `planes` planes of `rows x row_len` floats, plane `p` being `src(p)`, as bf16 planes placed
/// by `at`.
fn pack_planes<'a>(src: impl Fn(usize) -> &'a [f32] + Sync, planes: usize, at: Placement) -> Vec<u16> {
    let w = at.row_len;
    placed_planes(planes, at, |plane, iy, dst| {
        bf16_row(dst, &src(plane)[iy * w..][..w]);
    })
}

/// Pairs of `dy` transposed per block: `PAIR_BLOCK` pairs by every channel (16 KiB at 64).
const PAIR_BLOCK: usize = 64;

/// The positions the weight gradient sums over, per image: where output rows are whole blocks of
/// 32 (every paper-width layer), only the output pixels, `oy * out_w + ox`, so that the dropped
/// positions of the grid are not summed (2 of 34 at 32 px); else every position of the grid
/// ([`Grid::g`]).
#[derive(Clone, Copy)]
struct Positions {
    /// Positions per image, a multiple of 32.
    len: usize,
    /// The output row length where the positions are the output pixels.
    compact: Option<usize>,
    wp: usize,
}

impl Positions {
    fn new(grid: &Grid) -> Self {
        let compact = grid.out_w % 32 == 0;
        Positions {
            len: if compact { grid.out_h * grid.out_w } else { grid.g },
            compact: compact.then_some(grid.out_w),
            wp: grid.wp,
        }
    }

    /// The grid position of position `p`; from a multiple of 32, the next 31 follow it on the
    /// grid too (a block of 32 never crosses an output row).
    fn on_grid(&self, p: usize) -> usize {
        self.compact.map_or(p, |ow| p / ow * self.wp + p % ow)
    }

    /// Where `dy`'s rows sit among the positions.
    fn placement(&self, grid: &Grid) -> Placement {
        match self.compact {
            // Planes an odd number of cache lines long (as the grid's, `Grid::len16`): the
            // transpose gathers 16 channels a plane apart, and 128 x 128 pixels are 32 KiB of
            // bf16, which put all 16 in one set of L1.
            Some(ow) => Placement {
                rows: grid.out_h,
                row_len: ow,
                first: 0,
                wp: ow,
                len: odd_lines(self.len, 32),
            },
            None => Placement::output(grid),
        }
    }
}

/// `dy` (`batch x cout x out_h x out_w`) over the weight gradient's positions as VNNI pairs of
/// neighbouring positions by `coutp` channels: `[batch][positions / 2][coutp]`, zero at dropped
/// positions and past `cout`. Two passes: every channel converted to bf16 at its positions
/// (where neighbouring positions are already pairs, one `u32` each), then a blocked transpose of
/// those `u32`s (channels x pairs to pairs x channels), in L1; or, where the positions are the
/// output pixels and the CPU has AVX-512BW, one pass ([`super::pixel_pairs`]: the same bits).
fn pack_position_pairs(dy: &[f32], s: &ConvShape, grid: &Grid, at: &Positions, coutp: usize) -> Vec<u32> {
    if at.compact.is_some() && super::pixel_pairs::applies() {
        super::pixel_pairs::pack(dy, s.batch, s.cout, at.len, coutp)
    } else {
        gathered_position_pairs(dy, s, grid, at, coutp)
    }
}

/// [`pack_position_pairs`] in two passes, on any positions.
fn gathered_position_pairs(dy: &[f32], s: &ConvShape, grid: &Grid, at: &Positions, coutp: usize) -> Vec<u32> {
    // Pairs per image in the result, and between channel planes of the bf16 planes.
    let placement = at.placement(grid);
    let (cout, half, stride) = (s.cout, at.len / 2, placement.len / 2);
    let n = grid.out_h * grid.out_w;
    let planes = pack_planes(|p| &dy[p * n..][..n], s.batch * cout, placement);
    let mut out: Vec<u32> = Vec::with_capacity(s.batch * half * coutp);
    out.spare_capacity_mut()[..s.batch * half * coutp]
        .par_chunks_mut(PAIR_BLOCK * coutp)
        .enumerate()
        .for_each(|(blk, dst)| {
            // Pair rows of the block (image-major), as offsets of their pair in channel 0.
            let rows = dst.len() / coutp;
            let mut base = [0usize; PAIR_BLOCK];
            for (k, o) in base[..rows].iter_mut().enumerate() {
                let (b, pr) = ((blk * PAIR_BLOCK + k) / half, (blk * PAIR_BLOCK + k) % half);
                *o = b * cout * stride + pr;
            }
            let at = PairRows {
                base: &base[..rows],
                cout,
                stride,
                coutp,
            };
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F (just checked); `at` addresses pairs of `planes`.
                unsafe { at.gather(&planes, dst) }
            } else {
                at.copy(&planes, dst)
            }
        });
    // SAFETY: every element was written above.
    unsafe { out.set_len(s.batch * half * coutp) };
    out
}

/// Rows of [`pack_position_pairs`]' output: row `k` holds, for each channel `co < coutp`, the
/// pair at `base[k] + co * stride` of the bf16 planes (as `u32`s), zero from `cout`.
struct PairRows<'a> {
    base: &'a [usize],
    cout: usize,
    /// Pairs from one channel's plane to the next.
    stride: usize,
    coutp: usize,
}

impl PairRows<'_> {
    /// The rows into `dst` (`base.len() x coutp`), one element at a time.
    fn copy(&self, planes: &[u16], dst: &mut [MaybeUninit<u32>]) {
        let pair = |i: usize| planes[2 * i] as u32 | (planes[2 * i + 1] as u32) << 16;
        for (k, &o) in self.base.iter().enumerate() {
            for co in 0..self.coutp {
                dst[k * self.coutp + co].write(if co < self.cout { pair(o + co * self.stride) } else { 0 });
            }
        }
    }

    /// [`copy`](Self::copy) with one AVX-512 gather per 16 channels of a row (a tenth of the
    /// weight gradient's time went to the element-wise copy).
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    unsafe fn gather(&self, planes: &[u16], dst: &mut [MaybeUninit<u32>]) {
        use std::arch::x86_64::*;
        // Every row is written whole in blocks of 16 (`coutp` is a multiple of 32), and the
        // last lane any row reads, pair o + (cout - 1) * stride, lies inside the planes.
        let pairs = planes.len() / 2;
        assert!(
            self.coutp % 16 == 0 && dst.len() == self.base.len() * self.coutp,
            "internal: pair rows of 16-channel blocks"
        );
        assert!(
            self.cout == 0 || self.base.iter().all(|&o| o + (self.cout - 1) * self.stride < pairs),
            "internal: pair gather past the planes"
        );
        let index = super::lane_offsets(self.stride);
        for (k, &o) in self.base.iter().enumerate() {
            let row = &mut dst[k * self.coutp..][..self.coutp];
            for (c, out) in row.chunks_exact_mut(16).enumerate() {
                let co = 16 * c;
                let lanes = self.cout.saturating_sub(co).min(16);
                let v = if lanes == 0 {
                    _mm512_setzero_si512()
                } else {
                    let from = (planes.as_ptr() as *const u32).add(o + co * self.stride) as *const i32;
                    let mask = ((1u32 << lanes) - 1) as __mmask16;
                    _mm512_mask_i32gather_epi32::<4>(_mm512_setzero_si512(), mask, index, from)
                };
                _mm512_storeu_si512(out.as_mut_ptr() as *mut __m512i, v);
            }
        }
    }
}

/// Output positions a forward task computes (4 blocks of 32).
const FORWARD_CHUNK: usize = 128;

/// `y = conv(x, W) + bias`, then `max(y, 0)` with `relu`, `W` given as its tap matrices `wt`
/// ([`super::taps`]: `[kk][coutp][cin]`, `coutp` = `cout` rounded up to 32), the sums starting
/// from each output channel's `bias` (or zero), the output stored as `output` says.
pub(super) fn forward(x: &impl Input, wt: &[u16], bias: Option<&[f32]>, relu: bool, s: &ConvShape, output: Output) -> Vec<f32> {
    forward_with(x, wt, None, bias, relu, s, output)
}

/// [`forward`] with the sums of `extra`'s pointwise channels added to every output block, as
/// more steps of its sum.
pub(super) fn forward_with(
    x: &impl Input,
    wt: &[u16],
    extra: Option<&Pointwise>,
    bias: Option<&[f32]>,
    relu: bool,
    s: &ConvShape,
    output: Output,
) -> Vec<f32> {
    let grid = Grid::new(s);
    let wt = with_pointwise(wt, extra, s, &grid);
    let xp = pack_channel_pairs(x, extra, s, &grid);
    forward_packed(&xp, &wt, extra.map_or(0, |e| e.shape.cin), bias, relu, s, output)
}

/// [`forward_with`] with the ReLU, its output stored as the packed input of `next`, the
/// convolution that reads it ([`PairGrid`]): for output rows and channels of whole blocks of 32
/// ([`to_grid_applies`]).
pub(super) fn forward_to_grid(
    x: &impl Input,
    wt: &[u16],
    extra: Option<&Pointwise>,
    bias: Option<&[f32]>,
    s: &ConvShape,
    next: &ConvShape,
) -> PairGrid {
    assert!(
        to_grid_applies(s, next),
        "internal: {s:?} cannot store the packed input of {next:?}"
    );
    let grid = Grid::new(s);
    let wt = with_pointwise(wt, extra, s, &grid);
    let more = extra.map_or(0, |e| e.shape.cin);
    let xp = pack_channel_pairs(x, extra, s, &grid);
    let steps = sum_steps(s, &grid, more);
    let x_of = |b: usize| xp[b * (s.cin + more) / 2 * grid.len32..].as_ptr();
    rows_to_grid(s, &grid, (&wt, &steps, x_of), bias, next)
}

/// [`forward`] of `s` on its input already packed ([`forward_to_grid`]'s output for `s`).
pub(super) fn forward_from_grid(x: &PairGrid, wt: &[u16], bias: Option<&[f32]>, relu: bool, s: &ConvShape, output: Output) -> Vec<f32> {
    assert_eq!(x.shape, *s, "internal: a packed input of another convolution");
    forward_packed(x.pairs(), wt, 0, bias, relu, s, output)
}

/// Whether [`forward_to_grid`] runs `s` into the packed input of `next`: `s`'s output rows and
/// channels are whole blocks of 32, and `next` is a pass here reading that output.
pub(super) fn to_grid_applies(s: &ConvShape, next: &ConvShape) -> bool {
    let reads = (next.batch, next.cin, next.h, next.w) == (s.batch, s.cout, s.out_h(), s.out_w());
    reads && applies(next) && applies(s) && s.out_w() % 32 == 0 && s.cout % 32 == 0
}

/// `wt` with `extra`'s pointwise weights appended as more tap matrices, one per `cin` of them,
/// so that every step's A rows are `cin` apart (the steps of [`sum_steps`]).
fn with_pointwise<'a>(wt: &'a [u16], extra: Option<&Pointwise>, s: &ConvShape, grid: &Grid) -> Cow<'a, [u16]> {
    let (cin, cout) = (s.cin, s.cout);
    let coutp = round_up(cout, 32);
    assert_eq!(wt.len(), grid.kk * coutp * cin, "internal: tap matrices do not match {s:?}");
    let Some(e) = extra else { return wt.into() };
    let more = e.shape.cin;
    let (p, want) = (e.shape, (s.batch, cout, grid.out_h, grid.out_w, 1, 1, 0));
    let fits = (p.batch, p.cout, p.h, p.w, p.kernel, p.stride, p.pad) == want;
    assert!(
        fits && more % 32 == 0 && e.weights.len() == coutp * more,
        "internal: pointwise channels do not match {s:?}"
    );
    let mut all = wt.to_vec();
    all.resize(wt.len() + more.div_ceil(cin) * coutp * cin, 0);
    for c in 0..more / 32 {
        let (tap, col) = (grid.kk + c * 32 / cin, c * 32 % cin);
        for row in 0..coutp {
            all[(tap * coutp + row) * cin + col..][..32].copy_from_slice(&e.weights[row * more + c * 32..][..32]);
        }
    }
    all.into()
}

/// The steps of one block's sum: (tap, block of 32 input channels) as (A, B) offsets into the
/// tap matrices and an image's planes, then the `more` pointwise channels' blocks (their
/// weights appended by [`with_pointwise`]; their planes follow the input's, read at no tap
/// offset).
fn sum_steps(s: &ConvShape, grid: &Grid, more: usize) -> Vec<(usize, usize)> {
    let (cin, len, coutp) = (s.cin, grid.len32, round_up(s.cout, 32));
    (0..grid.kk)
        .flat_map(|t| (0..cin / 32).map(move |c| (t * coutp * cin + c * 32, c * 16 * len + grid.taps[t])))
        .chain((0..more / 32).map(|c| ((grid.kk + c * 32 / cin) * coutp * cin + c * 32 % cin, (cin / 2 + c * 16) * len)))
        .collect()
}

/// The forward pass from its packed input `xp` (`more` pointwise channels after the input's,
/// their weights appended to `wt`).
fn forward_packed(xp: &[u32], wt: &[u16], more: usize, bias: Option<&[f32]>, relu: bool, s: &ConvShape, output: Output) -> Vec<f32> {
    let grid = Grid::new(s);
    let (cin, cout, len) = (s.cin, s.cout, grid.len32);
    let coutp = round_up(cout, 32);
    assert_eq!(
        xp.len(),
        s.batch * (cin + more) / 2 * len,
        "internal: packed input does not match {s:?}"
    );
    let steps = sum_steps(s, &grid, more);
    let ohw = grid.out_h * grid.out_w;
    let x_of = |b: usize| xp[b * (cin + more) / 2 * len..].as_ptr();
    if grid.out_w % 32 == 0 && cout % 32 == 0 {
        return forward_rows(s, &grid, (wt, &steps, x_of), bias, relu, output);
    }
    let tasks: Vec<(usize, usize)> = (0..s.batch)
        .flat_map(|b| (0..grid.g).step_by(FORWARD_CHUNK).map(move |g0| (b, g0)))
        .collect();
    let task = |dst: SharedMut, (b, g0): (usize, usize)| {
        let mut c = [0f32; 32 * 32];
        let x_b = x_of(b);
        // SAFETY: every step reads 32 rows of a tap's weights and 16 channel pairs of 32
        // positions of image b's planes at g + offset < len (Grid::len32); the block is stored
        // in `c`; the task writes only the output pixels of its positions [g0, g0 + chunk).
        unsafe {
            let tiles = Tiles::configure();
            for gb in (g0..(g0 + FORWARD_CHUNK).min(grid.g)).step_by(32) {
                for i in (0..coutp).step_by(32) {
                    let step = |k: usize| {
                        let (a, bo) = steps[k];
                        (wt.as_ptr().add(a + i * cin), x_b.add(bo + gb) as *const u16)
                    };
                    block_sum(
                        &tiles,
                        steps.len(),
                        step,
                        (cin * 2, 16 * cin),
                        len * 4,
                        (c.as_mut_ptr(), 32),
                        None,
                        Store::PLAIN,
                    );
                    write_block(&c, (dst, b * cout * ohw), (i, cout), gb, &grid, bias, relu);
                }
            }
        }
    };
    // SAFETY: the tasks cover positions [0, grid.g) of every image, which hold every output pixel.
    unsafe { written_vec(s.output_len(), |dst| tasks.into_par_iter().for_each(|t| task(dst, t))) }
}

/// [`forward`] where output rows are whole blocks of 32 pixels and the channels whole blocks of
/// 32 (every layer of the paper-width U-Net at 32 px and up): each block's tiles start from the
/// bias and are stored straight into the output planes, the ReLU applied to them as they are
/// stored (at the paper's power-of-two sizes the planes are a multiple of 4 KiB apart, so a pass
/// over a stored block afterwards met its 32 rows in one set of L1: 4% of an Ours-C4 inference
/// in `perf`).
fn forward_rows(
    s: &ConvShape,
    grid: &Grid,
    sums: (&[u16], &[(usize, usize)], impl Fn(usize) -> *const u32 + Sync),
    bias: Option<&[f32]>,
    relu: bool,
    output: Output,
) -> Vec<f32> {
    let (cout, ohw, ow) = (s.cout, grid.out_h * grid.out_w, grid.out_w);
    let store = Store {
        relu,
        streaming: output == Output::Result && s.output_len() * 4 >= stream_bytes(),
        pairs: false,
    };
    // SAFETY: the rows cover every output pixel of every channel once; the block of channels
    // [i, i + 32) x pixels [ox0, ox0 + 32) of row oy lies inside image b's output (cout and
    // out_w are multiples of 32).
    unsafe {
        written_vec(s.output_len(), |dst| {
            let at = |b: usize, i: usize, oy: usize, ox0: usize| ((b * cout + i) * ohw + oy * ow + ox0, ohw);
            in_rows(s, grid, sums, bias, store, (dst, at), |_, _| ())
        })
    }
}

/// [`forward_rows`] with the ReLU, the output stored as `next`'s packed input: VNNI pairs of
/// channels on `next`'s bordered grid ([`PairGrid`]), its border zero.
fn rows_to_grid(
    s: &ConvShape,
    grid: &Grid,
    sums: (&[u16], &[(usize, usize)], impl Fn(usize) -> *const u32 + Sync),
    bias: Option<&[f32]>,
    next: &ConvShape,
) -> PairGrid {
    let (layout, oh, ow, planes) = (Grid::new(next), grid.out_h, grid.out_w, s.cout / 2);
    let (wp, len, pad) = (layout.wp, layout.len32, next.pad);
    let store = Store {
        relu: true,
        streaming: false,
        pairs: true,
    };
    let total = s.batch * planes * len;
    let mut data: Vec<u32> = Vec::with_capacity(total);
    // Where pixel (oy, 0) of a plane sits; the zeros of the border follow each row: the gap to
    // the next row's first pixel, or after the last row the rest of the plane.
    let first = |oy: usize| (oy + pad) * wp + pad;
    let shared = SharedMut(data.as_mut_ptr() as *mut f32);
    // Pairs of channels i and i + 1 from pixel (oy, ox0): in plane b * planes + i / 2.
    let at = |b: usize, i: usize, oy: usize, ox0: usize| ((b * planes + i / 2) * len + first(oy) + ox0, len);
    let border = |b: usize, oy: usize| {
        let shared = shared;
        for q in 0..planes {
            let plane = (shared.0 as *mut u32).wrapping_add((b * planes + q) * len);
            let end = if oy + 1 < oh { first(oy + 1) } else { len };
            // SAFETY: [first(oy) + ow, end) lies inside the plane (`first(oh - 1) + ow <= len`,
            // Grid::len32 holding every position a tap reads); for the first row also the
            // head [0, first(0)); no other task writes these.
            unsafe {
                std::ptr::write_bytes(plane.add(first(oy) + ow), 0, end - first(oy) - ow);
                if oy == 0 {
                    std::ptr::write_bytes(plane, 0, first(0));
                }
            }
        }
    };
    // SAFETY: each task (b, oy) writes row oy of every plane of image b, and the zeros after it
    // (and before it for row 0): together every element of `data` once.
    unsafe {
        in_rows(s, grid, sums, bias, store, (shared, at), border);
        data.set_len(total);
    }
    PairGrid::new(data, *next, wp, len)
}

/// The forward pass's blocks by output rows, for [`forward_rows`] and [`rows_to_grid`]: tasks
/// of one output row `oy` of image `b`, each block of channels `[i, i + 32)` x pixels `[ox0,
/// ox0 + 32)` stored as `store` says at `dst + at(b, i, oy, ox0)` (an offset in elements of
/// `dst`, f32s or pairs, and the `ldc`), then `after(b, oy)`.
///
/// # Safety
/// `at` must give blocks inside the output, no two tasks' alike, and `after` write only what no
/// other task writes.
unsafe fn in_rows(
    s: &ConvShape,
    grid: &Grid,
    (wt, steps, x_of): (&[u16], &[(usize, usize)], impl Fn(usize) -> *const u32 + Sync),
    bias: Option<&[f32]>,
    store: Store,
    (dst, at): (SharedMut, impl Fn(usize, usize, usize, usize) -> (usize, usize) + Sync),
    after: impl Fn(usize, usize) + Sync,
) {
    let (cin, cout, len, ow) = (s.cin, s.cout, grid.len32, grid.out_w);
    // Each channel's bias repeated over a row of 32: the tiles' starting value (else zero).
    let bias32: Option<Vec<f32>> = bias.map(|b| b.iter().flat_map(|&v| [v; 32]).collect());
    let task = |(b, oy): (usize, usize)| {
        let (dst, x_b) = (dst, x_of(b));
        // SAFETY: every step reads 32 rows of a tap's weights and 16 channel pairs of 32
        // positions of image b's planes at g + offset < len (Grid::len32); the caller's `at`
        // gives the block's place.
        unsafe {
            let tiles = Tiles::configure();
            // Channel blocks outside: one block's weights (9 taps x 32 x cin) stay in L1 over
            // the row's blocks of pixels. (Pixels outside measured slower: `bf16_conv`, three
            // alternating rounds, paper level 0 forward 674-753 GFLOP/s against 772-983.)
            for i in (0..cout).step_by(32) {
                for ox0 in (0..ow).step_by(32) {
                    let gb = oy * grid.wp + ox0;
                    let step = |k: usize| {
                        let (a, bo) = steps[k];
                        (wt.as_ptr().add(a + i * cin), x_b.add(bo + gb) as *const u16)
                    };
                    let init = bias32.as_ref().map(|v| (v.as_ptr().add(i * 32), 32));
                    // An offset in f32s or in pairs: both 4 bytes.
                    let (offset, ldc) = at(b, i, oy, ox0);
                    block_sum(
                        &tiles,
                        steps.len(),
                        step,
                        (cin * 2, 16 * cin),
                        len * 4,
                        (dst.0.add(offset), ldc),
                        init,
                        store,
                    );
                }
            }
            if store.streaming {
                fence();
            }
        }
        after(b, oy);
    };
    let rows: Vec<(usize, usize)> = (0..s.batch).flat_map(|b| (0..grid.out_h).map(move |oy| (b, oy))).collect();
    rows.into_par_iter().for_each(task);
}

/// The size from which outputs are written with streaming stores ([`Store::streaming`]): 1 MiB
/// (a core's L2 on the EPYCs measured), but 32 MiB (the last-level cache) on AMD family 19h
/// (Zen 4). A convolution's output is a new buffer, whose lines are in no cache: a plain store
/// first reads each line from memory, and an output larger than the L2 leaves it before the
/// next pass reads it. On the Zen 4 EPYC, a chain of 4 x 64 -> 64 convolutions at 256 px (67
/// MB outputs, an Ours-C4 inference's KPAL level 0), each output the next one's input, three
/// rounds in one process: 305-351 GFLOP/s plain, 334-382 streaming; whole networks with the
/// line at 4 or 16 MiB there were no faster, or slower, than at 32. On the Zen 5 EPYC, whole
/// networks (`bench configs/paper/NAME.toml --set train.batch_size=1 --precision bf16`, the
/// lines alternating in one binary, four rounds), against streaming only from 32 MiB: KPAL-C
/// steps 0.103-0.108 s against 0.105-0.113 s and inference 1.99-2.06 against 2.10-2.14 s/MP,
/// Ours-C4 steps 0.66-0.71 against 0.69-0.72 s in a slow stretch of the machine (its forward
/// phase 0.205-0.217 against 0.223-0.231 s); 2 and 4 MiB measured as 1 MiB (docs/benchmarks.md).
/// Other CPUs take the Zen 5's line, unmeasured (the AMX tile units store plainly in any case).
/// (Streaming needs 64-byte aligned rows, which mimalloc's blocks of this size have: every
/// output of 1 MiB or more in an Ours-C4 training step was; elsewhere the stores fall back to
/// plain ones.)
pub(super) fn stream_bytes() -> usize {
    static BYTES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *BYTES.get_or_init(|| {
        if crate::ops::tiles::amd_family() == Some(0x19) {
            32 << 20
        } else {
            1 << 20
        }
    })
}

/// Writes block `c` (channels `i..i + 32`, positions `gb..gb + 32`) into image `(out, base)`'s
/// output pixels, adding the bias and applying the ReLU; dropped positions and channels past
/// `cout` are skipped.
///
/// # Safety
/// `out + base` is the image's `cout x out_h x out_w` output, and no other thread writes these pixels.
unsafe fn write_block(
    c: &[f32; 1024],
    (out, base): (SharedMut, usize),
    (i, cout): (usize, usize),
    gb: usize,
    grid: &Grid,
    bias: Option<&[f32]>,
    relu: bool,
) {
    let ohw = grid.out_h * grid.out_w;
    // Runs of valid positions: (first column in the block, count, output pixel).
    let mut runs = [(0usize, 0usize, 0usize); 33];
    let mut n = 0;
    let mut j = 0;
    while j < 32 {
        let pos = gb + j;
        let (oy, ox) = (pos / grid.wp, pos % grid.wp);
        if oy >= grid.out_h {
            break;
        }
        if ox >= grid.out_w {
            j += grid.wp - ox;
            continue;
        }
        let count = (grid.out_w - ox).min(32 - j);
        runs[n] = (j, count, oy * grid.out_w + ox);
        n += 1;
        j += count;
    }
    for r in 0..32.min(cout - i) {
        let co = i + r;
        let add = bias.map_or(0.0, |b| b[co]);
        let plane = out.0.add(base + co * ohw);
        for &(j, count, px) in &runs[..n] {
            let dst = std::slice::from_raw_parts_mut(plane.add(px), count);
            let src = &c[r * 32 + j..][..count];
            for (d, &v) in dst.iter_mut().zip(src) {
                let sum = v + add;
                *d = if relu { sum.max(0.0) } else { sum };
            }
        }
    }
}

/// [`Positions`] a weight-gradient task sums per pass over its taps (both operands' chunk,
/// 32 channels of each, stays in L2 for the nine taps).
const WEIGHT_CHUNK: usize = 512;

/// Weight-gradient tasks to aim for: a few per thread on small machines. A constant, not the
/// pool's size, so that the order of the sums (and so the result) does not depend on the
/// thread count.
const WEIGHT_TASKS: usize = 16;

/// The gradient of the weight: `cout x cin x k x k`.
pub(super) fn backward_weight(x: &impl Input, dy: &[f32], s: &ConvShape) -> Vec<f32> {
    let grid = Grid::new(s);
    let (cin, cout, len, kk) = (s.cin, s.cout, grid.len16, grid.kk);
    let coutp = round_up(cout, 32);
    let x1 = placed_planes(s.batch * cin, Placement::input(s, &grid, grid.len16), |p, iy, dst| {
        x.write_bf16(s, p / cin, p % cin, iy, dst)
    });
    let at = Positions::new(&grid);
    let dy2 = pack_position_pairs(dy, s, &grid, &at, coutp);
    let blocks: Vec<(usize, usize)> = (0..cin / 32).flat_map(|i| (0..coutp / 32).map(move |q| (i, q))).collect();
    // The positions in chunks (image, first position), split into parts so that there are
    // several tasks even where there are few blocks (64 -> 64 has 4): with one task per block,
    // a thread that a neighbour on the machine slows down holds up the whole pass.
    let chunks: Vec<(usize, usize)> = (0..s.batch)
        .flat_map(|b| (0..at.len).step_by(WEIGHT_CHUNK).map(move |g0| (b, g0)))
        .collect();
    let parts = (WEIGHT_TASKS / blocks.len()).clamp(1, chunks.len());
    let tasks: Vec<((usize, usize), &[(usize, usize)])> = blocks
        .iter()
        .flat_map(|&blk| chunks.chunks(chunks.len().div_ceil(parts)).map(move |part| (blk, part)))
        .collect();
    // Each task: taps x (32 input x 32 output channels) over its chunks, accumulated in f32.
    let sums: Vec<Vec<f32>> = tasks
        .par_iter()
        .map(|&((i, q), part)| {
            let mut acc = vec![0f32; kk * 32 * 32];
            // SAFETY: A steps read 32 channel rows of image b at 32 grid positions from
            // on_grid(p) (inside one output row where the positions are compact, else
            // consecutive grid positions), below g + offset < len; B steps 16 position
            // pairs of 32 channels of dy2; `acc` holds the kk blocks.
            unsafe {
                let tiles = Tiles::configure();
                for &(b, g0) in part {
                    let xa = x1.as_ptr().add((b * cin + i * 32) * len);
                    let db = dy2.as_ptr().add(b * at.len / 2 * coutp + q * 32) as *const u16;
                    let steps = (WEIGHT_CHUNK.min(at.len - g0)) / 32;
                    // The steps' grid positions, worked out once for the taps (not a division
                    // in every group's step).
                    let mut on_grid = [0usize; WEIGHT_CHUNK / 32];
                    for (k, o) in on_grid[..steps].iter_mut().enumerate() {
                        *o = at.on_grid(g0 + 32 * k);
                    }
                    for t in 0..kk {
                        let tap = grid.taps[t];
                        let step = |k: usize| (xa.add(on_grid[k] + tap), db.add((g0 / 2 + 16 * k) * coutp * 2));
                        let c = acc.as_mut_ptr().add(t * 1024);
                        block_sum(
                            &tiles,
                            steps,
                            step,
                            (len * 2, 16 * len),
                            coutp * 4,
                            (c, 32),
                            Some((c, 32)),
                            Store::PLAIN,
                        );
                    }
                }
            }
            acc
        })
        .collect();
    added_by_output_block(&tasks, &sums, s)
}

/// The weight gradient of `s` from its tasks' sums (`sums[k]`: task `k`'s `kk` blocks of 32
/// input x 32 output channels, `tasks[k]` = ((input block, output block), its positions)),
/// each weight's parts added in task order, in parallel over blocks of 32 output channels:
/// each block's rows of `dw` are one slice, written in their own order (output channel, input
/// channel, tap; one pass, where the serial scatter it replaces wrote a line per weight).
fn added_by_output_block(tasks: &[((usize, usize), &[(usize, usize)])], sums: &[Vec<f32>], s: &ConvShape) -> Vec<f32> {
    let kk = s.kernel * s.kernel;
    let row = s.cin * kk;
    let mut dw = vec![0f32; s.weight_len()];
    dw.par_chunks_mut(32 * row).enumerate().for_each(|(q, rows)| {
        for (&((i, _), _), acc) in tasks.iter().zip(sums).filter(|(&((_, tq), _), _)| tq == q) {
            for (col, w) in rows.chunks_exact_mut(row).enumerate() {
                for r in 0..32 {
                    let at = &mut w[(i * 32 + r) * kk..][..kk];
                    for (t, v) in at.iter_mut().enumerate() {
                        *v += acc[t * 1024 + r * 32 + col];
                    }
                }
            }
        }
    });
    dw
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The one-pass pixel pairs ([`super::super::pixel_pairs`]) equal the two passes, bit for
    /// bit: channel counts that fill their blocks of 16 and that do not (zero lanes, a block
    /// wholly past `cout`), two images, and the values where rounding differs: ties to even,
    /// NaNs (made quiet), subnormals (kept), infinities and signed zeros.
    #[test]
    fn pixel_pairs_match_the_gathered_ones() {
        if !super::super::pixel_pairs::applies() {
            eprintln!("no AVX-512BW here: the one-pass pixel pairs are not run");
            return;
        }
        let mut rng = crate::rng::Rng::new(9);
        let specials = [
            f32::from_bits(0x3F80_8000), // a tie, rounded down to even
            f32::from_bits(0x3F81_8000), // a tie, rounded up to even
            f32::from_bits(0x7F80_0001), // a signalling NaN
            f32::from_bits(0xFFC1_2345), // a quiet NaN with a payload
            f32::from_bits(0x0000_8001), // a subnormal
            f32::from_bits(0x807F_FFFF), // the largest negative subnormal
            f32::INFINITY,
            f32::NEG_INFINITY,
            -0.0,
            f32::MAX,
        ];
        // The last two: images of 144 and 192 pairs, in tasks of 128 pairs and the rest, none
        // of which may cross into the next image.
        for (cout, coutp, (oh, ow)) in [
            (64, 64, (3, 32)),
            (25, 32, (2, 64)),
            (3, 32, (1, 32)),
            (40, 64, (2, 32)),
            (16, 32, (4, 32)),
            (32, 32, (9, 32)),
            (33, 64, (3, 128)),
        ] {
            let s = ConvShape {
                batch: 2,
                cin: 32,
                cout,
                h: oh,
                w: ow,
                kernel: 3,
                stride: 1,
                pad: 1,
            };
            let dy: Vec<f32> = (0..s.output_len())
                .map(|i| {
                    if i % 7 == 3 {
                        specials[(i / 7) % specials.len()]
                    } else {
                        rng.range(-4.0, 4.0)
                    }
                })
                .collect();
            let grid = Grid::new(&s);
            let at = Positions::new(&grid);
            assert!(at.compact.is_some(), "rows of 32 pixels give compact positions");
            let want = gathered_position_pairs(&dy, &s, &grid, &at, coutp);
            let got = super::super::pixel_pairs::pack(&dy, s.batch, cout, at.len, coutp);
            assert_eq!(got.len(), want.len(), "cout {cout}");
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                assert_eq!(
                    g,
                    w,
                    "cout {cout}, coutp {coutp}, {oh} x {ow}: pair row {}, channel {}",
                    i / coutp,
                    i % coutp
                );
            }
        }
    }

    /// A pass stored as the next one's packed input ([`forward_to_grid`]) holds exactly what
    /// packing its f32 output gives, border and tail zeros included: the same padding as the
    /// next convolution's and others (its 1x1 without a border, 5x5 with two rows), one and two
    /// images; and packed again as an [`Input`], it gives itself.
    #[test]
    fn a_grid_output_is_the_packed_output() {
        if !crate::ops::tiles::available() {
            eprintln!("DECOMPDN_NO_BF16 is set: the bf16 convolution is not run");
            return;
        }
        let mut rng = crate::rng::Rng::new(3);
        let mut pseudo = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.range(-1.0, 1.0)).collect() };
        for (batch, cin, cout, (h, w), next_kernel) in [(2, 32, 64, (3, 32), 3), (1, 64, 32, (2, 64), 1), (1, 32, 32, (4, 32), 5)] {
            let s = crate::ops::conv::tests::shape3(batch, cin, cout, h, w);
            let next = ConvShape {
                cin: cout,
                cout: 32,
                kernel: next_kernel,
                pad: next_kernel / 2,
                ..s
            };
            assert!(to_grid_applies(&s, &next));
            let (x, bias) = (pseudo(s.input_len()), pseudo(cout));
            let wt = super::super::taps::forward(&pseudo(s.weight_len()), &s);
            let y = forward(&Channels::all(&x, &s), &wt, Some(&bias), true, &s, Output::Result);
            let want = pack_channel_pairs(&Channels::all(&y, &next), None, &next, &Grid::new(&next));
            let got = forward_to_grid(&Channels::all(&x, &s), &wt, None, Some(&bias), &s, &next);
            assert_eq!(got.pairs(), &want[..], "{s:?} into {next:?}");
            // And read as an input (its rows copied), it packs into itself.
            assert_eq!(pack_channel_pairs(&got, None, &next, &Grid::new(&next)), want, "{next:?} repacked");
        }
    }

    /// The gathered pair rows equal the element-wise copy (the path of CPUs without AVX-512F),
    /// for channel counts that fill their blocks of 16 and that do not (the zero lanes), rows
    /// from two images, and a block of channels wholly past `cout`.
    #[test]
    fn gathered_pair_rows_match_the_copy() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            eprintln!("no AVX-512F here: the gather is not run (the copy is)");
            return;
        }
        let mut rng = crate::rng::Rng::new(5);
        for (cout, coutp) in [(32, 32), (33, 64), (12, 32), (64, 64)] {
            let (batch, half) = (2, 48);
            let planes: Vec<u16> = (0..batch * cout * half * 2).map(|_| (rng.f32() * 65535.0) as u16).collect();
            // Pairs 40..48 of image 0 and 0..8 of image 1, as in a block that crosses images.
            let base: Vec<usize> = (40..48).chain(0..8).map(|p| if p >= 40 { p } else { cout * half + p }).collect();
            let at = PairRows {
                base: &base,
                cout,
                stride: half,
                coutp,
            };
            let mut want = vec![MaybeUninit::new(u32::MAX); base.len() * coutp];
            let mut got = vec![MaybeUninit::new(u32::MAX); base.len() * coutp];
            at.copy(&planes, &mut want);
            // SAFETY: the CPU has AVX-512F (checked above).
            unsafe { at.gather(&planes, &mut got) };
            // SAFETY: both were written in full (every element starts initialised).
            let (want, got): (Vec<u32>, Vec<u32>) = unsafe {
                (
                    want.iter().map(|v| v.assume_init()).collect(),
                    got.iter().map(|v| v.assume_init()).collect(),
                )
            };
            assert_eq!(got, want, "cout {cout}, coutp {coutp}");
            assert!(want.chunks(coutp).all(|row| row[cout..].iter().all(|&v| v == 0)), "zero past cout");
            assert_eq!(
                want[coutp + 1],
                planes[2 * (41 + half)] as u32 | (planes[2 * (41 + half) + 1] as u32) << 16
            );
        }
    }
}
