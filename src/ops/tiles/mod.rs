//! bf16 matrix products in blocks of 32 x 32, the building block of the bf16 mixed-precision
//! mode of issue 19: operands rounded to bf16 (round to nearest even) when packed into the AMX
//! tiles' layouts, products summed in f32, results in f32. Three units run [`block_sum`] from
//! the same packed memory:
//!
//! - [`amx`]: the AMX-BF16 tile units (Intel Sapphire Rapids and later), in `asm!` (stable,
//!   where `is_x86_feature_detected!("amx-bf16")` and the AMX intrinsics are not). CPUID says
//!   whether the units exist, and on Linux the process must ask the kernel for the tile data
//!   state once (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`) before any thread uses
//!   it. Measured on the project's Xeon (a register-only loop of `TDPBF16PS`): about 3.1 TFLOP/s
//!   on one core, about 21-23x its AVX-512 FP32 peak (docs/benchmarks.md).
//! - [`avx512`]: `VDPBF16PS` (AVX512-BF16, without tiles: AMD Zen 4 and later). On the Zen 4
//!   EPYC it peaks at twice the f32 FMA rate (`examples/bf16_peak`: 191-211 against
//!   106-112 GFLOP/s on one core); on the Xeon, at half of it, where the tiles are used instead.
//! - [`emulated`]: the same arithmetic in scalar Rust, one tile operation at a time (about 100x
//!   slower than f32), so that the layouts the kernels pack (pair order, tap offsets, padding)
//!   are tested on every CPU, CI's included. The unit tests use it where the CPU has neither of
//!   the others.
//!
//! [`unit()`] picks one per process and caches the answer: `DECOMPDN_NO_BF16=1` turns them all off
//! (the fp32 fallback on any CPU); `DECOMPDN_EMULATE_AMX=1` selects the emulation (to check
//! bf16 numerics on any machine); `DECOMPDN_NO_AMX=1` leaves out the tile units (AVX512-BF16 or
//! fp32 then, to compare the two on a CPU that has both). Without any, callers keep their f32
//! path. `DECOMPDN_BF16_BROADCAST=operand|register` picks the form of [`avx512`]'s broadcasts
//! (else chosen by the CPU's family), to compare the two on one machine.
//!
//! Layout (one 32 x 32 block of `C`): on the tile units, four accumulator tiles (tmm0-3) fed
//! by two `A` tiles (tmm4-5, 16 rows of 32 bf16 each) and two `B` tiles (tmm6-7, 16 rows of the
//! "VNNI" pairs the instruction wants: row k/2 holds, for every column n, the bf16 pair
//! `B[k][n], B[k+1][n]`) per step of 32 along K. A `B` tile row (16 pairs, 64 bytes) is also
//! exactly one AVX-512 register, which is how [`avx512`] reads the same memory.

// The whole module is built for x86_64 only (`super`), so its parts need no cfg of their own.
mod amx;
mod avx512;
mod emulated;
mod matmul;

pub(crate) use avx512::rounded;
pub use matmul::{matmul, matmul_packed, pack, Packed};

/// The CPU's family (CPUID) where it is an AMD one: for the bf16 kernels' choices measured per
/// family (the broadcast form here, the streaming threshold of `bf16::direct`).
pub(crate) fn amd_family() -> Option<u32> {
    avx512::amd_family()
}

/// What runs the block products.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Unit {
    /// The CPU's AMX-BF16 tile units ([`amx`]).
    Amx,
    /// The CPU's AVX512-BF16 `VDPBF16PS` ([`avx512`]).
    Avx512Bf16,
    /// [`emulated`]: the same arithmetic in scalar code, for tests and numerics checks.
    Emulated,
}

impl Unit {
    /// Whether this is the CPU's own bf16 arithmetic (not the emulation).
    pub fn is_hardware(self) -> bool {
        self != Unit::Emulated
    }

    /// The unit's name in notices and benchmark output.
    pub fn describe(self) -> &'static str {
        match self {
            Unit::Amx => "AMX-BF16 tile units",
            Unit::Avx512Bf16 => "AVX512-BF16 (VDPBF16PS)",
            Unit::Emulated => "emulated tile units",
        }
    }
}

/// f32 to bf16, round to nearest even (NaN stays NaN).
#[inline(always)]
pub fn to_bf16(x: f32) -> u16 {
    (bf16_high(x) >> 16) as u16
}

