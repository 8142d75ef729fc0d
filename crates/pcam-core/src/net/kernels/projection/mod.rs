//! The FKAConv neighbourhood projection `Z[i, c, :] = Σ_k X[nbr[i,k], c] · Wk[i, k, :]` (one block
//! of points): the portable body here, the hand-written AVX2 and AVX-512 versions in
//! [`avx2`] and [`avx512`] (x86-64 only). The caller (`fkaconv`) picks one by
//! [`level`](super::level); the bf16 projection on AMX tiles is [`super::bf16::amx::project`].

use crate::net::state_dict::KERNEL_SIZE as J;

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2;
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512;

/// The projection, portable: every point's row of `z` (`c_in · 16`) summed neighbour by
/// neighbour.
pub(crate) fn project_neighborhoods_body(
    z: &mut [f32],
    x: &[f32],
    c_in: usize,
    nbrs: &[u32],
    wk: &[f32],
    k: usize,
) {
    let width = c_in * J;
    z.fill(0.0);
    for (bi, zrow) in z.chunks_exact_mut(width).enumerate() {
        for kk in 0..k {
            let src = nbrs[bi * k + kk] as usize;
            let xrow = &x[src * c_in..(src + 1) * c_in];
            let w: &[f32; J] = wk[(bi * k + kk) * J..(bi * k + kk + 1) * J]
                .try_into()
                .expect("16");
            for (zc, &xv) in zrow.chunks_exact_mut(J).zip(xrow) {
                let zc: &mut [f32; J] = zc.try_into().expect("16");
                for j in 0..J {
                    zc[j] += xv * w[j];
                }
            }
        }
    }
}
