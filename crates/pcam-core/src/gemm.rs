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

    #[test]
    fn products_match_naive_loops() {
        let (m, n, k) = (5, 7, 3);
        let a: Vec<f32> = (0..m * k).map(|i| i as f32 * 0.5 - 2.0).collect();
        let b: Vec<f32> = (0..n * k).map(|i| (i as f32).sin()).collect();
        let mut c = vec![0.0; m * n];
        matmul_a_bt(&mut c, &a, &b, m, n, k);
        for i in 0..m {
            for j in 0..n {
                let e: f32 = (0..k).map(|l| a[i * k + l] * b[j * k + l]).sum();
                assert!((c[i * n + j] - e).abs() < 1e-5);
            }
        }
        let at: Vec<f32> = (0..k * m).map(|i| (i as f32 * 0.3).sin()).collect();
        let bb: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.7).cos()).collect();
        let mut acc = vec![1.0f32; m * n];
        matmul_at_b_add(&mut acc, &at, &bb, m, n, k);
        for i in 0..m {
            for j in 0..n {
                let e: f32 = 1.0 + (0..k).map(|l| at[l * m + i] * bb[l * n + j]).sum::<f32>();
                assert!((acc[i * n + j] - e).abs() < 1e-5);
            }
        }
        let bt: Vec<f32> = (0..k * n).map(|i| (i as f32).cos()).collect();
        matmul_a_b(&mut c, &a, &bt, m, n, k);
        for i in 0..m {
            for j in 0..n {
                let e: f32 = (0..k).map(|l| a[i * k + l] * bt[l * n + j]).sum();
                assert!((c[i * n + j] - e).abs() < 1e-5);
            }
        }
    }
}