/// bf16 to f32 (exact).
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// What runs the block products in this process, decided once: none where the environment
/// sets `DECOMPDN_NO_BF16`; the emulation where it sets `DECOMPDN_EMULATE_AMX`; the tile units
/// where the CPU has AMX-BF16 and the OS lets this process use them (unless `DECOMPDN_NO_AMX`);
/// else AVX512-BF16 where the CPU has it; else none (the unit tests: the emulation).
pub fn unit() -> Option<Unit> {
    static UNIT: std::sync::OnceLock<Option<Unit>> = std::sync::OnceLock::new();
    *UNIT.get_or_init(|| {
        let set = |name| std::env::var_os(name).is_some_and(|v| !v.is_empty() && v != "0");
        if set("DECOMPDN_NO_BF16") {
            None
        } else if set("DECOMPDN_EMULATE_AMX") {
            Some(Unit::Emulated)
        } else if !set("DECOMPDN_NO_AMX") && hardware() {
            Some(Unit::Amx)
        } else if avx512_bf16() {
            Some(Unit::Avx512Bf16)
        } else if cfg!(test) {
            Some(Unit::Emulated)
        } else {
            None
        }
    })
}

/// Whether the CPU has AVX512-BF16 (and AVX-512F, which its registers need).
fn avx512_bf16() -> bool {
    std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512bf16")
}

/// Whether the bf16 block products can run in this process ([`unit()`] is some).
pub fn available() -> bool {
    unit().is_some()
}

/// Whether the CPU has AMX-BF16 and the OS grants this process the tile data state.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn hardware() -> bool {
    use std::arch::x86_64::{__cpuid, __cpuid_count};
    let max_leaf = __cpuid(0).eax;
    if max_leaf < 7 {
        return false;
    }
    let edx = __cpuid_count(7, 0).edx;
    let (amx_bf16, amx_tile) = (edx & (1 << 22) != 0, edx & (1 << 24) != 0);
    if !(amx_bf16 && amx_tile) {
        return false;
    }
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: a syscall with plain integer arguments; it fails cleanly where unsupported.
    unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0 }
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn hardware() -> bool {
    false
}

pub(super) fn round_up(x: usize, m: usize) -> usize {
    x.div_ceil(m) * m
}

/// The unit that runs [`block_sum`], [`block`] and [`block16`] on this thread: the tile units
/// configured while the value lives (released when it is dropped), or AVX512-BF16 or the
/// emulation, which need no set-up.
pub struct Tiles {
    unit: Unit,
}

impl Tiles {
    /// # Safety
    /// [`unit()`] must be some; no other `Tiles` may be alive on this thread.
    pub(super) unsafe fn configure() -> Tiles {
        let unit = unit().expect("internal: block products set up without a bf16 unit");
        if unit == Unit::Amx {
            amx::configure();
        }
        Tiles { unit }
    }
}

impl Drop for Tiles {
    fn drop(&mut self) {
        if self.unit == Unit::Amx {
            // SAFETY: the tiles were configured by `configure` on this thread.
            unsafe { amx::release() }
        }
    }
}

/// One 32 x 32 block of `C` (row-major, leading dimension `ldc` floats) at `c`, from the packed
/// `A` rows at `a` (leading dimension `kp` bf16) and the packed `B` panel at `b` (rows of 64
/// bf16), over `kp` (a multiple of 32): `C = A B`, or `C += A B` with `accumulate`.
///
/// # Safety
/// A [`Tiles`] must be alive on this thread, and the pointers must cover 32 rows of `A`, the
/// `kp / 2` rows of the `B` panel and 32 rows of 32 floats of `C`.
pub(super) unsafe fn block(t: &Tiles, a: *const u16, b: *const u16, c: *mut f32, kp: usize, ldc: usize, accumulate: bool) {
    let step = |s: usize| (a.add(32 * s), b.add(16 * 64 * s));
    let init = accumulate.then_some((c as *const f32, ldc));
    block_sum(t, kp / 32, step, (kp * 2, 16 * kp), 128, (c, ldc), init, Store::PLAIN);
}

