//! A vectorisable `e^x` for f32 ([`exp`], branch-free, for the portable bodies) and its 16-lane
//! AVX-512 version ([`exp_avx512`], x86-64 only), bitwise equal lane by lane.

/// `e^x` for f32, branch-free so that loops over it vectorise. Accurate to about 2 ulp over the
/// normal range; results below 2⁻¹²⁶ are produced as denormals (two-step scaling), down to 0
/// below ≈ −103.97, like `expf`. Not for NaN inputs.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    const ROUND: f32 = 12_582_912.0; // 1.5 · 2^23
    let x = x.clamp(-104.0, 88.72);
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    // e^r on |r| ≤ ln2/2: degree-6 Taylor/minimax-like polynomial (Horner).
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67 + r * (0.041_666_88 + r * (0.008_333_36 + r * 0.001_388_89)))));
    let ni = (t.to_bits() as i32).wrapping_sub(0x4B40_0000);
    // 2^n as two factors so that n down to −150 gives a denormal instead of garbage.
    let n1 = ni >> 1;
    let n2 = ni - n1;
    let s1 = f32::from_bits(((n1 + 127) as u32) << 23);
    let s2 = f32::from_bits(((n2 + 127) as u32) << 23);
    p * s1 * s2
}

/// [`exp`] on 16 lanes with AVX-512: the same operations in the same order (no fused
/// multiply-adds), so every lane is bitwise equal to the scalar function.
#[cfg(target_arch = "x86_64")]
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
    fn exp_matches_std_over_the_range() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let a = exp(x) as f64;
            let b = (x as f64).exp();
            worst = worst.max(((a - b) / b).abs());
            x += 0.0137;
        }
        assert!(worst < 4e-7, "relative error {worst:e}");
    }

    #[test]
    fn exp_gives_denormals_and_zero_like_expf() {
        for x in [-88.0f32, -95.0, -100.0, -103.0] {
            let a = exp(x);
            let b = x.exp();
            assert!(a > 0.0 && a < f32::MIN_POSITIVE, "exp({x}) = {a:e}");
            // Denormals have absolute resolution 2^-149.
            assert!(
                ((a - b).abs() as f64) <= 2.0 * 1.4e-45 + 1e-6 * b as f64,
                "{x}: {a:e} vs {b:e}"
            );
        }
        assert_eq!(exp(-110.0), 0.0);
        assert_eq!(exp(0.0), 1.0);
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn exp_avx512_is_bitwise_the_scalar_exp() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            crate::absent::absent(
                "avx512",
                "this CPU has no AVX-512F: exp_avx512 not exercised",
            );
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
                    exp(lanes[l]).to_bits(),
                    "x = {}",
                    lanes[l]
                );
            }
            x += 0.117;
        }
    }
}
