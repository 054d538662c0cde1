//! The weight gradient's `B` operand where its positions are the output pixels (rows of whole
//! blocks of 32: every paper-width layer; [`super::direct`]'s `Positions`): `dy` as VNNI pairs
//! of neighbouring pixels by channel, `[batch][pixels / 2][coutp]`, rounded and transposed in
//! registers in one pass over `dy`.
//!
//! Each step reads 32 pixels of 16 channels (32 registers), rounds them to bf16 as
//! [`bf16_high`](crate::ops::tiles::bf16_high) does (nearest even, NaN kept quiet, subnormals
//! kept: not `VCVTNE2PS2BF16`, which flushes them), pairs the neighbouring pixels of each
//! channel into one register of 16 pairs (`VPERMT2W`), transposes the 16 x 16 pairs and stores
//! 16 rows of 16 channels. The pass it replaces wrote every channel's bf16 plane, then gathered
//! the pairs across the planes: twice the memory traffic, and `PairRows::gather`'s AVX-512
//! gathers took 8% of a 64 -> 64 weight gradient at 128 px (`perf`).

use crate::ops::tiles::rounded;
use rayon::prelude::*;
use std::arch::x86_64::*;
use std::mem::MaybeUninit;

/// Pairs a task writes, at most (a multiple of 16, as the pairs of an image are).
const TASK_PAIRS: usize = 128;

/// Whether [`pack`] runs on this CPU: AVX-512F and AVX-512BW (the word permutes).
pub(super) fn applies() -> bool {
    is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bw")
}

/// `dy` (`batch x cout x n` floats, `n` a multiple of 32) as `[batch][n / 2][coutp]` pairs:
/// element `(b, p, co)` holds the bf16 of pixels `2 p` (low half) and `2 p + 1` (high half) of
/// channel `co` of image `b`, zero from `cout` (`coutp` a multiple of 16, at least `cout`).
pub(super) fn pack(dy: &[f32], batch: usize, cout: usize, n: usize, coutp: usize) -> Vec<u32> {
    assert!(applies(), "internal: pixel pairs without AVX-512BW");
    assert!(
        n % 32 == 0 && coutp % 16 == 0 && coutp >= cout,
        "internal: pixel pairs of {n} pixels, {coutp} channels"
    );
    assert_eq!(dy.len(), batch * cout * n, "internal: dy does not match its shape");
    let (half, len) = (n / 2, batch * n / 2 * coutp);
    let mut out: Vec<u32> = Vec::with_capacity(len);
    if len > 0 {
        // Each image's rows in tasks of up to TASK_PAIRS pairs (a multiple of 16, as `half` is),
        // so that no task crosses from one image into the next.
        out.spare_capacity_mut()[..len]
            .par_chunks_mut(half * coutp)
            .enumerate()
            .for_each(|(b, rows)| {
                let image = &dy[b * cout * n..][..cout * n];
                rows.par_chunks_mut(TASK_PAIRS * coutp).enumerate().for_each(|(task, dst)| {
                    let p0 = task * TASK_PAIRS;
                    // Channels outside: 16 channels' runs read in order, where all the channels at
                    // once were more streams than the prefetchers follow.
                    for c0 in (0..coutp).step_by(16) {
                        for (k, rows) in dst.chunks_exact_mut(16 * coutp).enumerate() {
                            // SAFETY: the CPU has AVX-512F and AVX-512BW (asserted above); `image`
                            // holds cout planes of n; pixels 2 (p0 + 16 k) .. + 32 lie inside them
                            // (the task's pairs are image b's, in blocks of 16); `rows` holds 16
                            // rows of coutp pairs, and c0 + 16 <= coutp.
                            unsafe { block(image, (cout, n), 2 * (p0 + 16 * k), rows, (c0, coutp)) };
                        }
                    }
                })
            });
    }
    // SAFETY: the tasks wrote every row of every image, in blocks of 16 pairs.
    unsafe { out.set_len(len) };
    out
}

