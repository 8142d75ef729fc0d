//! Thin wrappers over faer's f32 matmul for row-major buffers, and the bf16 product
//! ([`Precision::Bf16`]: AVX512-BF16, f32 accumulation) with its portable rounding model.

use std::str::FromStr;

use faer::{Accum, MatMut, MatRef, Par};
use serde::Serialize;

use crate::error::{PcamError, Result, parse_named};
#[cfg(test)]
use crate::net::kernels::bf16::round_bf16;
use crate::net::kernels::bf16::{PANEL, bf16_bits};

/// Arithmetic of the network's large products (the FKAConv kernels and the 1×1 projections).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// float32 throughout (the reference).
    #[default]
    F32,
    /// Both factors rounded to bfloat16, products accumulated in float32 (AVX512-BF16 CPUs
    /// only): the FKAConv kernel products and 1×1 projections, on AMX the neighbourhood
    /// projection too, and the attention's score tiles and exchanges. The alignment MLP,
    /// instance norms, softmaxes and Procrustes stay float32.
    Bf16,
}

impl Precision {
    /// Both precisions, in the order of the help.
    pub const ALL: [Precision; 2] = [Precision::F32, Precision::Bf16];

    /// The option's spelling: `"f32"` or `"bf16"`.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }

    /// The arithmetic, in a line (the command's help).
    pub fn description(self) -> &'static str {
        match self {
            Precision::F32 => "float32 throughout (the reference)",
            Precision::Bf16 => {
                "bfloat16 factors with f32 accumulation on AMX tiles (or AVX512-BF16), an error on CPUs without them"
            }
        }
    }

    /// An error naming what the CPU lacks when this precision cannot run here.
    pub fn check_supported(self) -> Result<()> {
        if self == Precision::Bf16 && !bf16_available() {
            return Err(PcamError::InvalidOption {
                name: "precision",
                reason: "bf16 needs a CPU with AVX512-BF16 (this one has none); use f32".into(),
            });
        }
        Ok(())
    }
}

impl FromStr for Precision {
    type Err = PcamError;
    fn from_str(s: &str) -> Result<Self> {
        parse_named(
            "precision",
            "precision",
            s,
            &Precision::ALL,
            Precision::name,
        )
    }
}

/// Whether this CPU runs the bf16 product: AMX-BF16 (tiles) or AVX512-BF16 (dot products), with
/// pcam's kernels at AVX-512 (not capped by `PCAM_SIMD`).
pub fn bf16_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        crate::net::kernels::level() == crate::net::kernels::Level::Avx512
            && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Which bf16 kernel runs here: `"amx"`, `"avx512-bf16"`, or `None`.
pub fn bf16_kernel() -> Option<&'static str> {
    if !bf16_available() {
        return None;
    }
    #[cfg(target_arch = "x86_64")]
    if crate::net::kernels::bf16::amx::available() {
        return Some("amx");
    }
    Some("avx512-bf16")
}

/// A weight matrix `b` (n×k, row-major: `dst = a · bᵀ`) rounded to bf16 and packed in panels of
/// 32 columns for the AVX512-BF16 kernel.
#[derive(Clone, Debug)]
pub struct PackedBf16 {
    n: usize,
    k: usize,
    /// k-pairs per panel row count (padded).
    kp: usize,
    panels: Vec<u32>,
}

impl PackedBf16 {
    /// Packs `b` (n×k, row-major), rounded to bf16.
    pub fn new(b: &[f32], n: usize, k: usize) -> Self {
        assert_eq!(b.len(), n * k);
        let panel = PANEL;
        let kp = padded_pairs(k);
        let mut panels = vec![0u32; n.div_ceil(panel) * kp * panel];
        for j in 0..n {
            let (p0, col) = (j / panel, j % panel);
            let row = &b[j * k..(j + 1) * k];
            for p in 0..k.div_ceil(2) {
                let lo = bf16_bits(row[2 * p]) as u32;
                let hi = row.get(2 * p + 1).map_or(0, |&v| bf16_bits(v) as u32);
                panels[(p0 * kp + p) * panel + col] = lo | (hi << 16);
            }
        }
        PackedBf16 { n, k, kp, panels }
    }

