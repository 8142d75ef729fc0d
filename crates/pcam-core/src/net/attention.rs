//! Cross-attention between the clouds (spec §6), computed blockwise: score tiles of a few rows
//! against the whole other cloud are formed, reduced and dropped, so memory grows with N + M and
//! no N×M matrix is ever held.

use crate::net::gemm::{
    PackedBf16, Precision, matmul_a_b, matmul_a_bt, matmul_a_bt_bf16, matmul_at_b_add,
    transpose_into,
};
use crate::net::kernels::soft_match::{max_16_lanes, soft_match_vectorised};
use rayon::prelude::*;

pub use crate::net::kernels::soft_match::TEMPERATURE;

/// Rows of a score tile.
const ROW_BLOCK: usize = 128;
/// Independent column-softmax accumulators per layer (each `M × C`), merged in order.
const COLUMN_WORKERS: usize = 8;

/// How the combined attention becomes one match per source point.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MatchMap {
    /// Weighted mean of the target points under `exp(Λ)` row-normalised (released semantics,
    /// 1e-12 floor on the row sum, no max-subtraction).
    #[default]
    Soft,
    /// The target point of largest `Λ` (first index on ties).
    Sparse,
}

impl MatchMap {
    /// Both maps, in the order of the help.
    pub const ALL: [MatchMap; 2] = [MatchMap::Soft, MatchMap::Sparse];

    /// The name users give (and the metadata's): `soft` or `sparse`.
    pub fn name(self) -> &'static str {
        match self {
            MatchMap::Soft => "soft",
            MatchMap::Sparse => "sparse",
        }
    }

    /// What the map does, in a line (the command's help).
    pub fn description(self) -> &'static str {
        match self {
            MatchMap::Soft => {
                "each source point's match is the mean of the target points weighted by its attention row (the released semantics)"
            }
            MatchMap::Sparse => {
                "each source point's match is the target point of its largest attention"
            }
        }
    }
}

impl std::str::FromStr for MatchMap {
    type Err = crate::error::PcamError;
    fn from_str(s: &str) -> crate::error::Result<Self> {
        crate::error::parse_named("map", "map", s, &MatchMap::ALL, MatchMap::name)
    }
}

impl std::fmt::Display for MatchMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// One layer's attention, reduced to per-point quantities.
pub struct LayerAttention {
    /// The channels `C` of the layer's encoder output.
    pub channels: usize,
    /// `Ê_P`, unit rows (`N × C`).
    pub normalized_source: Vec<f32>,
    /// `Ê_Q`, unit rows (`M × C`).
    pub normalized_target: Vec<f32>,
    /// `log Σ_j exp(S_ij)`: the row log-normaliser, so `LA_row = S − row_lse`.
    pub row_lse: Vec<f32>,
    /// `(X_P, X_Q)` when requested.
    pub exchanged: Option<(Vec<f32>, Vec<f32>)>,
}

/// `F.normalize(e, p=2, dim=channels)`: rows divided by `max(‖row‖, 1e-12)`.
fn normalize_rows(e: &[f32], c: usize) -> Vec<f32> {
    let mut out = e.to_vec();
    out.par_chunks_mut(c).for_each(|row| {
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        for v in row.iter_mut() {
            *v /= norm;
        }
    });
    out
}

/// Cosine scores, log-softmaxes and (optionally) the feature exchange of one layer.
pub fn cross_attention(e_p: &[f32], e_q: &[f32], c: usize, exchange: bool) -> LayerAttention {
    cross_attention_with(e_p, e_q, c, exchange, Precision::F32)
}

/// The target's factors of the row-direction products, rounded to bf16 and packed once per
/// layer: `Q̂` for the score tiles `S = P̂ Q̂ᵀ`, and `E_Q` for the exchange `X_P = softmax(S) E_Q`.
struct PackedTarget {
    q_hat: PackedBf16,
    e_q: Option<PackedBf16>,
}

impl PackedTarget {
    fn new(q_hat: &[f32], e_q: Option<&[f32]>, c: usize, precision: Precision) -> Option<Self> {
        let m = q_hat.len() / c;
        (precision == Precision::Bf16).then(|| PackedTarget {
            q_hat: PackedBf16::new(q_hat, m, c),
            e_q: e_q.map(|e| PackedBf16::from_transposed(e, c, m)),
        })
    }
}