/// Channels `c0 .. c0 + 16` of the 16 rows of pairs from pixel `x0` (`x0 .. x0 + 32` of each
/// of those channels of `image`, `cout` planes of `n`), the rows `coutp` pairs long, into `rows`.
///
/// # Safety
/// The CPU must have AVX-512F and AVX-512BW, `image` hold `cout` planes of `n` floats, `x0 + 32
/// <= n`, `c0 + 16 <= coutp`, and `rows` hold `16 coutp` pairs.
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn block(image: &[f32], (cout, n): (usize, usize), x0: usize, rows: &mut [MaybeUninit<u32>], (c0, coutp): (usize, usize)) {
    debug_assert!(x0 + 32 <= n && c0 + 16 <= coutp && rows.len() == 16 * coutp);
    let mut v = [_mm512_setzero_si512(); 16];
    for (c, reg) in v.iter_mut().enumerate().take(cout.saturating_sub(c0).min(16)) {
        let src = image.as_ptr().add((c0 + c) * n + x0);
        *reg = pair_up(rounded(_mm512_loadu_ps(src)), rounded(_mm512_loadu_ps(src.add(16))));
    }
    transpose(&mut v);
    for (r, reg) in v.iter().enumerate() {
        _mm512_storeu_si512(rows.as_mut_ptr().add(r * coutp + c0) as *mut __m512i, *reg);
    }
}

/// The 16 pairs of 32 consecutive pixels, `lo` holding pixels 0-15 and `hi` 16-31 as
/// [`rounded`] leaves them: lane `p` = pixel `2 p` in its low half, `2 p + 1` in its high half.
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn pair_up(lo: __m512i, hi: __m512i) -> __m512i {
    // Word w of the result is pixel w: the high word of lane w of `lo` (word 2 w + 1), or of
    // lane w - 16 of `hi` (word 32 + 2 (w - 16) + 1 of the two sources): 2 w + 1 either way.
    let index: [i16; 32] = std::array::from_fn(|w| 2 * w as i16 + 1);
    _mm512_permutex2var_epi16(lo, _mm512_loadu_si512(index.as_ptr() as *const __m512i), hi)
}

/// `v` transposed as a 16 x 16 matrix of 32-bit lanes (row `r` = register `r`): unpacks of
/// 32-bit then 64-bit lanes within 128-bit quarters, then two rounds of quarter shuffles.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn transpose(v: &mut [__m512i; 16]) {
    let mut t = [_mm512_setzero_si512(); 16];
    for i in 0..8 {
        t[2 * i] = _mm512_unpacklo_epi32(v[2 * i], v[2 * i + 1]);
        t[2 * i + 1] = _mm512_unpackhi_epi32(v[2 * i], v[2 * i + 1]);
    }
    for i in 0..4 {
        let (a, b, c, d) = (t[4 * i], t[4 * i + 1], t[4 * i + 2], t[4 * i + 3]);
        v[4 * i] = _mm512_unpacklo_epi64(a, c);
        v[4 * i + 1] = _mm512_unpackhi_epi64(a, c);
        v[4 * i + 2] = _mm512_unpacklo_epi64(b, d);
        v[4 * i + 3] = _mm512_unpackhi_epi64(b, d);
    }
    // Quarters 0 and 2 of each source (0x88), or 1 and 3 (0xDD).
    for h in 0..2 {
        for j in 0..4 {
            let (a, b) = (v[8 * h + j], v[8 * h + 4 + j]);
            t[8 * h + j] = _mm512_shuffle_i32x4::<0x88>(a, b);
            t[8 * h + 4 + j] = _mm512_shuffle_i32x4::<0xDD>(a, b);
        }
    }
    for j in 0..8 {
        v[j] = _mm512_shuffle_i32x4::<0x88>(t[j], t[8 + j]);
        v[8 + j] = _mm512_shuffle_i32x4::<0xDD>(t[j], t[8 + j]);
    }
}
