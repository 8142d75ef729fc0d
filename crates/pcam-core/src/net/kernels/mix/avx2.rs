//! The AVX2 channel mix (x86-64 only), hand-written with `avx2` and `fma` intrinsics.

use super::{assert_mix_sizes, mix_columns};
use crate::net::state_dict::KERNEL_SIZE as J;

/// [`mix_features_body`](super::mix_features_body) with the 16 output channels in two registers,
/// four neighbours at a time (eight independent FMA chains hide the FMA latency; the 16×16 half of
/// `fc` is read from L1, as sixteen registers would not fit beside them).
#[target_feature(enable = "avx2,fma")]
/// # Safety
/// The CPU must support AVX2 and FMA. The pointer offsets stay inside the slices by the sizes
/// asserted on entry, in release builds too.
pub(crate) unsafe fn mix_features_avx2(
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
    // SAFETY: AVX2 and FMA enabled by the caller's check; all offsets are within the asserted
    // sizes.
    unsafe {
        let zero = _mm256_setzero_ps();
        let out_ptr = orows.as_mut_ptr();
        let w = wt.as_ptr().cast::<f32>();
        for (p, m) in ms.iter().enumerate() {
            // `mix_half(fc, m)`, lane by lane the same products and sums in the same order
            // (no FMA), so the same bits.
            let mut shared = [zero; 2];
            for (cc, col) in wm.iter().enumerate() {
                let mv = _mm256_set1_ps(m[cc]);
                for (h, s) in shared.iter_mut().enumerate() {
                    let prod = _mm256_mul_ps(mv, _mm256_loadu_ps(col.as_ptr().add(8 * h)));
                    *s = _mm256_add_ps(*s, prod);
                }
            }
            let base = p * k;
            let finish = |acc: [__m256; 2], kk: usize| {
                let at = (base + kk) * J;
                let acc = match dw {
                    Some(d) => {
                        let s = _mm256_set1_ps(*d.get_unchecked(base + kk));
                        [
                            _mm256_mul_ps(_mm256_max_ps(acc[0], zero), s),
                            _mm256_mul_ps(_mm256_max_ps(acc[1], zero), s),
                        ]
                    }
                    None => acc,
                };
                _mm256_storeu_ps(out_ptr.add(at), acc[0]);
                _mm256_storeu_ps(out_ptr.add(at + 8), acc[1]);
            };
            let mut kk = 0;
            while kk + 4 <= k {
                let h = hrows.as_ptr().add((base + kk) * J);
                let mut acc = [shared; 4];
                for cc in 0..J {
                    let wl = _mm256_loadu_ps(w.add(cc * J));
                    let wh = _mm256_loadu_ps(w.add(cc * J + 8));
                    for (n, a) in acc.iter_mut().enumerate() {
                        let hv = _mm256_set1_ps(*h.add(n * J + cc));
                        a[0] = _mm256_fmadd_ps(hv, wl, a[0]);
                        a[1] = _mm256_fmadd_ps(hv, wh, a[1]);
                    }
                }
                for (n, a) in acc.into_iter().enumerate() {
                    finish(a, kk + n);
                }
                kk += 4;
            }
            while kk < k {
                let h = hrows.as_ptr().add((base + kk) * J);
                let mut a = shared;
                for cc in 0..J {
                    let hv = _mm256_set1_ps(*h.add(cc));
                    a[0] = _mm256_fmadd_ps(hv, _mm256_loadu_ps(w.add(cc * J)), a[0]);
                    a[1] = _mm256_fmadd_ps(hv, _mm256_loadu_ps(w.add(cc * J + 8)), a[1]);
                }
                finish(a, kk);
                kk += 1;
            }
        }
    }
}