    /// [`PackedBf16::new`] of `btᵀ`, for a factor stored the other way round: `bt` is (k×n)
    /// row-major, and the product is `dst = a · bt`.
    pub fn from_transposed(bt: &[f32], n: usize, k: usize) -> Self {
        assert_eq!(bt.len(), n * k);
        #[cfg(target_arch = "x86_64")]
        if bf16_available() && std::arch::is_x86_feature_detected!("avx512bw") {
            use crate::net::kernels::bf16::avx512bf16::pack_transposed;
            let kp = padded_pairs(k);
            let mut panels = vec![0u32; n.div_ceil(PANEL) * kp * PANEL];
            // SAFETY: the CPU has AVX-512F/BW and AVX512-BF16 (checked); the sizes match.
            unsafe { pack_transposed(&mut panels, bt, n, k, kp) };
            clear_upper_simd_state();
            return PackedBf16 { n, k, kp, panels };
        }
        let mut b = Vec::new();
        transpose_into(&mut b, bt, k, n);
        Self::new(&b, n, k)
    }
}

/// k-pairs of a packed factor: padded to whole AMX tile steps (zero pairs add nothing).
fn padded_pairs(k: usize) -> usize {
    k.div_ceil(2).next_multiple_of(16)
}

/// `dst (cols×rows) = srcᵀ` for `src` (rows×cols) row-major; `dst` is resized.
pub(crate) fn transpose_into(dst: &mut Vec<f32>, src: &[f32], rows: usize, cols: usize) {
    assert_eq!(src.len(), rows * cols);
    dst.resize(rows * cols, 0.0);
    for (r, row) in src.chunks_exact(cols.max(1)).enumerate() {
        for (j, &v) in row.iter().enumerate() {
            dst[j * rows + r] = v;
        }
    }
}

/// `src` rounded to bf16, as pairs (low half first; the odd tail padded with zero). Panics where
/// [`bf16_available`] is false.
pub(crate) fn bf16_pairs(src: &[f32]) -> Vec<u32> {
    assert!(bf16_available(), "the bf16 kernel needs AVX512-BF16");
    let mut out = vec![0u32; src.len().div_ceil(2)];
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the CPU has AVX512-BF16 (asserted above); the lengths match.
    unsafe {
        crate::net::kernels::bf16::avx512bf16::to_bf16_pairs(&mut out, src)
    };
    clear_upper_simd_state();
    out
}

/// `dst (m×n) = round(a) · round(b)ᵀ` in bf16 with f32 accumulation. `a_pairs` is a reusable
/// buffer. Single-threaded, like [`matmul_a_bt`]. Panics where [`bf16_available`] is false.
pub fn matmul_a_bt_bf16(
    dst: &mut [f32],
    a: &[f32],
    b: &PackedBf16,
    m: usize,
    a_pairs: &mut Vec<u32>,
) {
    #[cfg(target_arch = "x86_64")]
    let amx = crate::net::kernels::bf16::amx::available();
    #[cfg(not(target_arch = "x86_64"))]
    let amx = false;
    bf16_product(dst, a, b, m, a_pairs, amx)
}

