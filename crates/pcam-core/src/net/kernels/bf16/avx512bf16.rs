//! AVX512-BF16 kernel: `dst (m×n) = a (m×k) · bᵀ` with both factors rounded to bfloat16 and
//! f32 accumulation (`vdpbf16ps`: each f32 lane adds the products of one pair of bf16 values).
//!
//! `b` is packed once by [`crate::net::gemm::PackedBf16`] into panels of 32 columns: for every pair
//! of the k dimension, the 32 columns' `(b[j][2p], b[j][2p+1])` as one u32 each (low half first),
//! so one panel step is two 64-byte loads. `a`'s rows are converted to bf16 per block of [`ROWS`]
//! rows (round to nearest even, as the packing does); each row's pair `p` is then broadcast as one
//! u32.

use std::arch::x86_64::*;

use super::{PANEL, bf16_bits};

/// Rows of the micro-kernel: 8 rows × 32 columns hold 16 accumulators.
pub(crate) const ROWS: usize = 8;

/// Converts `src` (f32) to bf16 pairs in `dst`, `dst.len() == src.len().div_ceil(2)`, the odd
/// tail padded with zero.
///
/// # Safety
/// The CPU must support AVX-512F and AVX512-BF16.
#[target_feature(enable = "avx512f,avx512bf16")]
pub(crate) unsafe fn to_bf16_pairs(dst: &mut [u32], src: &[f32]) {
    debug_assert_eq!(dst.len(), src.len().div_ceil(2));
    let full = src.len() / 32;
    for c in 0..full {
        // SAFETY: 32 floats from c·32 are inside `src`; 16 u32 from c·16 inside `dst`.
        unsafe {
            let lo = _mm512_loadu_ps(src.as_ptr().add(c * 32));
            let hi = _mm512_loadu_ps(src.as_ptr().add(c * 32 + 16));
            let packed: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
            _mm512_storeu_si512(dst.as_mut_ptr().add(c * 16).cast(), packed);
        }
    }
    for (p, d) in dst.iter_mut().enumerate().skip(full * 16) {
        let a = src[2 * p];
        let b = src.get(2 * p + 1).copied().unwrap_or(0.0);
        *d = bf16_bits(a) as u32 | ((bf16_bits(b) as u32) << 16);
    }
}

/// `dst (rows×n) = a · bᵀ` for up to [`ROWS`] rows of `a` in bf16 pairs (`a_pairs`, row stride
/// `kp` pairs), against the packed panels of `b`.
///
/// # Safety
/// The CPU must support AVX-512F and AVX512-BF16. `a_pairs.len() >= rows·kp`,
/// `panels.len() == n.div_ceil(PANEL)·kp·PANEL`, `dst.len() >= rows·n`, `rows <= ROWS`.
#[target_feature(enable = "avx512f,avx512bf16")]
pub(crate) unsafe fn gemm_rows(
    dst: &mut [f32],
    a_pairs: &[u32],
    panels: &[u32],
    rows: usize,
    n: usize,
    kp: usize,
) {
    assert!(rows <= ROWS && a_pairs.len() >= rows * kp && dst.len() >= rows * n);
    assert_eq!(panels.len(), n.div_ceil(PANEL) * kp * PANEL);
    // SAFETY: the bounds were checked above; the CPU features are the caller's promise.
    unsafe {
        match rows {
            8 => block::<8>(dst, a_pairs, panels, n, kp),
            7 => block::<7>(dst, a_pairs, panels, n, kp),
            6 => block::<6>(dst, a_pairs, panels, n, kp),
            5 => block::<5>(dst, a_pairs, panels, n, kp),
            4 => block::<4>(dst, a_pairs, panels, n, kp),
            3 => block::<3>(dst, a_pairs, panels, n, kp),
            2 => block::<2>(dst, a_pairs, panels, n, kp),
            1 => block::<1>(dst, a_pairs, panels, n, kp),
            _ => {}
        }
    }
}