/// How [`block_sum`] stores a block's sums.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub(super) struct Store {
    /// `C = max(C, 0)`: on AVX512-BF16 in registers before the store, on the other units over
    /// the stored block (with `pairs`, before the rounding).
    pub relu: bool,
    /// Non-temporal stores, past the caches (AVX512-BF16 only, where `C`'s rows are 64-byte
    /// aligned; elsewhere plain stores): for outputs too large to stay in the cache until
    /// they are read, whose plain stores would first read every line in. A caller that
    /// streams must [`fence`] before another thread reads the output.
    pub streaming: bool,
    /// The sums rounded to bf16 (as [`bf16_high`]) and stored as VNNI pairs of rows: rows `2 j`
    /// and `2 j + 1` of the block as the 32 `u32` pairs at `C + j ldc` (`C` read as `*mut
    /// u32`, the even row in the low halves), the layout the next convolution's packed input
    /// has ([`super::bf16`]'s pair grid). Plain stores; `streaming` does not apply.
    pub pairs: bool,
}

impl Store {
    /// Plain stores of the sums.
    pub const PLAIN: Store = Store {
        relu: false,
        streaming: false,
        pairs: false,
    };
}

/// Orders this thread's streaming stores ([`Store::streaming`]) before its later stores, so that
/// a thread that synchronises with it afterwards sees them.
pub(super) fn fence() {
    // SAFETY: SFENCE has no preconditions (SSE, part of x86_64).
    unsafe { std::arch::x86_64::_mm_sfence() }
}

/// One 32 x 32 block of `C` (at `c`, row-major, leading dimension `ldc` floats): `C = C0 + sum
/// over s < steps of A_s B_s`, where `step(s) = (a_s, b_s)` and `C0` is zero, or the 32 x 32
/// floats at `init = Some((c0, ld0))` (`C` itself to accumulate, a broadcast bias...), stored
/// as `store` says ([`Store`]). `A_s` is
/// 32 rows of 32 bf16, rows `sa` bytes apart, its rows 16-31 at `a_s + a_half` (elements);
/// `B_s` is 16 rows of VNNI pairs (32 columns), rows `sb` bytes apart, its columns 16-31 at
/// `b_s + 32`. `step` only works out addresses: a unit may call it more than once for a step
/// (the AVX512-BF16 kernel asks for the next step's `B` to prefetch it).
///
/// # Safety
/// A [`Tiles`] must be alive on this thread, and every `A_s`, `B_s`, `C0` and `C` so described
/// must lie inside its buffer.
#[inline(always)]
pub(super) unsafe fn block_sum(
    t: &Tiles,
    steps: usize,
    step: impl Fn(usize) -> (*const u16, *const u16),
    a_layout: (usize, usize),
    sb: usize,
    out: (*mut f32, usize),
    init: Option<(*const f32, usize)>,
    store: Store,
) {
    match t.unit {
        Unit::Avx512Bf16 => avx512::block_sum(avx512::Broadcast::chosen(), 32, steps, step, a_layout, sb, out, init, store),
        Unit::Amx | Unit::Emulated if store.pairs => {
            // These units store f32 sums: into a block here, then paired.
            let mut c = [0f32; 32 * 32];
            stored_sums(t, steps, step, a_layout, sb, (c.as_mut_ptr(), 32), init, false);
            let (dst, ldp) = out;
            store_pairs(&c, (dst as *mut u32, ldp), store.relu);
        }
        Unit::Amx | Unit::Emulated => stored_sums(t, steps, step, a_layout, sb, out, init, store.relu),
    }
}

/// Block `c` (32 rows of 32 floats) stored as [`Store::pairs`] says at `dst`, rows `ldp` pairs
/// apart, the ReLU applied first with `relu`: with AVX-512 where the CPU has it (every CPU with
/// the tile units does), else one pair at a time.
///
/// # Safety
/// `dst` must hold 16 rows of 32 pairs, `ldp` apart.
unsafe fn store_pairs(c: &[f32; 1024], (dst, ldp): (*mut u32, usize), relu: bool) {
    if std::arch::is_x86_feature_detected!("avx512f") {
        avx512::store_pairs(c, (dst, ldp), relu)
    } else {
        pairs_one_by_one(c, (dst, ldp), relu)
    }
}