/// [`matmul_a_bt_bf16`] with the kernel chosen: AMX tiles or AVX512-BF16 dot products.
fn bf16_product(
    dst: &mut [f32],
    a: &[f32],
    b: &PackedBf16,
    m: usize,
    a_pairs: &mut Vec<u32>,
    use_amx: bool,
) {
    let (n, k) = (b.n, b.k);
    assert_eq!(dst.len(), m * n);
    assert_eq!(a.len(), m * k);
    assert!(bf16_available(), "the bf16 kernel needs AVX512-BF16");
    #[cfg(target_arch = "x86_64")]
    {
        use crate::net::kernels::bf16::{amx, avx512bf16};
        let kp = b.kp;
        let pairs = k.div_ceil(2);
        // Rows of `a` as bf16 pairs, zero-padded to kp pairs (and to whole blocks of rows).
        let convert = |a_pairs: &mut [u32], rows: std::ops::Range<usize>| {
            for (r, dst) in rows.clone().zip(a_pairs.chunks_exact_mut(kp)) {
                // SAFETY: the CPU has AVX512-BF16 (asserted above); the slices match.
                unsafe { avx512bf16::to_bf16_pairs(&mut dst[..pairs], &a[r * k..(r + 1) * k]) };
                dst[pairs..].fill(0);
            }
            a_pairs[rows.len() * kp..].fill(0);
        };
        if use_amx {
            assert!(amx::available(), "AMX was not granted");
            a_pairs.resize(amx::BLOCK * kp, 0);
            // SAFETY: AMX is available (asserted).
            unsafe { amx::configure_blocks() };
            for r0 in (0..m).step_by(amx::BLOCK) {
                let rows = amx::BLOCK.min(m - r0);
                convert(a_pairs, r0..r0 + rows);
                amx_row_block(dst, r0, rows, a_pairs, b);
            }
            // SAFETY: configured above.
            unsafe { amx::release() };
        } else {
            let block = avx512bf16::ROWS;
            a_pairs.resize(block * kp, 0);
            for (r0, out) in (0..m).step_by(block).zip(dst.chunks_mut(block * n)) {
                let rows = out.len() / n;
                convert(a_pairs, r0..r0 + rows);
                // SAFETY: as above; `a_pairs` holds rows·kp pairs, `b.panels` is packed for (n, kp).
                unsafe { avx512bf16::gemm_rows(out, a_pairs, &b.panels, rows, n, kp) };
            }
        }
        clear_upper_simd_state();
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (dst, a, a_pairs, n, k, use_amx);
        unreachable!("bf16_available is false off x86-64");
    }
}

/// Rows `r0..r0 + rows` of `dst = a · bᵀ` on AMX tiles (configured by the caller), from those
/// rows of `a` as bf16 pairs (`a_block`: 32 rows of `b.kp` pairs, rows past `rows` ignored).
#[cfg(target_arch = "x86_64")]
fn amx_row_block(dst: &mut [f32], r0: usize, rows: usize, a_block: &[u32], b: &PackedBf16) {
    use crate::net::kernels::bf16::amx;
    let (n, kp) = (b.n, b.kp);
    assert!(rows <= amx::BLOCK && (r0 + rows) * n <= dst.len());
    let mut out = [0.0f32; amx::BLOCK * amx::BLOCK];
    for (panel, bp) in b.panels.chunks_exact(kp * amx::BLOCK).enumerate() {
        let j0 = panel * amx::BLOCK;
        let cols = amx::BLOCK.min(n - j0);
        if rows == amx::BLOCK && cols == amx::BLOCK {
            // SAFETY: AMX is configured (caller); kp is a multiple of 16; the buffers hold a
            // block of rows and one panel (asserted by `block`); the 32 × 32 block lies inside
            // `dst` (asserted above).
            unsafe { amx::block(dst.as_mut_ptr().add(r0 * n + j0), n, a_block, bp, kp) };
            continue;
        }
        // SAFETY: as above, into the local 32 × 32 block.
        unsafe { amx::block(out.as_mut_ptr(), amx::BLOCK, a_block, bp, kp) };
        for r in 0..rows {
            dst[(r0 + r) * n + j0..(r0 + r) * n + j0 + cols]
                .copy_from_slice(&out[r * amx::BLOCK..r * amx::BLOCK + cols]);
        }
    }
}