/// `s (rows×m) = p̂_rows · q̂ᵀ`: in float32, or in bf16 against the packed `Q̂`.
fn score_tile(
    s: &mut [f32],
    p_rows: &[f32],
    q_hat: &[f32],
    c: usize,
    packed: Option<&PackedTarget>,
    pairs: &mut Vec<u32>,
) {
    let rows = p_rows.len() / c;
    match packed {
        Some(t) => matmul_a_bt_bf16(s, p_rows, &t.q_hat, rows, pairs),
        None => matmul_a_bt(s, p_rows, q_hat, rows, q_hat.len() / c, c),
    }
}

/// [`cross_attention`] with the three products of each score tile (the scores, the row and the
/// column exchange) at `precision` (bf16: both factors rounded, float32 accumulation); the
/// normalisation, the softmaxes and their sums stay float32.
/// [`Precision::Bf16`] panics where [`crate::net::gemm::bf16_available`] is false.
pub fn cross_attention_with(
    e_p: &[f32],
    e_q: &[f32],
    c: usize,
    exchange: bool,
    precision: Precision,
) -> LayerAttention {
    let np = normalize_rows(e_p, c);
    let nq = normalize_rows(e_q, c);
    let packed = PackedTarget::new(&nq, exchange.then_some(e_q), c, precision);
    let (row_lse, exchanged) = if exchange {
        let (lse, x_p, x_q) = attend_both(&np, &nq, e_p, e_q, c, packed.as_ref());
        (lse, Some((x_p, x_q)))
    } else {
        (row_lse(&np, &nq, c, packed.as_ref()), None)
    };
    LayerAttention {
        channels: c,
        normalized_source: np,
        normalized_target: nq,
        row_lse,
        exchanged,
    }
}

/// Running column softmax state of one worker: per column the running max, the sum of
/// `exp(S_ij − max_j)` and the exchange accumulator `Σ_i exp(S_ij − max_j) E_P[i]`, held
/// transposed (`C × M`: its tile product then reads the tile's `F` as it lies).
struct ColumnState {
    max: Vec<f32>,
    sum: Vec<f32>,
    acc: Vec<f32>,
}

impl ColumnState {
    fn new(m: usize, c: usize) -> Self {
        ColumnState {
            max: vec![f32::NEG_INFINITY; m],
            sum: vec![0.0; m],
            acc: vec![0.0; m * c],
        }
    }

    /// Combine two partial column softmaxes (log-sum-exp merge).
    fn merge(mut self, other: ColumnState) -> Self {
        let m = self.max.len();
        let mut scale_self = vec![0.0f32; m];
        let mut scale_other = vec![0.0f32; m];
        for j in 0..m {
            let mx = self.max[j].max(other.max[j]);
            if mx == f32::NEG_INFINITY {
                // Both empty: the accumulators are zero either way.
                continue;
            }
            scale_self[j] = (self.max[j] - mx).exp();
            scale_other[j] = (other.max[j] - mx).exp();
            self.max[j] = mx;
            self.sum[j] = self.sum[j] * scale_self[j] + other.sum[j] * scale_other[j];
        }
        for (xr, yr) in self.acc.chunks_exact_mut(m).zip(other.acc.chunks_exact(m)) {
            for (((x, y), a), b) in xr.iter_mut().zip(yr).zip(&scale_self).zip(&scale_other) {
                *x = *x * a + *y * b;
            }
        }
        self
    }
}

