//! The AVX-512 soft match (x86-64 only), hand-written with `avx512f` intrinsics.

use super::{TEMPERATURE, max_16_lanes, soft_match_exact, soft_match_finish};
use crate::net::kernels::exp::exp_avx512;

/// [`soft_match_body`](super::soft_match_body) with AVX-512 intrinsics (the compiler does not
/// vectorise the body's masked exp and four accumulators well): the same operations per lane, so
/// the same result.
#[target_feature(enable = "avx512f")]
pub(crate) fn soft_match_avx512(
    scores: &[f32],
    lse: f32,
    tx: &[f32],
    ty: &[f32],
    tz: &[f32],
) -> [f32; 3] {
    use std::arch::x86_64::*;
    let max = max_16_lanes(scores) / TEMPERATURE - lse;
    if max < -50.0 {
        return soft_match_exact(scores, lse, tx, ty, tz);
    }
    let m = scores.len();
    assert!(tx.len() >= m && ty.len() >= m && tz.len() >= m);
    let full = m - m % 16;
    let temperature = _mm512_set1_ps(TEMPERATURE);
    let lse_v = _mm512_set1_ps(lse);
    let floor = _mm512_set1_ps(-87.0);
    let mut acc = [_mm512_setzero_ps(); 4];
    for b in (0..full).step_by(16) {
        // SAFETY: b + 16 ≤ full ≤ m ≤ every slice's length (asserted above).
        let (sv, xv, yv, zv) = unsafe {
            (
                _mm512_loadu_ps(scores.as_ptr().add(b)),
                _mm512_loadu_ps(tx.as_ptr().add(b)),
                _mm512_loadu_ps(ty.as_ptr().add(b)),
                _mm512_loadu_ps(tz.as_ptr().add(b)),
            )
        };
        let x = _mm512_sub_ps(_mm512_div_ps(sv, temperature), lse_v);
        let keep = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(x, floor);
        let e = _mm512_maskz_mov_ps(keep, exp_avx512(_mm512_mask_blend_ps(keep, floor, x)));
        acc[0] = _mm512_add_ps(acc[0], e);
        acc[1] = _mm512_add_ps(acc[1], _mm512_mul_ps(e, xv));
        acc[2] = _mm512_add_ps(acc[2], _mm512_mul_ps(e, yv));
        acc[3] = _mm512_add_ps(acc[3], _mm512_mul_ps(e, zv));
    }
    let mut sums = [[0.0f32; 16]; 4];
    for (out, v) in sums.iter_mut().zip(acc) {
        // SAFETY: 16 floats.
        unsafe { _mm512_storeu_ps(out.as_mut_ptr(), v) };
    }
    soft_match_finish(&sums, full, scores, lse, tx, ty, tz)
}