/// `dst (m×n) = a · bᵀ` on AMX tiles with `a` already in bf16 pairs (row stride `b.kp` pairs,
/// at least `m` rounded up to 32 rows). Panics where AMX is not available.
#[cfg(target_arch = "x86_64")]
pub(crate) fn matmul_pairs_bt_amx(dst: &mut [f32], a_pairs: &[u32], b: &PackedBf16, m: usize) {
    use crate::net::kernels::bf16::amx;
    assert!(amx::available(), "AMX was not granted");
    assert_eq!(dst.len(), m * b.n);
    let block = amx::BLOCK * b.kp;
    assert!(a_pairs.len() >= m.div_ceil(amx::BLOCK) * block);
    // SAFETY: AMX is available (asserted).
    unsafe { amx::configure_blocks() };
    for (i, a_block) in a_pairs
        .chunks_exact(block)
        .take(m.div_ceil(amx::BLOCK))
        .enumerate()
    {
        let r0 = i * amx::BLOCK;
        amx_row_block(dst, r0, amx::BLOCK.min(m - r0), a_block, b);
    }
    // SAFETY: configured above.
    unsafe { amx::release() };
}

/// The rounding model of [`matmul_a_bt_bf16`], portable: both factors rounded to bf16, every
/// product exact in f32 (8-bit mantissas), summed in f32 pair by pair.
#[cfg(test)]
pub(crate) fn matmul_a_bt_bf16_model(
    dst: &mut [f32],
    a: &[f32],
    b: &[f32],
    m: usize,
    n: usize,
    k: usize,
) {
    for i in 0..m {
        let ra: Vec<f32> = a[i * k..(i + 1) * k]
            .iter()
            .map(|&v| round_bf16(v))
            .collect();
        for j in 0..n {
            let rb = &b[j * k..(j + 1) * k];
            let mut acc = 0.0f32;
            for (x, y) in ra.iter().zip(rb) {
                acc += x * round_bf16(*y);
            }
            dst[i * n + j] = acc;
        }
    }
}

/// `dst (m×n) = a (m×k) · bᵀ` with `b` stored row-major as (n×k). Single-threaded: callers
/// parallelise over blocks with rayon.
pub fn matmul_a_bt(dst: &mut [f32], a: &[f32], b: &[f32], m: usize, n: usize, k: usize) {
    debug_assert_eq!(dst.len(), m * n);
    debug_assert_eq!(a.len(), m * k);
    debug_assert_eq!(b.len(), n * k);
    if m == 0 || n == 0 {
        return;
    }
    // Computed as dstᵀ = b · aᵀ into the same memory seen column-major: faer's kernels are
    // fastest with a column-major destination.
    let dst_t = MatMut::from_column_major_slice_mut(dst, n, m);
    let a = MatRef::from_row_major_slice(a, m, k);
    let b = MatRef::from_row_major_slice(b, n, k);
    faer::linalg::matmul::matmul(dst_t, Accum::Replace, b, a.transpose(), 1.0f32, Par::Seq);
    clear_upper_simd_state();
}

/// `dst (m×n) = a (m×k) · b (k×n)`, all row-major.
pub(crate) fn matmul_a_b(dst: &mut [f32], a: &[f32], b: &[f32], m: usize, n: usize, k: usize) {
    debug_assert_eq!(dst.len(), m * n);
    debug_assert_eq!(a.len(), m * k);
    debug_assert_eq!(b.len(), k * n);
    if m == 0 || n == 0 {
        return;
    }
    let dst = MatMut::from_row_major_slice_mut(dst, m, n);
    let a = MatRef::from_row_major_slice(a, m, k);
    let b = MatRef::from_row_major_slice(b, k, n);
    faer::linalg::matmul::matmul(dst, Accum::Replace, a, b, 1.0f32, Par::Seq);
    clear_upper_simd_state();
}

/// `dst (m×n) += aᵀ · b` with `a` stored row-major as (k×m) and `b` as (k×n).
pub(crate) fn matmul_at_b_add(dst: &mut [f32], a: &[f32], b: &[f32], m: usize, n: usize, k: usize) {
    debug_assert_eq!(dst.len(), m * n);
    debug_assert_eq!(a.len(), k * m);
    debug_assert_eq!(b.len(), k * n);
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    let dst = MatMut::from_row_major_slice_mut(dst, m, n);
    let a = MatRef::from_row_major_slice(a, k, m);
    let b = MatRef::from_row_major_slice(b, k, n);
    faer::linalg::matmul::matmul(dst, Accum::Add, a.transpose(), b, 1.0f32, Par::Seq);
    clear_upper_simd_state();
}