/// Both directions of one layer from one score tile per block of source rows: the row softmax
/// gives `lse` and `X_P` directly; the column softmax is accumulated online (running max with
/// rescaling), so `S` is formed once instead of twice. Returns `(lse, X_P, X_Q)`.
fn attend_both(
    p_hat: &[f32],
    q_hat: &[f32],
    e_p: &[f32],
    e_q: &[f32],
    c: usize,
    packed: Option<&PackedTarget>,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let n = p_hat.len() / c;
    let m = q_hat.len() / c;
    let mut lse = vec![0.0f32; n];
    let mut x_p = vec![0.0f32; n * c];
    // A fixed split (not the thread count) and an in-order merge keep the result independent of
    // the number of threads.
    let tiles = n.div_ceil(ROW_BLOCK);
    let tiles_per_worker = tiles.div_ceil(COLUMN_WORKERS).max(1);
    let rows_per_worker = tiles_per_worker * ROW_BLOCK;
    let columns = lse
        .par_chunks_mut(rows_per_worker)
        .zip(x_p.par_chunks_mut(rows_per_worker * c))
        .enumerate()
        .map(|(w, (lse_w, x_w))| {
            let mut state = ColumnState::new(m, c);
            let mut s = vec![0.0f32; ROW_BLOCK * m];
            let mut f = vec![0.0f32; ROW_BLOCK * m];
            let mut tile_max = vec![0.0f32; m];
            let mut pairs = Vec::new();
            let mut column = ColumnScratch::default();
            for (t, (lse_t, x_t)) in lse_w
                .chunks_mut(ROW_BLOCK)
                .zip(x_w.chunks_mut(ROW_BLOCK * c))
                .enumerate()
            {
                let rows = lse_t.len();
                let i0 = w * rows_per_worker + t * ROW_BLOCK;
                let s = &mut s[..rows * m];
                let f = &mut f[..rows * m];
                score_tile(
                    s,
                    &p_hat[i0 * c..(i0 + rows) * c],
                    q_hat,
                    c,
                    packed,
                    &mut pairs,
                );
                column_tile(
                    s,
                    f,
                    &mut tile_max,
                    &mut state.max,
                    &mut state.sum,
                    &mut state.acc,
                );
                let e_rows = &e_p[i0 * c..(i0 + rows) * c];
                match packed {
                    Some(_) => column_exchange_bf16(&mut state.acc, f, e_rows, rows, &mut column),
                    None => matmul_at_b_add(&mut state.acc, e_rows, f, c, m, rows),
                }
                let mut inv_sum = [0.0f32; ROW_BLOCK];
                softmax_scaled_rows(s, lse_t, &mut inv_sum[..rows], m);
                match packed.and_then(|t| t.e_q.as_ref()) {
                    Some(b) => matmul_a_bt_bf16(x_t, s, b, rows, &mut pairs),
                    None => matmul_a_b(x_t, s, e_q, rows, c, m),
                }
                for (row, &inv) in x_t.chunks_exact_mut(c).zip(&inv_sum) {
                    for v in row.iter_mut() {
                        *v *= inv;
                    }
                }
            }
            state
        })
        .collect::<Vec<_>>()
        .into_iter()
        .reduce(|a, b| a.merge(b))
        .unwrap_or_else(|| ColumnState::new(m, c));
    let mut x_q = vec![0.0f32; m * c];
    for (j, (row, &sum)) in x_q.chunks_exact_mut(c).zip(&columns.sum).enumerate() {
        let inv = 1.0 / sum;
        for (cc, v) in row.iter_mut().enumerate() {
            *v = columns.acc[cc * m + j] * inv;
        }
    }
    (lse, x_p, x_q)
}

/// Buffers of [`column_exchange_bf16`], kept by a worker across its tiles.
#[derive(Default)]
struct ColumnScratch {
    e_t: Vec<f32>,
    product: Vec<f32>,
    pairs: Vec<u32>,
}

/// `acc (C×M) += E_rowsᵀ · F` in bf16 (both factors rounded, float32 sums): `F` (rows × M) is
/// packed as it lies, `E_rows` (rows × C) transposed.
fn column_exchange_bf16(
    acc: &mut [f32],
    f: &[f32],
    e_rows: &[f32],
    rows: usize,
    scratch: &mut ColumnScratch,
) {
    let m = f.len() / rows;
    let c = e_rows.len() / rows;
    let packed = PackedBf16::from_transposed(f, m, rows);
    transpose_into(&mut scratch.e_t, e_rows, rows, c);
    scratch.product.resize(c * m, 0.0);
    matmul_a_bt_bf16(
        &mut scratch.product,
        &scratch.e_t,
        &packed,
        c,
        &mut scratch.pairs,
    );
    for (a, p) in acc.iter_mut().zip(&scratch.product) {
        *a += p;
    }
}

