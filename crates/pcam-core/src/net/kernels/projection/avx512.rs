//! The AVX-512 kernels (x86-64 only): the hot loops that are hand-written with `avx512f`
//! intrinsics rather than instantiated from a portable body by `dispatch!`.
//!
//! - [`project_avx512`]: the neighbourhood projection `Z = Σ_k X[nbr] · Wk` of FKAConv, 16
//!   kernel elements to a register (its caller is `fkaconv::project_neighborhoods`, for `c_in` a
//!   multiple of 8);
//! - [`mix_features_avx512`]: the 32→16 channel mix of the alignment MLP
//!   (`fkaconv::mix_features`);
//! - [`soft_match_avx512`]: one soft match of the combined attention (`attention::soft_match`),
//!   and [`exp_avx512`], the 16-lane [`exp`](super::exp) it uses, bitwise equal to the scalar one.
//!
//! Each caller calls its kernel only when [`level`](super::level) returns
//! [`Level::Avx512`](super::Level::Avx512) (the CPU has `avx512f`, and `PCAM_SIMD` does not cap it);
//! otherwise it falls back to the AVX2 kernel of [`avx2`](super::avx2) where there is one, then to
//! its portable code, which stays next to it.

use crate::attention::{TEMPERATURE, max_16_lanes, soft_match_exact, soft_match_finish};
use crate::fkaconv::KERNEL_SIZE as J;

#[target_feature(enable = "avx512f")]
/// # Safety
/// The CPU must support AVX-512F. Every other requirement (slice sizes, `c_in` a multiple of 8,
/// each neighbour row inside `x`) is asserted on entry, in release builds too.
pub(crate) unsafe fn project_avx512(
    z: &mut [f32],
    x: &[f32],
    c_in: usize,
    nbrs: &[u32],
    wk: &[f32],
    k: usize,
) {
    // SAFETY: the caller guarantees the CPU features; pointer offsets stay in the slices
    // (sizes asserted below, neighbour indices validated by NeighborTable).
    unsafe {
        use std::arch::x86_64::*;
        let width = c_in * J;
        let points = z.len() / width;
        assert!(nbrs.len() >= points * k && wk.len() >= points * k * J);
        assert!(c_in.is_multiple_of(8) && z.len() == points * width);
        // The gathers read x[i * c_in .. (i + 1) * c_in] for every neighbour i: check them all
        // (one comparison per neighbour against c_in·J multiply-adds).
        assert!(
            nbrs[..points * k]
                .iter()
                .all(|&i| (i as usize + 1) * c_in <= x.len())
        );
        for p in 0..points {
            let zrow = z.as_mut_ptr().add(p * width);
            let nrow = nbrs.as_ptr().add(p * k);
            let wrow = wk.as_ptr().add(p * k * J);
            for c0 in (0..c_in).step_by(8) {
                let mut acc = [_mm512_setzero_ps(); 8];
                for kk in 0..k {
                    let w = _mm512_loadu_ps(wrow.add(kk * J));
                    let xr = x.as_ptr().add(*nrow.add(kk) as usize * c_in + c0);
                    for (c, a) in acc.iter_mut().enumerate() {
                        *a = _mm512_fmadd_ps(_mm512_set1_ps(*xr.add(c)), w, *a);
                    }
                }
                for (c, a) in acc.iter().enumerate() {
                    _mm512_storeu_ps(zrow.add((c0 + c) * J), *a);
                }
            }
        }
    }
}

