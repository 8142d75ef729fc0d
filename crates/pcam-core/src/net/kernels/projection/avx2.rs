//! The AVX2 kernels (x86-64 only): the hot loops that are hand-written with `avx2` and `fma`
//! intrinsics rather than instantiated from a portable body by `dispatch!`.
//!
//! - [`project_avx2`]: the neighbourhood projection `Z = Σ_k X[nbr] · Wk` of FKAConv, the 16
//!   kernel elements in two registers (its caller is `fkaconv::project_neighborhoods`, for `c_in`
//!   a multiple of 8);
//! - [`mix_features_avx2`]: the 32→16 channel mix of the alignment MLP
//!   (`fkaconv::mix_features`).
//!
//! Each caller calls its kernel only when [`level`](super::level) returns
//! [`Level::Avx2`](super::Level::Avx2): the CPU has `avx2` and `fma` but not `avx512f` (which
//! takes the kernel of [`avx512`](super::avx512) instead), or `PCAM_SIMD=avx2` caps it there;
//! otherwise it runs its portable code, which stays next to it.

use crate::fkaconv::KERNEL_SIZE as J;

#[target_feature(enable = "avx2,fma")]
/// # Safety
/// The CPU must support AVX2 and FMA. Every other requirement (slice sizes, `c_in` a multiple of
/// 8, each neighbour row inside `x`) is asserted on entry, in release builds too.
pub(crate) unsafe fn project_avx2(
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
            for c0 in (0..c_in).step_by(4) {
                let mut lo = [_mm256_setzero_ps(); 4];
                let mut hi = [_mm256_setzero_ps(); 4];
                for kk in 0..k {
                    let wl = _mm256_loadu_ps(wrow.add(kk * J));
                    let wh = _mm256_loadu_ps(wrow.add(kk * J + 8));
                    let xr = x.as_ptr().add(*nrow.add(kk) as usize * c_in + c0);
                    for c in 0..4 {
                        let xv = _mm256_set1_ps(*xr.add(c));
                        lo[c] = _mm256_fmadd_ps(xv, wl, lo[c]);
                        hi[c] = _mm256_fmadd_ps(xv, wh, hi[c]);
                    }
                }
                for c in 0..4 {
                    _mm256_storeu_ps(zrow.add((c0 + c) * J), lo[c]);
                    _mm256_storeu_ps(zrow.add((c0 + c) * J + 8), hi[c]);
                }
            }
        }
    }
}

/// `fkaconv::mix_features_body` with the 16 output channels in two registers, four neighbours
/// at a time (eight independent FMA chains hide the FMA latency; the 16×16 half of `fc` is read
/// from L1, as sixteen registers would not fit beside them).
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
    let (wt, wm) = crate::fkaconv::mix_columns(fc);
    crate::fkaconv::assert_mix_sizes(orows, hrows, ms, dw, k);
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