/// # Safety
/// As [`gemm_rows`] with `rows == R`.
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn block<const R: usize>(
    dst: &mut [f32],
    a_pairs: &[u32],
    panels: &[u32],
    n: usize,
    kp: usize,
) {
    for (panel, b) in panels.chunks_exact(kp * PANEL).enumerate() {
        let j0 = panel * PANEL;
        let mut acc = [[_mm512_setzero_ps(); 2]; R];
        let a = a_pairs.as_ptr();
        let bp = b.as_ptr();
        for p in 0..kp {
            // SAFETY: the panel holds kp·32 u32; each of the R rows of `a_pairs` holds kp.
            unsafe {
                let b0: __m512bh =
                    std::mem::transmute(_mm512_loadu_si512(bp.add(p * PANEL).cast()));
                let b1: __m512bh =
                    std::mem::transmute(_mm512_loadu_si512(bp.add(p * PANEL + 16).cast()));
                for (r, acc) in acc.iter_mut().enumerate() {
                    let v: __m512bh =
                        std::mem::transmute(_mm512_set1_epi32(*a.add(r * kp + p) as i32));
                    acc[0] = _mm512_dpbf16_ps(acc[0], v, b0);
                    acc[1] = _mm512_dpbf16_ps(acc[1], v, b1);
                }
            }
        }
        let valid = (n - j0).min(PANEL);
        for (r, acc) in acc.iter().enumerate() {
            for (half, v) in acc.iter().enumerate() {
                let cols = valid.saturating_sub(half * 16).min(16);
                if cols == 0 {
                    continue;
                }
                let m: __mmask16 = if cols == 16 {
                    0xffff
                } else {
                    ((1u32 << cols) - 1) as __mmask16
                };
                // SAFETY: the masked lanes are columns j0 + half·16 + l < n of row r < R.
                unsafe {
                    _mm512_mask_storeu_ps(dst.as_mut_ptr().add(r * n + j0 + half * 16), m, *v)
                };
            }
        }
    }
}

/// The `_mm512_permutexvar_epi16` index that turns two rows of 16 bf16 (`[a₀…a₁₅ | b₀…b₁₅]`)
/// into 16 pairs `(aᵢ, bᵢ)`, low half first.
#[target_feature(enable = "avx512f")]
pub(crate) fn pair_interleave() -> __m512i {
    _mm512_set_epi16(
        31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20, 4,
        19, 3, 18, 2, 17, 1, 16, 0,
    )
}

/// The panels of [`crate::net::gemm::PackedBf16`] for `b = btᵀ`, straight from `bt` (k×n
/// row-major): pair `p` of column `j` is `(bt[2p][j], bt[2p+1][j])`, so each step interleaves 16
/// columns of two rows of `bt`. `panels` must be zeroed beforehand (the padding stays zero).
///
/// # Safety
/// The CPU must support AVX-512F/BW and AVX512-BF16. `bt.len() == k·n`,
/// `panels.len() == n.div_ceil(PANEL)·kp·PANEL`, `kp >= k.div_ceil(2)` (asserted).
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
pub(crate) unsafe fn pack_transposed(
    panels: &mut [u32],
    bt: &[f32],
    n: usize,
    k: usize,
    kp: usize,
) {
    assert!(bt.len() == k * n && kp >= k.div_ceil(2));
    assert_eq!(panels.len(), n.div_ceil(PANEL) * kp * PANEL);
    let interleave = pair_interleave();
    let full = n - n % 16;
    for p in 0..k.div_ceil(2) {
        let lo_row = &bt[2 * p * n..(2 * p + 1) * n];
        let hi_row = bt.get((2 * p + 1) * n..(2 * p + 2) * n);
        for j0 in (0..full).step_by(16) {
            // SAFETY: 16 floats from j0 < full lie inside each row; the 16 u32 written lie inside
            // panel j0 / 32's row p (j0 % 32 is 0 or 16).
            unsafe {
                let lo = _mm512_loadu_ps(lo_row.as_ptr().add(j0));
                let hi = match hi_row {
                    Some(r) => _mm512_loadu_ps(r.as_ptr().add(j0)),
                    None => _mm512_setzero_ps(),
                };
                let bf: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
                let pairs = _mm512_permutexvar_epi16(interleave, bf);
                let at = ((j0 / PANEL) * kp + p) * PANEL + j0 % PANEL;
                _mm512_storeu_si512(panels.as_mut_ptr().add(at).cast(), pairs);
            }
        }
        for j in full..n {
            let lo = bf16_bits(lo_row[j]) as u32;
            let hi = hi_row.map_or(0, |r| bf16_bits(r[j]) as u32);
            panels[((j / PANEL) * kp + p) * PANEL + j % PANEL] = lo | (hi << 16);
        }
    }
}