/// `fkaconv::mix_features_body` with the 16 output channels in one register and the 16×16 half
/// of `fc` held in sixteen registers.
#[target_feature(enable = "avx512f")]
/// # Safety
/// The CPU must support AVX-512F. The pointer offsets stay inside the slices by the sizes
/// asserted on entry, in release builds too.
pub(crate) unsafe fn mix_features_avx512(
    orows: &mut [f32],
    hrows: &[f32],
    ms: &[[f32; J]],
    fc: &[[f32; 2 * J]; J],
    dw: Option<&[f32]>,
    k: usize,
) {
    use std::arch::x86_64::*;
    let (wt, wm) = crate::fkaconv::mix_columns(fc);
    crate::fkaconv::assert_mix_sizes(orows, hrows, ms, dw, k);
    // SAFETY: AVX-512F enabled by the caller's check; all offsets are within the asserted sizes.
    unsafe {
        let w: [__m512; J] = std::array::from_fn(|cc| _mm512_loadu_ps(wt[cc].as_ptr()));
        let zero = _mm512_setzero_ps();
        let out_ptr = orows.as_mut_ptr();
        for (p, m) in ms.iter().enumerate() {
            // `mix_half(fc, m)`, lane by lane the same products and sums in the same order
            // (no FMA), so the same bits.
            let mut shared = zero;
            for (cc, col) in wm.iter().enumerate() {
                let prod = _mm512_mul_ps(_mm512_set1_ps(m[cc]), _mm512_loadu_ps(col.as_ptr()));
                shared = _mm512_add_ps(shared, prod);
            }
            let base = p * k;
            let finish = |acc: __m512, kk: usize| {
                let at = (base + kk) * J;
                let acc = match dw {
                    Some(d) => _mm512_mul_ps(
                        _mm512_max_ps(acc, zero),
                        _mm512_set1_ps(*d.get_unchecked(base + kk)),
                    ),
                    None => acc,
                };
                _mm512_storeu_ps(out_ptr.add(at), acc);
            };
            // Four neighbours at a time: four independent FMA chains hide the FMA latency.
            let mut kk = 0;
            while kk + 4 <= k {
                let h0 = hrows.as_ptr().add((base + kk) * J);
                let h1 = h0.add(J);
                let h2 = h0.add(2 * J);
                let h3 = h0.add(3 * J);
                let (mut a0, mut a1, mut a2, mut a3) = (shared, shared, shared, shared);
                for cc in 0..J {
                    a0 = _mm512_fmadd_ps(_mm512_set1_ps(*h0.add(cc)), w[cc], a0);
                    a1 = _mm512_fmadd_ps(_mm512_set1_ps(*h1.add(cc)), w[cc], a1);
                    a2 = _mm512_fmadd_ps(_mm512_set1_ps(*h2.add(cc)), w[cc], a2);
                    a3 = _mm512_fmadd_ps(_mm512_set1_ps(*h3.add(cc)), w[cc], a3);
                }
                finish(a0, kk);
                finish(a1, kk + 1);
                finish(a2, kk + 2);
                finish(a3, kk + 3);
                kk += 4;
            }
            while kk < k {
                let h0 = hrows.as_ptr().add((base + kk) * J);
                let mut a0 = shared;
                for cc in 0..J {
                    a0 = _mm512_fmadd_ps(_mm512_set1_ps(*h0.add(cc)), w[cc], a0);
                }
                finish(a0, kk);
                kk += 1;
            }
        }
    }
}

/// `attention::soft_match_body` with AVX-512 intrinsics (the compiler does not vectorise the
/// body's masked exp and four accumulators well): the same operations per lane, so the same
/// result.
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

/// [`exp`] on 16 lanes with AVX-512: the same operations in the same order (no fused
/// multiply-adds), so every lane is bitwise equal to the scalar function.
///
/// [`exp`]: super::exp
#[target_feature(enable = "avx512f")]
pub(crate) fn exp_avx512(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let c = |v: f32| _mm512_set1_ps(v);
    let x = _mm512_min_ps(_mm512_max_ps(x, c(-104.0)), c(88.72));
    let round = c(12_582_912.0);
    let t = _mm512_add_ps(_mm512_mul_ps(x, c(std::f32::consts::LOG2_E)), round);
    let n = _mm512_sub_ps(t, round);
    let r = _mm512_sub_ps(
        _mm512_sub_ps(x, _mm512_mul_ps(n, c(0.693_145_75))),
        _mm512_mul_ps(n, c(1.428_606_8e-6)),
    );
    let horner = |acc: __m512, coef: f32| _mm512_add_ps(c(coef), _mm512_mul_ps(r, acc));
    let mut p = c(0.001_388_89);
    p = horner(p, 0.008_333_36);
    p = horner(p, 0.041_666_88);
    p = horner(p, 0.166_666_67);
    p = horner(p, 0.5);
    p = horner(p, 1.0);
    p = horner(p, 1.0);
    let ni = _mm512_sub_epi32(_mm512_castps_si512(t), _mm512_set1_epi32(0x4B40_0000));
    let n1 = _mm512_srai_epi32::<1>(ni);
    let n2 = _mm512_sub_epi32(ni, n1);
    let bias = _mm512_set1_epi32(127);
    let s1 = _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(n1, bias)));
    let s2 = _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(n2, bias)));
    _mm512_mul_ps(_mm512_mul_ps(p, s1), s2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_avx512_is_bitwise_the_scalar_exp() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            eprintln!("note: no AVX-512 on this CPU; exp_avx512 not exercised");
            return;
        }
        let mut x = -120.0f32;
        while x < 95.0 {
            let lanes: [f32; 16] = std::array::from_fn(|l| x + l as f32 * 0.00731);
            let mut out = [0.0f32; 16];
            // SAFETY: avx512f checked above; the arrays hold 16 floats.
            unsafe {
                use std::arch::x86_64::*;
                let v = exp_avx512(_mm512_loadu_ps(lanes.as_ptr()));
                _mm512_storeu_ps(out.as_mut_ptr(), v);
            }
            for l in 0..16 {
                assert_eq!(
                    out[l].to_bits(),
                    crate::simd::exp(lanes[l]).to_bits(),
                    "x = {}",
                    lanes[l]
                );
            }
            x += 0.117;
        }
    }
}
