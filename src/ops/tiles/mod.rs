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
//! [`unit`] picks one per process and caches the answer: `DECOMPDN_NO_BF16=1` turns them all off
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

/// Whether the bf16 block products can run in this process ([`unit`] is some).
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
    /// [`unit`] must be some; no other `Tiles` may be alive on this thread.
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
    /// the stored block.
    pub relu: bool,
    /// Non-temporal stores, past the caches (AVX512-BF16 only, where `C`'s rows are 64-byte
    /// aligned; elsewhere plain stores): for outputs too large to stay in the cache until
    /// they are read, whose plain stores would first read every line in. A caller that
    /// streams must [`fence`] before another thread reads the output.
    pub streaming: bool,
}

impl Store {
    /// Plain stores of the sums.
    pub const PLAIN: Store = Store {
        relu: false,
        streaming: false,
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
/// `b_s + 32`.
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
        Unit::Amx => amx::block_sum(steps, step, a_layout, sb, out, init),
        Unit::Avx512Bf16 => return avx512::block_sum(avx512::Broadcast::chosen(), 32, steps, step, a_layout, sb, out, init, store),
        Unit::Emulated => emulated::block_sum(32, steps, &step, a_layout, sb, out, init),
    }
    if store.relu {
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