/// [`store_pairs`] one pair at a time.
///
/// # Safety
/// As [`store_pairs`].
unsafe fn pairs_one_by_one(c: &[f32; 1024], (dst, ldp): (*mut u32, usize), relu: bool) {
    let clip = |v: f32| if relu { v.max(0.0) } else { v };
    for j in 0..16 {
        for n in 0..32 {
            // Written, not assigned: `dst` may be memory not yet initialised.
            dst.add(j * ldp + n)
                .write(pair(clip(c[2 * j * 32 + n]), clip(c[(2 * j + 1) * 32 + n])));
        }
    }
}

/// [`block_sum`] on the units that store f32 sums as they are (the tile units, the emulation),
/// the ReLU applied over the stored block.
///
/// # Safety
/// As [`block_sum`].
#[inline(always)]
unsafe fn stored_sums(
    t: &Tiles,
    steps: usize,
    step: impl Fn(usize) -> (*const u16, *const u16),
    a_layout: (usize, usize),
    sb: usize,
    out: (*mut f32, usize),
    init: Option<(*const f32, usize)>,
    relu: bool,
) {
    match t.unit {
        Unit::Amx => amx::block_sum(steps, step, a_layout, sb, out, init),
        Unit::Emulated => emulated::block_sum(32, steps, &step, a_layout, sb, out, init),
        Unit::Avx512Bf16 => unreachable!("internal: AVX512-BF16 stores its own sums"),
    }
    if relu {
        let (c, ldc) = out;
        for r in 0..32 {
            for v in std::slice::from_raw_parts_mut(c.add(r * ldc), 32) {
                *v = v.max(0.0);
            }
        }
    }
}

/// [`block`] for a block of 16 rows (`C = A B` over 16 x 32): the last rows of an `A` whose
/// row count is a multiple of 16 but not of 32 (12 output channels pad to 16, not 32).
///
/// # Safety
/// As [`block`], with 16 rows of `A` and of `C`.
pub(super) unsafe fn block16(t: &Tiles, a: *const u16, b: *const u16, c: *mut f32, kp: usize, ldc: usize) {
    let step = |s: usize| (a.add(32 * s), b.add(16 * 64 * s));
    match t.unit {
        Unit::Amx => amx::block16(a, b, c, kp, ldc),
        Unit::Avx512Bf16 => avx512::block_sum(
            avx512::Broadcast::chosen(),
            16,
            kp / 32,
            step,
            (kp * 2, 0),
            128,
            (c, ldc),
            None,
            Store::PLAIN,
        ),
        Unit::Emulated => emulated::block_sum(16, kp / 32, &step, (kp * 2, 0), 128, (c, ldc), None),
    }
}

/// The bits of `x` rounded to bf16 (nearest even), in the upper half of a `u32` (lower half
/// zero); NaN stays a quiet NaN. Written without branches so that loops over it vectorise.
#[inline(always)]
pub(super) fn bf16_high(x: f32) -> u32 {
    let b = x.to_bits();
    let rounded = b.wrapping_add(0x7FFF + ((b >> 16) & 1)) & 0xFFFF_0000;
    let nan = (b & 0x7FFF_FFFF) > 0x7F80_0000;
    if nan {
        (b | 0x0040_0000) & 0xFFFF_0000
    } else {
        rounded
    }
}