/// One tile of the online column softmax: `S ← S / s`; per column the tile maximum raises the
/// running maximum (rescaling the running sum and the `C × M` accumulator), and
/// `F = exp(S − max)` is left in `f` for the accumulator's GEMM.
#[inline(always)]
fn column_tile_body(
    s: &mut [f32],
    f: &mut [f32],
    tile_max: &mut [f32],
    max: &mut [f32],
    sum: &mut [f32],
    acc: &mut [f32],
) {
    let m = max.len();
    tile_max.fill(f32::NEG_INFINITY);
    for srow in s.chunks_exact_mut(m) {
        for (v, t) in srow.iter_mut().zip(tile_max.iter_mut()) {
            *v /= TEMPERATURE;
            *t = if *v > *t { *v } else { *t };
        }
    }
    // tile_max becomes each column's rescaling factor (1 where the maximum held).
    let mut rescaled = false;
    for j in 0..m {
        let new_max = if tile_max[j] > max[j] {
            tile_max[j]
        } else {
            max[j]
        };
        if new_max > max[j] {
            let scale = crate::net::kernels::exp::exp(max[j] - new_max);
            sum[j] *= scale;
            tile_max[j] = scale;
            max[j] = new_max;
            rescaled = true;
        } else {
            tile_max[j] = 1.0;
        }
    }
    if rescaled {
        for row in acc.chunks_exact_mut(m) {
            for (v, &scale) in row.iter_mut().zip(tile_max.iter()) {
                *v *= scale;
            }
        }
    }
    for (srow, frow) in s.chunks_exact(m).zip(f.chunks_exact_mut(m)) {
        for ((v, o), (mx, sm)) in srow
            .iter()
            .zip(frow.iter_mut())
            .zip(max.iter().zip(sum.iter_mut()))
        {
            let e = crate::net::kernels::exp::exp(*v - *mx);
            *o = e;
            *sm += e;
        }
    }
}
crate::net::kernels::dispatch!(column_tile, column_tile_body, (s: &mut [f32], f: &mut [f32], tile_max: &mut [f32], max: &mut [f32], sum: &mut [f32], acc: &mut [f32]));

/// Row-wise `S ← exp(S − max_j S)` in place on scores already divided by the temperature, with
/// `lse[r] = log Σ_j exp(S_rj)` and `inv_sum[r]` the reciprocal row sum (the exchange is
/// normalised after its GEMM).
#[inline(always)]
fn softmax_scaled_rows_body(s: &mut [f32], lse: &mut [f32], inv_sum: &mut [f32], m: usize) {
    for (r, srow) in s.chunks_exact_mut(m).enumerate() {
        let max = max_16_lanes(srow);
        let mut acc = [0.0f32; 16];
        let mut chunks = srow.chunks_exact_mut(16);
        for ch in &mut chunks {
            for (a, v) in acc.iter_mut().zip(ch.iter_mut()) {
                let e = crate::net::kernels::exp::exp(*v - max);
                *v = e;
                *a += e;
            }
        }
        let mut sum = 0.0f32;
        for v in chunks.into_remainder() {
            let e = crate::net::kernels::exp::exp(*v - max);
            *v = e;
            sum += e;
        }
        sum += acc.iter().sum::<f32>();
        lse[r] = max + sum.ln();
        inv_sum[r] = 1.0 / sum;
    }
}
crate::net::kernels::dispatch!(softmax_scaled_rows, softmax_scaled_rows_body, (s: &mut [f32], lse: &mut [f32], inv_sum: &mut [f32], m: usize));

/// For each row `i` of `a`: `lse_i = log Σ_j exp(S_ij)` with `S = â b̂ᵀ / s` (the last layer,
/// whose exchange is never used).
fn row_lse(a_hat: &[f32], b_hat: &[f32], c: usize, packed: Option<&PackedTarget>) -> Vec<f32> {
    let na = a_hat.len() / c;
    let nb = b_hat.len() / c;
    let mut lse = vec![0.0f32; na];
    lse.par_chunks_mut(ROW_BLOCK).enumerate().for_each_init(
        || (vec![0.0f32; ROW_BLOCK * nb], Vec::new()),
        |(s, pairs), (blk, lse_blk)| {
            let rows = lse_blk.len();
            let i0 = blk * ROW_BLOCK;
            let s = &mut s[..rows * nb];
            score_tile(s, &a_hat[i0 * c..(i0 + rows) * c], b_hat, c, packed, pairs);
            for v in s.iter_mut() {
                *v /= TEMPERATURE;
            }
            let mut inv_sum = [0.0f32; ROW_BLOCK];
            softmax_scaled_rows(s, lse_blk, &mut inv_sum[..rows], nb);
        },
    );
    lse
}

