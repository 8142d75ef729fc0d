//! Thin wrappers over faer's f32 matmul for row-major buffers.

use faer::{Accum, MatMut, MatRef, Par};

/// `dst (m×n) = a (m×k) · bᵀ` with `b` stored row-major as (n×k). Single-threaded: callers
/// parallelise over blocks with rayon.
pub(crate) fn matmul_a_bt(dst: &mut [f32], a: &[f32], b: &[f32], m: usize, n: usize, k: usize) {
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
}