/// A VNNI pair: `lo` and `hi` rounded to bf16, `lo` in the lower half (the element of the even
/// row of `K`).
#[inline(always)]
pub(super) fn pair(lo: f32, hi: f32) -> u32 {
    bf16_high(hi) | (bf16_high(lo) >> 16)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The two forms of [`store_pairs`] give the same bits, with and without the ReLU, on a
    /// block with NaNs, infinities, subnormals, ties to even and signed zeros.
    #[test]
    fn pair_forms_give_the_same_bits() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            eprintln!("no AVX-512F here: the AVX-512 pairs are not run");
            return;
        }
        let specials = [
            f32::NAN,
            f32::INFINITY,
            -f32::INFINITY,
            1e-40,
            -1e-40,
            f32::from_bits(0x3F80_8000),
            -0.0,
            0.0,
        ];
        let mut rng = crate::rng::Rng::new(4);
        let c: [f32; 1024] = std::array::from_fn(|i| if i % 5 == 0 { specials[i / 5 % 8] } else { rng.range(-3.0, 3.0) });
        for relu in [false, true] {
            let (mut one, mut wide) = (vec![0u32; 16 * 33], vec![0u32; 16 * 33]);
            // SAFETY: both hold 16 rows of 33 pairs; the CPU has AVX-512F (checked above).
            unsafe {
                pairs_one_by_one(&c, (one.as_mut_ptr(), 33), relu);
                avx512::store_pairs(&c, (wide.as_mut_ptr(), 33), relu);
            }
            assert_eq!(one, wide, "relu {relu}");
        }
    }

    /// Pair stores ([`Store::pairs`]) hold the plain stores' sums paired as [`pair`] pairs them,
    /// row `2 j` low and `2 j + 1` high, on each unit this CPU runs (the emulation always), with
    /// and without the ReLU, from an initial block with a NaN in it; nothing is written past
    /// the block's 32 pairs of each row.
    #[test]
    fn pair_stores_pair_the_plain_sums() {
        let (_, _, pa, pb) = emulated::tests::operands();
        // SAFETY: both offsets lie inside the buffers built by `operands`.
        let step = |s: usize| unsafe { (pa.as_ptr().add(s * 2000), pb.as_ptr().add(s * 1600)) };
        let mut c0: Vec<f32> = (0..32 * 32).map(|i| ((i * 37) % 11) as f32 * 0.37 - 2.0).collect();
        c0[5 * 32 + 7] = f32::NAN;
        let units = [Some(Unit::Emulated), unit().filter(|u| u.is_hardware())];
        for unit in units.into_iter().flatten() {
            for relu in [false, true] {
                // SAFETY: `configure` sets up the unit's state where it needs any (the tile
                // units; `unit()` chose them here); the operands cover two steps, and the blocks
                // below 32 rows of 32 floats and 16 rows of 40 pairs.
                let (plain, paired) = unsafe {
                    let t = if unit == Unit::Emulated {
                        Tiles { unit }
                    } else {
                        Tiles::configure()
                    };
                    let init = Some((c0.as_ptr(), 32));
                    let mut c = vec![0f32; 32 * 32];
                    block_sum(
                        &t,
                        2,
                        step,
                        (80, 1000),
                        192,
                        (c.as_mut_ptr(), 32),
                        init,
                        Store { relu, ..Store::PLAIN },
                    );
                    let mut p = vec![u32::MAX; 16 * 40];
                    let store = Store {
                        relu,
                        pairs: true,
                        ..Store::PLAIN
                    };
                    block_sum(&t, 2, step, (80, 1000), 192, (p.as_mut_ptr() as *mut f32, 40), init, store);
                    (c, p)
                };
                for j in 0..16 {
                    for n in 0..40 {
                        let want = if n < 32 {
                            pair(plain[2 * j * 32 + n], plain[(2 * j + 1) * 32 + n])
                        } else {
                            u32::MAX
                        };
                        assert_eq!(paired[j * 40 + n], want, "{unit:?} relu {relu}: pair row {j}, column {n}");
                    }
                }
                // Row 5, the NaN's, is the high half of pair row 2: a quiet NaN, or 0 after the ReLU.
                let high = (paired[2 * 40 + 7] >> 16) as u16;
                assert!(
                    if relu { high == 0 } else { from_bf16(high).is_nan() },
                    "{unit:?} relu {relu}: {high:#x}"
                );
            }
        }
    }

    #[test]
    fn bf16_rounding_is_to_nearest_even() {
        assert_eq!(to_bf16(1.0), 0x3F80);
        assert_eq!(from_bf16(to_bf16(-2.5)), -2.5);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to even (1.0).
        assert_eq!(to_bf16(1.0 + 2f32.powi(-8)), 0x3F80);
        // 1 + 3 * 2^-8 is halfway between 1 + 2^-7 and 1 + 2^-6: ties to even (1 + 2^-6).
        assert_eq!(from_bf16(to_bf16(1.0 + 3.0 * 2f32.powi(-8))), 1.0 + 2f32.powi(-6));
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
    }

    /// A VNNI pair holds the even row's element in its low half.
    #[test]
    fn pairs_put_the_even_row_low() {
        let p = pair(1.0, -2.0);
        assert_eq!((p & 0xFFFF) as u16, to_bf16(1.0));
        assert_eq!((p >> 16) as u16, to_bf16(-2.0));
    }
}
