//! The AMX tile instructions, in `asm!`: configuring the tiles and the two block products that
//! [`super::block_sum`] and [`super::block16`] run on the hardware. [`super::emulated`] is the
//! same arithmetic in scalar code.

/// The tile configuration: palette 1; tiles 0-7 all 16 rows of 64 bytes.
fn tile_config() -> [u8; 64] {
    let mut cfg = [0u8; 64];
    cfg[0] = 1;
    for t in 0..8 {
        cfg[16 + 2 * t] = 64;
        cfg[48 + t] = 16;
    }
    cfg
}

/// Loads the tile configuration on this thread.
///
/// # Safety
/// The CPU must have AMX-BF16 and the OS must have granted the tile data state ([`super::unit`]).
pub(super) unsafe fn configure() {
    let cfg = tile_config();
    std::arch::asm!("ldtilecfg [{0}]", in(reg) cfg.as_ptr(), options(nostack, readonly));
}

/// Releases the tiles (`TILERELEASE`).
///
/// # Safety
/// The tiles must have been configured on this thread.
pub(super) unsafe fn release() {
    std::arch::asm!("tilerelease", options(nostack))
}

/// One 32 x 32 block of `C` (at `c`, row-major, leading dimension `ldc` floats): `C = C0 + sum
/// over s < steps of A_s B_s`, where `step(s) = (a_s, b_s)` and `C0` is zero, or the 32 x 32
/// floats at `init = Some((c0, ld0))` (`C` itself to accumulate, a broadcast bias...). `A_s` is
/// 32 rows of 32 bf16, rows `sa` bytes apart, its rows 16-31 at `a_s + a_half` (elements);
/// `B_s` is 16 rows of VNNI pairs (32 columns), rows `sb` bytes apart, its columns 16-31 at
/// `b_s + 32`. The sum runs in four accumulator tiles (tmm0-3) fed by two `A` tiles (tmm4-5)
/// and two `B` tiles (tmm6-7).
///
/// # Safety
/// The tiles must be configured on this thread ([`configure`]), and every `A_s`, `B_s`, `C0`
/// and `C` so described must lie inside its buffer.
#[inline(always)]
pub(super) unsafe fn block_sum(
    steps: usize,
    step: impl Fn(usize) -> (*const u16, *const u16),
    (sa, a_half): (usize, usize),
    sb: usize,
    (c, ldc): (*mut f32, usize),
    init: Option<(*const f32, usize)>,
) {
    use std::arch::asm;
    let sc = ldc * 4; // bytes
    let (c00, c01, c10, c11) = (c, c.add(16), c.add(16 * ldc), c.add(16 * ldc + 16));
    if let Some((c0, ld0)) = init {
        asm!(
            "tileloadd tmm0, [{c00} + {sc}*1]",
            "tileloadd tmm1, [{c01} + {sc}*1]",
            "tileloadd tmm2, [{c10} + {sc}*1]",
            "tileloadd tmm3, [{c11} + {sc}*1]",
            c00 = in(reg) c0, c01 = in(reg) c0.add(16), c10 = in(reg) c0.add(16 * ld0), c11 = in(reg) c0.add(16 * ld0 + 16),
            sc = in(reg) ld0 * 4,
            options(nostack, readonly),
        );
    } else {
        asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3");
    }
    for s in 0..steps {
        let (a0, b0) = step(s);
        asm!(
            "tileloadd tmm4, [{a0} + {sa}*1]",
            "tileloadd tmm5, [{a1} + {sa}*1]",
            "tileloadd tmm6, [{b0} + {sb}*1]",
            "tileloadd tmm7, [{b1} + {sb}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            a0 = in(reg) a0,
            a1 = in(reg) a0.add(a_half),
            b0 = in(reg) b0,
            b1 = in(reg) b0.add(32), // 16 columns further: 16 pairs
            sa = in(reg) sa,
            sb = in(reg) sb,
            options(nostack, readonly),
        );
    }
    asm!(
        "tilestored [{c00} + {sc}*1], tmm0",
        "tilestored [{c01} + {sc}*1], tmm1",
        "tilestored [{c10} + {sc}*1], tmm2",
        "tilestored [{c11} + {sc}*1], tmm3",
        c00 = in(reg) c00,
        c01 = in(reg) c01,
        c10 = in(reg) c10,
        c11 = in(reg) c11,
        sc = in(reg) sc,
        options(nostack),
    );
}

/// [`super::block16`] on the units: `C = A B` over 16 rows of 32 columns, `A` in rows of `kp`
/// bf16, `B` a packed panel of rows of 64 bf16.
///
/// # Safety
/// As [`super::block16`], with the tiles configured on this thread ([`configure`]).
pub(super) unsafe fn block16(a: *const u16, b: *const u16, c: *mut f32, kp: usize, ldc: usize) {
    use std::arch::asm;
    let (sa, sb, sc) = (kp * 2, 128usize, ldc * 4);
    asm!("tilezero tmm0", "tilezero tmm1");
    let mut k = 0;
    while k < kp {
        let a0 = a.add(k);
        let b0 = b.add((k / 2) * 64);
        let b1 = b0.add(32);
        asm!(
            "tileloadd tmm4, [{a0} + {sa}*1]",
            "tileloadd tmm6, [{b0} + {sb}*1]",
            "tileloadd tmm7, [{b1} + {sb}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            a0 = in(reg) a0,
            b0 = in(reg) b0,
            b1 = in(reg) b1,
            sa = in(reg) sa,
            sb = in(reg) sb,
            options(nostack, readonly),
        );
        k += 32;
    }
    asm!(
        "tilestored [{c00} + {sc}*1], tmm0",
        "tilestored [{c01} + {sc}*1], tmm1",
        c00 = in(reg) c,
        c01 = in(reg) c.add(16),
        sc = in(reg) sc,
        options(nostack),
    );
}
