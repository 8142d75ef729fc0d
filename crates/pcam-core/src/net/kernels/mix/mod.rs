//! The 32→16 channel mix of FKAConv's alignment MLP: the portable body and the helpers every
//! version shares here, the hand-written AVX2 and AVX-512 versions in [`avx2`] and [`avx512`]
//! (x86-64 only). The caller (`fkaconv`) picks one by [`level`](super::level).

use crate::net::state_dict::KERNEL_SIZE as J;

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2;
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512;

/// `out[i,k,:] = fc[:, :16] · h[i,k,:] + fc[:, 16:] · m[i]`, then for the last layer of the MLP
/// `relu(·) · dw[i,k]`.
pub(crate) fn mix_features_body(
    orows: &mut [f32],
    hrows: &[f32],
    ms: &[[f32; J]],
    fc: &[[f32; 2 * J]; J],
    dw: Option<&[f32]>,
    k: usize,
) {
    // Transposed so that the inner loop runs over 16 contiguous output channels.
    let (wt, _) = mix_columns(fc);
    for (p, m) in ms.iter().enumerate() {
        let shared = mix_half(fc, m);
        for kk in 0..k {
            let at = (p * k + kk) * J;
            let hin: &[f32; J] = hrows[at..at + J].try_into().expect("16");
            let mut acc = shared;
            for cc in 0..J {
                let hv = hin[cc];
                for c in 0..J {
                    acc[c] += wt[cc][c] * hv;
                }
            }
            let o: &mut [f32; J] = (&mut orows[at..at + J]).try_into().expect("16");
            match dw {
                Some(d) => {
                    let d = d[p * k + kk];
                    for c in 0..J {
                        o[c] = acc[c].max(0.0) * d;
                    }
                }
                None => *o = acc,
            }
        }
    }
}

/// The two halves of a 32→16 mix `fc` transposed, `[cc][c] = fc[c][cc]` and
/// `[cc][c] = fc[c][16 + cc]`: column by column, 16 output channels contiguous (the mix kernels'
/// layout).
pub(crate) fn mix_columns(fc: &[[f32; 2 * J]; J]) -> ([[f32; J]; J], [[f32; J]; J]) {
    let mut features = [[0.0f32; J]; J];
    let mut pooled = [[0.0f32; J]; J];
    for c in 0..J {
        for cc in 0..J {
            features[cc][c] = fc[c][cc];
            pooled[cc][c] = fc[c][J + cc];
        }
    }
    (features, pooled)
}

/// The sizes every mix kernel reads and writes: `ms.len()` points of `k` neighbours.
pub(crate) fn assert_mix_sizes(
    orows: &[f32],
    hrows: &[f32],
    ms: &[[f32; J]],
    dw: Option<&[f32]>,
    k: usize,
) {
    assert!(orows.len() >= ms.len() * k * J && hrows.len() >= ms.len() * k * J);
    if let Some(d) = dw {
        assert!(d.len() >= ms.len() * k);
    }
}

/// The contribution of the per-point max-pooled half of `[H, m]` to a 32→16 channel mix.
fn mix_half(fc: &[[f32; 2 * J]; J], m: &[f32; J]) -> [f32; J] {
    let mut out = [0.0f32; J];
    for c in 0..J {
        let mut acc = 0.0f32;
        for cc in 0..J {
            acc += fc[c][J + cc] * m[cc];
        }
        out[c] = acc;
    }
    out
}
