//! The AVX-512 neighbourhood projection (x86-64 only), hand-written with `avx512f` intrinsics:
//! 16 kernel elements to a register. Its caller, `fkaconv`, calls it for `c_in` a multiple of 8
//! when [`level`](crate::net::kernels::level) returns `Avx512`.

use crate::net::state_dict::KERNEL_SIZE as J;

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
