//! One soft match of the combined attention, `Σ_j exp(Λ_j) q_j / Σ_j exp(Λ_j)` over a row of
//! scores: the portable body (instantiated for every level by `dispatch!`), its exact path and
//! the lane reductions every version shares here; the hand-written AVX-512 version in
//! [`avx512`] (x86-64 only). The caller (`attention`) picks one by [`level`](super::level).

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512;

/// The softmax temperature `s` of PCAM.
pub const TEMPERATURE: f32 = 0.03;

/// The maximum of `values` (no NaN), taken in 16 independent lanes so that the loop vectorises
/// (a single running maximum is a loop-carried dependency that stays scalar); the maximum does
/// not depend on the order, so the result is the plain one.
#[inline(always)]
pub(crate) fn max_16_lanes(values: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; 16];
    let mut chunks = values.chunks_exact(16);
    for ch in &mut chunks {
        for (lane, &v) in lanes.iter_mut().zip(ch) {
            *lane = if v > *lane { v } else { *lane };
        }
    }
    let mut max = f32::NEG_INFINITY;
    for &v in chunks.remainder().iter().chain(lanes.iter()) {
        max = if v > max { v } else { max };
    }
    max
}

/// One soft match: `Σ_j exp(Λ_j) q_j / max(Σ_j exp(Λ_j), 1e-12)` with `Λ_j = t_j / s − lse`,
/// unstabilised as in the released code.
///
/// float32 `exp` goes denormal below −87.3, and denormal arithmetic is ~100× slower on x86. When
/// the row's maximum is above −50, every entry below −87.3 is smaller than the row sum by more
/// than e⁻³⁷ and contributes under 1e-12 relative in all: they are skipped, which is exact at
/// float32 precision. Rows whose maximum is below −50 (where the denormals carry the result) take
/// an exact path: each `exp` rounded to a float32 (denormal included), summed in float64.
#[inline(always)]
pub(crate) fn soft_match_body(
    scores: &[f32],
    lse: f32,
    tx: &[f32],
    ty: &[f32],
    tz: &[f32],
) -> [f32; 3] {
    // v ↦ v / s − lse is monotonic under rounding, so the maximum of Λ is that of the scores.
    let max = max_16_lanes(scores) / TEMPERATURE - lse;
    if max < -50.0 {
        return soft_match_exact(scores, lse, tx, ty, tz);
    }
    let mut sums = [[0.0f32; 16]; 4];
    let m = scores.len();
    let full = m - m % 16;
    for b in (0..full).step_by(16) {
        let mut e = [0.0f32; 16];
        for l in 0..16 {
            let x = scores[b + l] / TEMPERATURE - lse;
            // clamped so that skipped lanes never compute a (slow) denormal
            let v = super::exp::exp(if x > -87.0 { x } else { -87.0 });
            e[l] = if x > -87.0 { v } else { 0.0 };
        }
        for l in 0..16 {
            sums[0][l] += e[l];
            sums[1][l] += e[l] * tx[b + l];
            sums[2][l] += e[l] * ty[b + l];
            sums[3][l] += e[l] * tz[b + l];
        }
    }
    soft_match_finish(&sums, full, scores, lse, tx, ty, tz)
}

/// The tail (`full..`) in float64 and the lane sums of the 16-lane blocks, in a fixed order.
#[inline(always)]
pub(crate) fn soft_match_finish(
    sums: &[[f32; 16]; 4],
    full: usize,
    scores: &[f32],
    lse: f32,
    tx: &[f32],
    ty: &[f32],
    tz: &[f32],
) -> [f32; 3] {
    let mut tail = [0.0f64; 4];
    for j in full..scores.len() {
        let x = scores[j] / TEMPERATURE - lse;
        let e = if x > -87.0 {
            super::exp::exp(x) as f64
        } else {
            0.0
        };
        tail[0] += e;
        tail[1] += e * tx[j] as f64;
        tail[2] += e * ty[j] as f64;
        tail[3] += e * tz[j] as f64;
    }
    let total = |a: &[f32; 16], t: f64| a.iter().map(|&v| v as f64).sum::<f64>() + t;
    let denom = total(&sums[0], tail[0]).max(1e-12);
    [
        (total(&sums[1], tail[1]) / denom) as f32,
        (total(&sums[2], tail[2]) / denom) as f32,
        (total(&sums[3], tail[3]) / denom) as f32,
    ]
}

/// The exact path of a soft match (see [`soft_match_body`]): every `exp` in float64, rounded to
/// a float32 (denormal included), summed in float64.
#[cold]
pub(crate) fn soft_match_exact(
    scores: &[f32],
    lse: f32,
    tx: &[f32],
    ty: &[f32],
    tz: &[f32],
) -> [f32; 3] {
    let mut acc = [0.0f64; 4];
    for (j, &v) in scores.iter().enumerate() {
        let e = ((v / TEMPERATURE - lse) as f64).exp() as f32 as f64;
        acc[0] += e;
        acc[1] += e * tx[j] as f64;
        acc[2] += e * ty[j] as f64;
        acc[3] += e * tz[j] as f64;
    }
    let denom = acc[0].max(1e-12);
    [
        (acc[1] / denom) as f32,
        (acc[2] / denom) as f32,
        (acc[3] / denom) as f32,
    ]
}
super::dispatch!(soft_match_vectorised, soft_match_body, (scores: &[f32], lse: f32, tx: &[f32], ty: &[f32], tz: &[f32]) -> [f32; 3]);