/// One soft match (see [`soft_match_body`](crate::net::kernels::soft_match::soft_match_body)),
/// AVX-512 where the CPU has it.
fn soft_match(scores: &[f32], lse: f32, tx: &[f32], ty: &[f32], tz: &[f32]) -> [f32; 3] {
    #[cfg(target_arch = "x86_64")]
    if crate::net::kernels::level() == crate::net::kernels::Level::Avx512 {
        // SAFETY: avx512f checked at run time by `level`.
        return unsafe {
            crate::net::kernels::soft_match::avx512::soft_match_avx512(scores, lse, tx, ty, tz)
        };
    }
    soft_match_vectorised(scores, lse, tx, ty, tz)
}

/// `Λ = Σ_ℓ LA_row(ℓ)`, kept factorised: `Λ_ij = (Σ_ℓ Ê^ℓ_P[i]·Ê^ℓ_Q[j]) / s − Σ_ℓ lse^ℓ_i`. The
/// concatenated unit features of all layers turn the sum of six score matrices into one product.
pub struct CombinedAttention {
    num_source: usize,
    num_target: usize,
    width: usize,
    source_features: Vec<Vec<f32>>,
    target_features: Vec<Vec<f32>>,
    widths: Vec<usize>,
    lse_sum: Vec<f32>,
}

impl CombinedAttention {
    /// An empty combination for `num_source` × `num_target` points; layers are added by
    /// [`CombinedAttention::push_layer`].
    pub fn new(num_source: usize, num_target: usize) -> Self {
        CombinedAttention {
            num_source,
            num_target,
            width: 0,
            source_features: Vec::new(),
            target_features: Vec::new(),
            widths: Vec::new(),
            lse_sum: vec![0.0; num_source],
        }
    }

    /// Keep a layer's unit features and row normalisers (moved out of `layer`, whose exchanged
    /// features stay for the next encoder).
    pub fn push_layer(&mut self, layer: &mut LayerAttention) {
        for (s, l) in self.lse_sum.iter_mut().zip(&layer.row_lse) {
            *s += l;
        }
        self.source_features
            .push(std::mem::take(&mut layer.normalized_source));
        self.target_features
            .push(std::mem::take(&mut layer.normalized_target));
        self.widths.push(layer.channels);
        self.width += layer.channels;
    }

    fn concatenated(&self, parts: &[Vec<f32>], n: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(n * self.width);
        for i in 0..n {
            for (p, &w) in parts.iter().zip(&self.widths) {
                out.extend_from_slice(&p[i * w..(i + 1) * w]);
            }
        }
        out
    }

    /// Rows `rows` of Λ (`rows.len() × M`), for diagnostics and tests.
    pub fn log_attention_rows(&self, rows: &[usize]) -> Vec<f32> {
        let d = self.width;
        let p = self.concatenated(&self.source_features, self.num_source);
        let q = self.concatenated(&self.target_features, self.num_target);
        let a: Vec<f32> = rows
            .iter()
            .flat_map(|&i| p[i * d..(i + 1) * d].iter().copied())
            .collect();
        let mut out = vec![0.0f32; rows.len() * self.num_target];
        matmul_a_bt(&mut out, &a, &q, rows.len(), self.num_target, d);
        for (r, row) in out.chunks_exact_mut(self.num_target).enumerate() {
            let lse = self.lse_sum[rows[r]];
            for v in row.iter_mut() {
                *v = *v / TEMPERATURE - lse;
            }
        }
        out
    }

    /// The matched point `m_Q(p_i)` of every source point, and for the sparse map its index.
    pub fn matches(&self, target: &[[f32; 3]], map: MatchMap) -> (Vec<[f32; 3]>, Option<Vec<u32>>) {
        self.matches_with(target, map, Precision::F32)
    }

