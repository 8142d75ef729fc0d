//! AMX kernel (AMX-TILE, AMX-BF16): `dst (m×n) = a (m×k) · bᵀ` in bf16 tiles with f32
//! accumulation (`tdpbf16ps`), written as inline assembly because Rust has no stable AMX
//! intrinsics.
//!
//! Blocks of 32 rows × 32 columns: four 16×16 f32 accumulator tiles (tmm0–3), two tiles of `a` (16
//! rows × 32 bf16, tmm4–5) and two of `b` (16 k-pairs × 16 columns, tmm6–7) per step of 32 along k.
//! `b` comes packed by [`crate::net::gemm::PackedBf16`] (panels of 32 columns, k-pairs padded to a
//! multiple of 16), so a `b` tile is 16 rows of a panel at a 128-byte stride. `a`'s 32 rows are
//! converted to bf16 first ([`super::avx512bf16::to_bf16_pairs`]), zero-padded to 32 rows and to
//! the packed k. Linux hands a process the AMX state only on request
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

/// The tile configuration of [`block`] (eight tiles of 16 rows × 64 bytes), loaded on this thread
/// until [`release`]. Loading it per block cost more than a block's products at small k.
///
/// # Safety
/// [`available`] must be true.
pub(crate) unsafe fn configure_blocks() {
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
    // SAFETY: AMX was granted (caller); the configuration is a valid palette 1.
    unsafe {
        asm!("ldtilecfg [{}]", in(reg) &cfg as *const TileConfig, options(nostack, readonly));
    }
}

/// Give the tile state back (after [`configure_blocks`]).
///
/// # Safety
/// [`available`] must be true.
pub(crate) unsafe fn release() {
    // SAFETY: AMX was granted (caller).
    unsafe { asm!("tilerelease", options(nostack, nomem)) };
}

/// `out (32×32 f32, row stride `out_stride` floats) = a_block · panelᵀ` for one block:
/// `a_block` holds 32 rows of `2·kp` bf16 (row stride `2·kp` bf16), `panel` one packed panel of
/// `kp` pairs × 32 columns.
///
/// # Safety
/// [`available`] must be true and [`configure_blocks`] in force on this thread.
/// `kp % PAIRS == 0`, `a_block.len() >= 32·kp` (pairs), `panel.len() >= kp·32`, and `out` valid
/// for 32 rows of 32 floats at `out_stride`.
pub(crate) unsafe fn block(
    out: *mut f32,
    out_stride: usize,
    a_block: &[u32],
    panel: &[u32],
    kp: usize,
) {
    assert!(kp.is_multiple_of(PAIRS) && a_block.len() >= BLOCK * kp && panel.len() >= kp * BLOCK);
    let a_stride = kp * 4; // bytes per row of a
    let b_stride = BLOCK * 4; // bytes per k-pair row of a panel
    let a = a_block.as_ptr();
    let b = panel.as_ptr();
    // SAFETY: the tile loads read 16 rows of 64 bytes at the given strides: rows 0..32 of `a`
    // from pair kb·16 (inside each row of kp pairs), and panel rows kb·16..kb·16+16 (inside kp);
    // the stores write 32 rows of 128 bytes into `out` (caller). AMX is configured (caller).
    unsafe {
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
        let o = out;
        asm!(
            "tilestored [{c0} + {s}*1], tmm0",
            "tilestored [{c1} + {s}*1], tmm1",
            "tilestored [{c2} + {s}*1], tmm2",
            "tilestored [{c3} + {s}*1], tmm3",
            c0 = in(reg) o,
            c1 = in(reg) o.add(16),
            c2 = in(reg) o.add(16 * out_stride),
            c3 = in(reg) o.add(16 * out_stride + 16),
            s = in(reg) out_stride * 4,
            options(nostack)
        );
    }
}

/// Neighbours of the projection kernel (one tile depth of bf16).
pub(crate) const PROJECTION_NEIGHBORS: usize = 32;
/// Input channels per projection tile.
pub(crate) const PROJECTION_CHANNELS: usize = 16;

#[repr(C, align(64))]
struct TileRows([u16; 16 * 32]);

/// Channel blocks of a point whose `b` tiles are built before any is loaded (the tile loads
/// then read stores that have long retired), up to 256 input channels at a time.
const BLOCKS_AHEAD: usize = 16;

