//! The AVX-512 channel mix (x86-64 only), hand-written with `avx512f` intrinsics.

use super::{assert_mix_sizes, mix_columns};
use crate::net::state_dict::KERNEL_SIZE as J;

/// [`mix_features_body`](super::mix_features_body) with the 16 output channels in one register and
/// the 16×16 half of `fc` held in sixteen registers.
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
    let (wt, wm) = mix_columns(fc);
    assert_mix_sizes(orows, hrows, ms, dw, k);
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