    /// [`CombinedAttention::matches`] with the score tiles of Λ at `precision`.
    pub fn matches_with(
        &self,
        target: &[[f32; 3]],
        map: MatchMap,
        precision: Precision,
    ) -> (Vec<[f32; 3]>, Option<Vec<u32>>) {
        let d = self.width;
        let m = self.num_target;
        let p = self.concatenated(&self.source_features, self.num_source);
        let q = self.concatenated(&self.target_features, self.num_target);
        let packed = PackedTarget::new(&q, None, d, precision);
        let mut matched = vec![[0.0f32; 3]; self.num_source];
        let mut argmax = vec![0u32; self.num_source];
        let tx: Vec<f32> = target.iter().map(|t| t[0]).collect();
        let ty: Vec<f32> = target.iter().map(|t| t[1]).collect();
        let tz: Vec<f32> = target.iter().map(|t| t[2]).collect();
        matched
            .par_chunks_mut(ROW_BLOCK)
            .zip(argmax.par_chunks_mut(ROW_BLOCK))
            .enumerate()
            .for_each_init(
                || (vec![0.0f32; ROW_BLOCK * m], Vec::new()),
                |(s, pairs), (blk, (mb, ab))| {
                    let rows = mb.len();
                    let i0 = blk * ROW_BLOCK;
                    let s = &mut s[..rows * m];
                    score_tile(
                        s,
                        &p[i0 * d..(i0 + rows) * d],
                        &q,
                        d,
                        packed.as_ref(),
                        pairs,
                    );
                    for (r, srow) in s.chunks_exact(m).enumerate() {
                        let lse = self.lse_sum[i0 + r];
                        match map {
                            MatchMap::Soft => {
                                mb[r] = soft_match(srow, lse, &tx, &ty, &tz);
                            }
                            MatchMap::Sparse => {
                                let mut best = 0usize;
                                let mut best_v = f32::NEG_INFINITY;
                                for (j, &v) in srow.iter().enumerate() {
                                    let l = v / TEMPERATURE - lse;
                                    if l > best_v {
                                        best_v = l;
                                        best = j;
                                    }
                                }
                                ab[r] = best as u32;
                                mb[r] = target[best];
                            }
                        }
                    }
                },
            );
        match map {
            MatchMap::Soft => (matched, None),
            MatchMap::Sparse => (matched, Some(argmax)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::kernels::soft_match::soft_match_body;

    fn layer(np: Vec<f32>, nq: Vec<f32>, lse: Vec<f32>) -> LayerAttention {
        LayerAttention {
            channels: 2,
            normalized_source: np,
            normalized_target: nq,
            row_lse: lse,
            exchanged: None,
        }
    }

    #[test]
    fn vanishing_rows_follow_the_released_floor() {
        // Two source rows; Λ_ij = cos/0.03 − lse_i. Row 0 has a normal mass, row 1 is pushed so
        // low that Σ_j exp(Λ_1j) < 1e-12: its match is scaled towards the origin, as in torch.
        let np = vec![1.0, 0.0, 0.0, 1.0];
        let nq = vec![1.0, 0.0, 0.0, 1.0, 0.6, 0.8];
        let target = [[1.0f32, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]];
        let mut comb = CombinedAttention::new(2, 3);
        comb.push_layer(&mut layer(np, nq, vec![0.0, 70.0]));
        let lam = comb.log_attention_rows(&[0, 1]);
        let (matched, _) = comb.matches(&target, MatchMap::Soft);
        for (i, row) in lam.chunks_exact(3).enumerate() {
            let e: Vec<f64> = row.iter().map(|&v| (v as f64).exp()).collect();
            let sum: f64 = e.iter().sum();
            let denom = sum.max(1e-12);
            for d in 0..3 {
                let expect: f64 = (0..3).map(|j| e[j] / denom * target[j][d] as f64).sum();
                let tol = 1e-5 * expect.abs().max(1e-3);
                assert!(
                    (matched[i][d] as f64 - expect).abs() < tol,
                    "row {i} dim {d}"
                );
            }
            if i == 1 {
                assert!(sum < 1e-12, "row {i}");
            }
        }
        let (_, argmax) = comb.matches(&target, MatchMap::Sparse);
        assert_eq!(argmax.unwrap(), vec![0, 1]);
    }

    #[test]
    fn soft_match_kernels_agree_bitwise() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for (m, spread, lse) in [
            (4096usize, 0.5f32, 20.0f32),
            (1000, 2.0, 30.0),
            (37, 0.3, 5.0),
            (64, 0.01, 80.0),
        ] {
            let scores: Vec<f32> = (0..m).map(|_| rng.random_range(-spread..spread)).collect();
            let t: Vec<[f32; 3]> = (0..m)
                .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
                .collect();
            let (tx, ty, tz): (Vec<f32>, Vec<f32>, Vec<f32>) = (
                t.iter().map(|p| p[0]).collect(),
                t.iter().map(|p| p[1]).collect(),
                t.iter().map(|p| p[2]).collect(),
            );
            let generic = soft_match_body(&scores, lse, &tx, &ty, &tz);
            let dispatched = soft_match(&scores, lse, &tx, &ty, &tz);
            assert_eq!(
                generic.map(f32::to_bits),
                dispatched.map(f32::to_bits),
                "m = {m}, lse = {lse}"
            );
            assert!(
                generic.iter().all(|v| v.is_finite()),
                "m = {m}, lse = {lse}"
            );
        }
    }

    #[test]
    fn sparse_ties_take_the_first_index() {
        let np = vec![1.0, 0.0];
        let nq = vec![0.0, 1.0, 1.0, 0.0, 1.0, 0.0];
        let mut comb = CombinedAttention::new(1, 3);
        comb.push_layer(&mut layer(np, nq, vec![0.0]));
        let target = [[0.0f32; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
        let (m, idx) = comb.matches(&target, MatchMap::Sparse);
        assert_eq!(idx.unwrap(), vec![1]);
        assert_eq!(m[0], [1.0, 0.0, 0.0]);
    }

    /// bf16 score tiles and exchanges against float32 on one layer: every output within the
    /// rounding of 8 significant bits (relative RMS), and not equal (the bf16 path ran).
    #[test]
    fn bf16_attention_follows_f32() {
        if !crate::net::gemm::bf16_available() {
            crate::absent::absent(
                "bf16",
                "this CPU has no bf16 kernel: the bf16 attention not exercised",
            );
            return;
        }
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let (n, m, c) = (300usize, 517usize, 64usize);
        let e_p: Vec<f32> = (0..n * c).map(|_| rng.random_range(-1.0..1.0)).collect();
        let e_q: Vec<f32> = (0..m * c).map(|_| rng.random_range(-1.0..1.0)).collect();
        let rel = |a: &[f32], b: &[f32]| {
            let (num, den) = a.iter().zip(b).fold((0.0f64, 0.0f64), |(x, y), (&u, &v)| {
                (x + (u as f64 - v as f64).powi(2), y + (u as f64).powi(2))
            });
            (num / den).sqrt()
        };
        for exchange in [true, false] {
            let a = cross_attention_with(&e_p, &e_q, c, exchange, Precision::F32);
            let b = cross_attention_with(&e_p, &e_q, c, exchange, Precision::Bf16);
            let err = rel(&a.row_lse, &b.row_lse);
            assert!(err < 1e-2 && err > 0.0, "lse: {err:e}");
            if let (Some((xa, qa)), Some((xb, qb))) = (&a.exchanged, &b.exchanged) {
                for (name, u, v) in [("X_P", xa, xb), ("X_Q", qa, qb)] {
                    let err = rel(u, v);
                    assert!(err < 2e-2 && err > 0.0, "{name}: {err:e}");
                }
            }
            let target: Vec<[f32; 3]> = (0..m)
                .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
                .collect();
            let (mut ca, mut cb) = (CombinedAttention::new(n, m), CombinedAttention::new(n, m));
            ca.push_layer(&mut cross_attention(&e_p, &e_q, c, false));
            cb.push_layer(&mut cross_attention_with(
                &e_p,
                &e_q,
                c,
                false,
                Precision::Bf16,
            ));
            let (ma, _) = ca.matches(&target, MatchMap::Soft);
            let (mb, _) = cb.matches_with(&target, MatchMap::Soft, Precision::Bf16);
            let err = rel(ma.as_flattened(), mb.as_flattened());
            assert!(err < 2e-2 && err > 0.0, "soft matches: {err:e}");
        }
    }
}