/// One 16 × 16 block of the projection: `b` tile from `$b`, accumulator `$c`, stored (f32, rows
/// of 64 bytes) to `$z`.
macro_rules! projection_block {
    ($bt:literal, $ct:literal, $b:expr, $z:expr) => {
        asm!(
            concat!("tileloadd ", $bt, ", [{b} + {s}*1]"),
            concat!("tilezero ", $ct),
            concat!("tdpbf16ps ", $ct, ", tmm1, ", $bt),
            concat!("tilestored [{z} + {s}*1], ", $ct),
            b = in(reg) $b,
            z = in(reg) $z,
            s = in(reg) 64usize,
            options(nostack)
        )
    };
}

/// The FKAConv neighbourhood projection on tiles. For every point `i` and block `cb` of 16
/// input channels, `z[i][cb][j][c] = Σ_k Wk[i,k,j] · X[nbr[i,k], 16·cb + c]` with both factors in
/// bf16 and f32 sums, written rounded to bf16 pairs (`z_pairs`, `8·c_in` pairs per point): the
/// layout of `fkaconv`'s `Z[i][c][j]` with (channel, kernel element) transposed inside each block
/// of 16 channels (the kernel is packed to match), ready for the kernel product.
///
/// Per point, `Wkᵀ` (16 kernel elements × 32 neighbours) is one `a` tile, built once by two
/// gathers per row; per channel block, the 32 neighbours' 16 channels, interleaved by neighbour
/// pairs, are the `b` tile; one `tdpbf16ps` gives the 16 × 16 block of `z`.
///
/// # Safety
/// [`available`] must be true. `c_in % 16 == 0`, `k == 32`, `x_pairs` holds `c_in / 2` bf16
/// pairs per point for every index in `nbrs` (as [`super::avx512bf16::to_bf16_pairs`] writes
/// them), `wk.len() >= points·k·16`, `z_pairs.len() == points·c_in·8` (asserted).
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
pub(crate) unsafe fn project(
    z_pairs: &mut [u32],
    x_pairs: &[u32],
    c_in: usize,
    nbrs: &[u32],
    wk: &[f32],
    k: usize,
) {
    use std::arch::x86_64::*;
    const J: usize = 16;
    assert!(k == PROJECTION_NEIGHBORS && c_in.is_multiple_of(PROJECTION_CHANNELS));
    let width = c_in * J / 2;
    let points = z_pairs.len() / width;
    assert!(
        z_pairs.len() == points * width && nbrs.len() >= points * k && wk.len() >= points * k * J
    );
    assert!(
        nbrs[..points * k]
            .iter()
            .all(|&i| (i as usize + 1) * c_in <= 2 * x_pairs.len())
    );
    // Pairs are stored low half first: as u16, the bf16 values in order.
    let x16 = x_pairs.as_ptr().cast::<u16>();
    // The configuration of `block`, eight tiles of 16 rows × 64 bytes. tmm1: Wkᵀ (16 × 32
    // bf16); three sets of (16 neighbour pairs × 16 channels, 16 × 16 f32 accumulator) in
    // rotation, so that consecutive blocks overlap: (tmm2, tmm3), (tmm4, tmm5), (tmm6, tmm7).
    // SAFETY: AMX was granted (caller).
    unsafe { configure_blocks() };
    let mut a = TileRows([0; 16 * 32]);
    let mut b: [TileRows; BLOCKS_AHEAD] = std::array::from_fn(|_| TileRows([0; 16 * 32]));
    // One f32 block, 16 × 16, before rounding.
    let mut c = TileRows([0; 16 * 32]);
    // SAFETY: every load reads inside the slices (sizes and neighbour indices asserted above);
    // the tile loads read 16 rows of 64 bytes of `a` and `b`, the stores write 16 rows of 64
    // bytes inside point i's row of `z`. AMX was granted (caller).
    unsafe {
        let stride16 = _mm512_setr_epi32(
            0, 16, 32, 48, 64, 80, 96, 112, 128, 144, 160, 176, 192, 208, 224, 240,
        );
        let interleave = super::avx512bf16::pair_interleave();
        for p in 0..points {
            let w = wk.as_ptr().add(p * k * J);
            for j in 0..J {
                let lo = _mm512_i32gather_ps::<4>(stride16, w.add(j));
                let hi = _mm512_i32gather_ps::<4>(stride16, w.add(16 * J + j));
                let row: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
                _mm512_store_si512(a.0.as_mut_ptr().add(j * 32).cast(), row);
            }
            asm!(
                "tileloadd tmm1, [{a} + {s}*1]",
                a = in(reg) a.0.as_ptr(),
                s = in(reg) 64usize,
                options(nostack, readonly)
            );
            let nrow = nbrs.as_ptr().add(p * k);
            let zrow = z_pairs.as_mut_ptr().add(p * width);
            let blocks = c_in / PROJECTION_CHANNELS;
            for first in (0..blocks).step_by(BLOCKS_AHEAD) {
                let ahead = BLOCKS_AHEAD.min(blocks - first);
                for (i, bt) in b.iter_mut().take(ahead).enumerate() {
                    let x0 = x16.add((first + i) * PROJECTION_CHANNELS);
                    for q in 0..k / 2 {
                        let r0 = _mm256_loadu_si256(
                            x0.add(*nrow.add(2 * q) as usize * c_in).cast::<__m256i>(),
                        );
                        let r1 = _mm256_loadu_si256(
                            x0.add(*nrow.add(2 * q + 1) as usize * c_in)
                                .cast::<__m256i>(),
                        );
                        let v = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(r0), r1);
                        let v = _mm512_permutexvar_epi16(interleave, v);
                        _mm512_store_si512(bt.0.as_mut_ptr().add(q * 32).cast(), v);
                    }
                }
                for (i, bt) in b.iter().take(ahead).enumerate() {
                    let cb = c.0.as_mut_ptr().cast::<f32>();
                    match i % 3 {
                        0 => projection_block!("tmm2", "tmm3", bt.0.as_ptr(), cb),
                        1 => projection_block!("tmm4", "tmm5", bt.0.as_ptr(), cb),
                        _ => projection_block!("tmm6", "tmm7", bt.0.as_ptr(), cb),
                    }
                    let zb = zrow.add((first + i) * PROJECTION_CHANNELS * J / 2);
                    for j in 0..J {
                        let v = _mm512_load_ps(c.0.as_ptr().cast::<f32>().add(j * 16));
                        let h: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(v));
                        _mm256_storeu_si256(zb.add(j * 8).cast(), h);
                    }
                }
            }
        }
        release();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::gemm::bf16_pairs;
    use crate::net::kernels::bf16::round_bf16;
    use rand::{Rng, SeedableRng};

    /// The tile projection against its rounding model: factors rounded to bf16, products summed
    /// in f32 (any order: the tolerance is a few f32 ulps of Σ|terms|), the sum rounded to bf16.
    #[test]
    fn tile_projection_matches_the_rounding_model() {
        if !available() || !std::arch::is_x86_feature_detected!("avx512bw") {
            crate::absent::absent(
                "amx",
                "this CPU has no AMX (or no AVX-512BW): the tile projection not exercised",
            );
            return;
        }
        let (k, j) = (PROJECTION_NEIGHBORS, 16);
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        for (n, c_in, points) in [(40usize, 16usize, 3usize), (300, 64, 37), (100, 256, 5)] {
            let x: Vec<f32> = (0..n * c_in).map(|_| rng.random_range(-2.0..2.0)).collect();
            let nbrs: Vec<u32> = (0..points * k)
                .map(|_| rng.random_range(0..n as u32))
                .collect();
            let wk: Vec<f32> = (0..points * k * j)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let x_pairs = bf16_pairs(&x);
            let mut z = vec![u32::MAX; points * c_in * j / 2];
            // SAFETY: AMX and AVX-512BW checked above; the sizes follow the contract.
            unsafe { project(&mut z, &x_pairs, c_in, &nbrs, &wk, k) };
            let got = |i: usize| -> f32 {
                let pair = z[i / 2];
                let bits = if i.is_multiple_of(2) {
                    pair & 0xffff
                } else {
                    pair >> 16
                };
                f32::from_bits(bits << 16)
            };
            for p in 0..points {
                for c in 0..c_in {
                    for jj in 0..j {
                        let (mut sum, mut mag) = (0.0f64, 0.0f64);
                        for kk in 0..k {
                            let xv = round_bf16(x[nbrs[p * k + kk] as usize * c_in + c]) as f64;
                            let wv = round_bf16(wk[(p * k + kk) * j + jj]) as f64;
                            sum += xv * wv;
                            mag += (xv * wv).abs();
                        }
                        let at = p * c_in * j + (c / 16) * 256 + jj * 16 + c % 16;
                        let v = got(at) as f64;
                        // bf16 rounding of the result (2⁻⁹ relative) plus the f32 sums' error.
                        let tol = sum.abs() / 256.0 + mag * 1e-6;
                        assert!(
                            (v - sum).abs() <= tol,
                            "n {n} c_in {c_in}: point {p} channel {c} element {jj}: {v} vs {sum}"
                        );
                    }
                }
            }
        }
    }
}
