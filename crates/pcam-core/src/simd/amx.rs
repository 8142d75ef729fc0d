//! AMX kernel (AMX-TILE, AMX-BF16): `dst (m×n) = a (m×k) · bᵀ` in bf16 tiles with f32
//! accumulation (`tdpbf16ps`), written as inline assembly because Rust has no stable AMX
//! intrinsics.
//!
//! Blocks of 32 rows × 32 columns: four 16×16 f32 accumulator tiles (tmm0–3), two tiles of `a`
//! (16 rows × 32 bf16, tmm4–5) and two of `b` (16 k-pairs × 16 columns, tmm6–7) per step of 32
//! along k. `b` comes packed by [`crate::gemm::PackedBf16`] (panels of 32 columns, k-pairs padded
//! to a multiple of 16), so a `b` tile is 16 rows of a panel at a 128-byte stride. `a`'s 32 rows
//! are converted to bf16 first ([`super::avx512bf16::to_bf16_pairs`]), zero-padded to 32 rows and
//! to the packed k. Linux hands a process the AMX state only on request
//! (`arch_prctl(ARCH_REQ_XCOMP_PERM, XTILEDATA)`): [`available`] asks once.

use std::arch::asm;
use std::sync::OnceLock;

/// Rows (and columns) of one block.
pub(crate) const BLOCK: usize = 32;
/// k-pairs per tile step.
pub(crate) const PAIRS: usize = 16;

/// Whether the CPU has AMX-TILE and AMX-BF16 (CPUID leaf 7) and the kernel granted the tile
/// state to this process.
pub(crate) fn available() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        if std::env::var_os("PCAM_NO_AMX").is_some() {
            return false;
        }
        let leaf7 = std::arch::x86_64::__cpuid_count(7, 0);
        let (amx_bf16, amx_tile) = (leaf7.edx >> 22 & 1 == 1, leaf7.edx >> 24 & 1 == 1);
        amx_bf16
            && amx_tile
            && std::arch::is_x86_feature_detected!("avx512bf16")
            && request_tile_state()
    })
}

#[cfg(target_os = "linux")]
fn request_tile_state() -> bool {
    const SYS_ARCH_PRCTL: i64 = 158;
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    let ret: i64;
    // SAFETY: arch_prctl(ARCH_REQ_XCOMP_PERM) only changes which XSAVE features this process
    // may use; the syscall clobbers rcx and r11 and nothing else.
    unsafe {
        asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack)
        );
    }
    ret == 0
}

#[cfg(not(target_os = "linux"))]
fn request_tile_state() -> bool {
    false
}

/// The 64-byte tile configuration (palette 1).
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

/// `out (32×32 f32, row stride 32) = a_block · panelᵀ` for one block: `a_block` holds 32 rows of
/// `2·kp` bf16 (row stride `2·kp` bf16), `panel` one packed panel of `kp` pairs × 32 columns.
///
/// # Safety
/// [`available`] must be true. `kp % PAIRS == 0`, `a_block.len() >= 32·kp` (pairs),
/// `panel.len() >= kp·32`.
pub(crate) unsafe fn block(
    out: &mut [f32; BLOCK * BLOCK],
    a_block: &[u32],
    panel: &[u32],
    kp: usize,
) {
    assert!(kp.is_multiple_of(PAIRS) && a_block.len() >= BLOCK * kp && panel.len() >= kp * BLOCK);
    let mut cfg = TileConfig {
        palette: 1,
        start_row: 0,
        reserved: [0; 14],
        colsb: [0; 16],
        rows: [0; 16],
    };
    for t in 0..8 {
        cfg.colsb[t] = 64;
        cfg.rows[t] = 16;
    }
    let a_stride = kp * 4; // bytes per row of a
    let b_stride = BLOCK * 4; // bytes per k-pair row of a panel
    let a = a_block.as_ptr();
    let b = panel.as_ptr();
    // SAFETY: the tile loads read 16 rows of 64 bytes at the given strides: rows 0..32 of `a`
    // from pair kb·16 (inside each row of kp pairs), and panel rows kb·16..kb·16+16 (inside kp);
    // the stores write 32 rows of 128 bytes into `out`. AMX was granted (caller).
    unsafe {
        asm!("ldtilecfg [{}]", in(reg) &cfg as *const TileConfig, options(nostack, readonly));
        asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            options(nostack, nomem)
        );
        for kb in 0..kp / PAIRS {
            let a0 = a.add(kb * PAIRS);
            let a1 = a.add(16 * kp + kb * PAIRS);
            let b0 = b.add(kb * PAIRS * BLOCK);
            let b1 = b.add(kb * PAIRS * BLOCK + 16);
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
                a1 = in(reg) a1,
                b0 = in(reg) b0,
                b1 = in(reg) b1,
                sa = in(reg) a_stride,
                sb = in(reg) b_stride,
                options(nostack, readonly)
            );
        }
        let o = out.as_mut_ptr();
        asm!(
            "tilestored [{c0} + {s}*1], tmm0",
            "tilestored [{c1} + {s}*1], tmm1",
            "tilestored [{c2} + {s}*1], tmm2",
            "tilestored [{c3} + {s}*1], tmm3",
            "tilerelease",
            c0 = in(reg) o,
            c1 = in(reg) o.add(16),
            c2 = in(reg) o.add(16 * BLOCK),
            c3 = in(reg) o.add(16 * BLOCK + 16),
            s = in(reg) BLOCK * 4,
            options(nostack)
        );
    }
}