/// faer's AVX-512 kernels return with the upper vector state dirty, which makes the SSE-encoded
/// scalar maths that follows (libm `expf`) 20–100× slower. Clearing it costs nothing.
#[inline]
fn clear_upper_simd_state() {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: the CPU supports AVX (checked above); vzeroupper has no other effect.
            unsafe { zeroupper() }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
/// # Safety
/// The CPU must support AVX.
unsafe fn zeroupper() {
    std::arch::x86_64::_mm256_zeroupper();
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic values in [-1, 1) of mixed signs (a small LCG), so that a product has
    /// cancellations and any misplaced or missing term shows.
    fn values(len: usize, seed: u64) -> Vec<f32> {
        let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..len)
            .map(|_| {
                x = x
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                ((x >> 40) as f32) / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    /// `got` against the f64 sum `init + Σ_l x(l)·y(l)`, within the worst-case error of that
    /// sum in f32 in any order and blocking, `γ(k+1)·(|init| + Σ|x·y|)` with `γ(n) ≈ n·u`,
    /// u = 2⁻²⁴ (Higham, Accuracy and Stability, §3.1). A missing, repeated or misplaced term
    /// moves the result by about `Σ|x·y| / k`: more than 10× the tolerance up to k = 1100.
    fn check(
        what: &str,
        (m, n, k): (usize, usize, usize),
        (i, j): (usize, usize),
        got: f32,
        init: f32,
        term: impl Fn(usize) -> (f32, f32),
    ) {
        let (mut sum, mut abs) = (init as f64, (init as f64).abs());
        for l in 0..k {
            let (x, y) = term(l);
            sum += x as f64 * y as f64;
            abs += (x as f64 * y as f64).abs();
        }
        let unit_roundoff = f32::EPSILON as f64 / 2.0;
        let tol = (k + 1) as f64 * unit_roundoff * abs;
        assert!(
            (got as f64 - sum).abs() <= tol,
            "{what} {m}×{n}×{k}, element ({i}, {j}): {got} vs {sum} (tolerance {tol:e})"
        );
    }

    /// The three products at m×n×k against naive loops.
    fn products_match_at(m: usize, n: usize, k: usize) {
        let size = (m, n, k);
        let seed = (m * 1_000_003 + n * 1009 + k) as u64;
        // a (m×k) · bᵀ, b (n×k)
        let a = values(m * k, seed);
        let b = values(n * k, seed + 1);
        let mut c = vec![f32::NAN; m * n];
        matmul_a_bt(&mut c, &a, &b, m, n, k);
        for i in 0..m {
            for j in 0..n {
                check("a·bᵀ", size, (i, j), c[i * n + j], 0.0, |l| {
                    (a[i * k + l], b[j * k + l])
                });
            }
        }
        // a (m×k) · b (k×n)
        let bn = values(k * n, seed + 2);
        let mut c = vec![f32::NAN; m * n];
        matmul_a_b(&mut c, &a, &bn, m, n, k);
        for i in 0..m {
            for j in 0..n {
                check("a·b", size, (i, j), c[i * n + j], 0.0, |l| {
                    (a[i * k + l], bn[l * n + j])
                });
            }
        }
        // dst += aᵀ · b, a (k×m), b (k×n)
        let at = values(k * m, seed + 3);
        let init = values(m * n, seed + 4);
        let mut acc = init.clone();
        matmul_at_b_add(&mut acc, &at, &bn, m, n, k);
        for i in 0..m {
            for j in 0..n {
                check(
                    "dst + aᵀ·b",
                    size,
                    (i, j),
                    acc[i * n + j],
                    init[i * n + j],
                    |l| (at[l * m + i], bn[l * n + j]),
                );
            }
        }
    }

    /// The sizes reach every path of faer 0.24's f32 matmul (`faer::linalg::matmul::matmul_imp`):
    /// * m·n·k ≤ 16³ (`NANO_GEMM_THRESHOLD`): nano-gemm's small kernels; 16×16×16 is the
    ///   largest such size.
    /// * above it, on x86-64 with AVX2+FMA or AVX-512: private-gemm-x86's packed kernels,
    ///   register blocks of MR = 24 (AVX2) or 96 (AVX-512) rows by NR = 4 columns, and depth
    ///   blocks of kc = min(k, 512) (`private_gemm_x86::gemm`); elsewhere the `gemm` crate.
    ///   17×16×16 is the smallest such size; 97, 193 and 25 rows leave remainders of 1 after
    ///   the 96- and 24-row blocks, 7 and 131 columns remainders of 3 after the 4-column
    ///   ones, and k = 515 and 1100 a second and third depth block (the later ones accumulate).
    ///   `matmul_a_bt` computes dstᵀ, so there n is the kernel's row count: both m and n vary.
    /// * one row or one column (matrix-vector kernels) and k = 1 (rank-1 update).
    #[test]
    fn products_match_naive_loops() {
        for (m, n, k) in [
            (5, 7, 3),
            (16, 16, 16),
            (17, 16, 16),
            (97, 7, 33),
            (7, 97, 33),
            (25, 131, 515),
            (193, 25, 515),
            (100, 9, 1100),
            (130, 70, 1),
            (1, 300, 70),
            (300, 1, 70),
        ] {
            products_match_at(m, n, k);
        }
        // k = 0: a·b is zero, dst + aᵀ·b is dst.
        let mut c = vec![f32::NAN; 6];
        matmul_a_b(&mut c, &[], &[], 2, 3, 0);
        assert_eq!(c, [0.0; 6]);
        let mut acc = vec![1.5f32; 6];
        matmul_at_b_add(&mut acc, &[], &[], 2, 3, 0);
        assert_eq!(acc, [1.5; 6]);
    }

    #[test]
    fn bf16_rounding_is_nearest_even() {
        // 1 + 2⁻⁸ lies halfway between 1 and 1 + 2⁻⁷: ties go to the even mantissa (1).
        assert_eq!(round_bf16(1.0 + 2f32.powi(-8)), 1.0);
        // 1 + 3·2⁻⁸ lies halfway between 1 + 2⁻⁷ and 1 + 2⁻⁶: even is 1 + 2⁻⁶.
        assert_eq!(round_bf16(1.0 + 3.0 * 2f32.powi(-8)), 1.0 + 2f32.powi(-6));
        // Just above the tie rounds up; values with 8 significant bits are exact.
        assert_eq!(
            round_bf16(1.0 + 2f32.powi(-8) + 2f32.powi(-20)),
            1.0 + 2f32.powi(-7)
        );
        for v in [
            0.0f32,
            -0.0,
            1.0,
            -3.5,
            0.15625,
            1e-30,
            f32::INFINITY,
            f32::NEG_INFINITY,
        ] {
            assert_eq!(round_bf16(v).to_bits() >> 16, bf16_bits(v) as u32, "{v}");
            if v == 0.0 || v.is_infinite() || v.abs() == 1.0 || v == -3.5 || v == 0.15625 {
                assert_eq!(round_bf16(v).to_bits(), v.to_bits(), "{v} is exact in bf16");
            }
        }
        assert!(round_bf16(f32::NAN).is_nan());
        // The relative error of a rounding is at most 2⁻⁸ (8 significant bits).
        for x in values(10_000, 99) {
            let x = x * 1e3;
            assert!((round_bf16(x) - x).abs() <= x.abs() * 2f32.powi(-8), "{x}");
        }
    }

    /// The rounding model against an f64 sum of the rounded factors: only the f32 summation
    /// differs, within its worst-case bound; and the rounded product differs from the exact one
    /// by about 2⁻⁸ relative (so the model is not the f32 product).
    #[test]
    fn bf16_model_rounds_the_factors_and_sums_in_f32() {
        let (m, n, k) = (9, 13, 300);
        let a = values(m * k, 5);
        let b = values(n * k, 6);
        let mut c = vec![f32::NAN; m * n];
        matmul_a_bt_bf16_model(&mut c, &a, &b, m, n, k);
        let mut exact = vec![0.0f32; m * n];
        matmul_a_bt(&mut exact, &a, &b, m, n, k);
        let mut far = 0;
        for i in 0..m {
            for j in 0..n {
                check("bf16 model", (m, n, k), (i, j), c[i * n + j], 0.0, |l| {
                    (round_bf16(a[i * k + l]), round_bf16(b[j * k + l]))
                });
                far += ((c[i * n + j] - exact[i * n + j]).abs() > 1e-4) as usize;
            }
        }
        assert!(
            far > m * n / 2,
            "the bf16 products should differ from the f32 ones"
        );
    }

    /// The AVX512-BF16 and AMX kernels against the rounding model (where the CPU has them):
    /// panels of 32 columns with remainders, 8- and 32-row blocks with remainders, odd k, k
    /// beyond one tile step.
    #[test]
    fn bf16_kernel_matches_the_rounding_model() {
        if !bf16_available() {
            crate::absent::absent(
                "bf16",
                "this CPU has no AVX512-BF16: the bf16 kernels not exercised",
            );
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if !crate::net::kernels::bf16::amx::available() {
            crate::absent::absent("amx", "this CPU has no AMX: the tile product not exercised");
        }
        for (m, n, k) in [
            (1, 1, 2),
            (8, 32, 64),
            (13, 33, 48),
            (256, 64, 1024),
            (17, 1, 7),
            (9, 100, 515),
            (70, 48, 96),
        ] {
            let a = values(m * k, (m * 31 + n * 7 + k) as u64);
            let b = values(n * k, (m + n * 131 + k * 3) as u64);
            let packed = PackedBf16::new(&b, n, k);
            #[cfg(target_arch = "x86_64")]
            let kernels = [(false, "avx512-bf16"), (true, "amx")]
                .into_iter()
                .filter(|&(amx, _)| !amx || crate::net::kernels::bf16::amx::available());
            #[cfg(not(target_arch = "x86_64"))]
            let kernels = std::iter::empty::<(bool, &str)>();
            for (amx, name) in kernels {
                let mut got = vec![f32::NAN; m * n];
                // A used buffer: its old contents must not leak into the padding.
                let mut pairs = vec![u32::MAX; 7];
                bf16_product(&mut got, &a, &packed, m, &mut pairs, amx);
                for i in 0..m {
                    for j in 0..n {
                        check(name, (m, n, k), (i, j), got[i * n + j], 0.0, |l| {
                            (round_bf16(a[i * k + l]), round_bf16(b[j * k + l]))
                        });
                    }
                }
            }
        }
    }

    /// The vectorised packing of a transposed factor gives the panels of the plain packing, bit
    /// for bit: odd k (a lone last row), n off the 16- and 32-column steps.
    #[test]
    fn transposed_packing_equals_packing_the_transpose() {
        for (n, k) in [(1, 1), (16, 2), (33, 7), (64, 128), (100, 129), (4096, 31)] {
            let bt = values(k * n, (n * 17 + k) as u64);
            let mut b = Vec::new();
            transpose_into(&mut b, &bt, k, n);
            let plain = PackedBf16::new(&b, n, k);
            let transposed = PackedBf16::from_transposed(&bt, n, k);
            assert_eq!(
                (plain.n, plain.k, plain.kp),
                (transposed.n, transposed.k, transposed.kp),
                "n {n}, k {k}"
            );
            assert!(plain.panels == transposed.panels, "n {n}, k {k}");
        }
    }
}
