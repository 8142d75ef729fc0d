//! FKAConv point convolution (spec §2), eval mode, over a precomputed neighbour table.
//!
//! Layout: features are point-major, `x[i * c + ch]`. For each layer the alignment MLP turns the
//! 32 local offsets of every point into 16 kernel-alignment weights `Wk[i, k, j]`; the gathered
//! neighbour features are projected onto them (`Z[i, c, j]`) and one GEMM per block of points
//! applies the `(C_out × 16·C_in)` kernel.

use crate::error::{PcamError, Result};
use crate::geometry::knn::NeighborTable;
use crate::net::gemm::{PackedBf16, Precision, matmul_a_bt, matmul_a_bt_bf16};
use crate::net::kernels::{mix, projection};
use crate::net::weights::Weights;
use rayon::prelude::*;

/// Kernel elements of every FKAConv in PCAM (defined with the state-dict layout).
pub use crate::net::state_dict::KERNEL_SIZE;
const J: usize = KERNEL_SIZE;
/// Instance-norm epsilon of torch.
pub(crate) const NORM_EPS: f64 = 1e-5;
/// Points per GEMM block.
const POINT_BLOCK: usize = 256;

/// Per-cloud geometry shared by every layer: local offsets and their lengths.
pub struct Neighborhood {
    /// Private: its indices are in range for the points it was built with (checked in `new`).
    table: NeighborTable,
    /// `Y − S` for every (point, neighbour), `num_points × num_neighbors`.
    offsets: Vec<[f32; 3]>,
    /// Euclidean length of each offset.
    dist: Vec<f32>,
    /// `E[L]` over all offsets.
    offset_mean: [f64; 3],
    /// `E[L Lᵀ]` over all offsets.
    offset_second_moment: [[f64; 3]; 3],
    /// What every pass over this cloud computes alike, when it is reused across passes.
    shared: Option<SharedWork>,
}

/// What does not change between passes that see this cloud unchanged (a rotation search turns
/// only the source): each layer's alignment weights, and the first encoder's output.
#[derive(Default)]
struct SharedWork {
    alignment: std::sync::Mutex<std::collections::HashMap<u64, std::sync::Arc<Vec<f32>>>>,
    first_encoding: std::sync::OnceLock<Vec<f32>>,
}

/// Distinct ids for the layers of every network in the process (the alignment cache's key).
static NEXT_CONV_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

impl Neighborhood {
    /// The offsets of `points` along `table`, which must have one row per point (its indices
    /// are in range by construction).
    pub fn new(points: &[[f32; 3]], table: NeighborTable) -> Result<Self> {
        if table.num_points() != points.len() {
            return Err(PcamError::InvalidOption {
                name: "neighbor table",
                reason: format!(
                    "a table of {} points for a cloud of {}",
                    table.num_points(),
                    points.len()
                ),
            });
        }
        let k = table.num_neighbors();
        let mut offsets = vec![[0.0f32; 3]; points.len() * k];
        let mut dist = vec![0.0f32; points.len() * k];
        offsets
            .par_chunks_mut(k)
            .zip(dist.par_chunks_mut(k))
            .enumerate()
            .for_each(|(i, (off, d))| {
                let s = points[i];
                for (kk, &nbr) in table.row(i).iter().enumerate() {
                    let y = points[nbr as usize];
                    let l = [y[0] - s[0], y[1] - s[1], y[2] - s[2]];
                    off[kk] = l;
                    d[kk] = (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt();
                }
            });
        // First and second moments of the offsets over all N·K entries, in a fixed order: the
        // instance norm after fc1 (a linear map of the offsets) takes its statistics from them.
        let (sum, second) = offsets
            .par_chunks(k * 256)
            .map(|chunk| {
                let mut s = [0.0f64; 3];
                let mut q = [[0.0f64; 3]; 3];
                for l in chunk {
                    let l = [l[0] as f64, l[1] as f64, l[2] as f64];
                    for d in 0..3 {
                        s[d] += l[d];
                        for e in 0..3 {
                            q[d][e] += l[d] * l[e];
                        }
                    }
                }
                (s, q)
            })
            .collect::<Vec<_>>()
            .into_iter()
            .fold(([0.0; 3], [[0.0; 3]; 3]), |(mut a, mut b), (s, q)| {
                for d in 0..3 {
                    a[d] += s[d];
                    for e in 0..3 {
                        b[d][e] += q[d][e];
                    }
                }
                (a, b)
            });
        let count = offsets.len().max(1) as f64;
        Ok(Neighborhood {
            table,
            offsets,
            dist,
            offset_mean: sum.map(|v| v / count),
            offset_second_moment: second.map(|row| row.map(|v| v / count)),
            shared: None,
        })
    }

    /// [`Neighborhood::new`] for a cloud that several passes see unchanged: each layer's
    /// alignment weights (and the first encoder's output, [`Neighborhood::first_encoding`]) are
    /// computed by the first pass and reused by the others. Holds `N × K × 16` floats per layer.
    pub fn new_shared(points: &[[f32; 3]], table: NeighborTable) -> Result<Self> {
        let mut nb = Neighborhood::new(points, table)?;
        nb.shared = Some(SharedWork::default());
        Ok(nb)
    }

    /// The first encoder's output on this cloud's own points: `compute` runs once for a shared
    /// neighbourhood, every time otherwise.
    pub fn first_encoding(
        &self,
        compute: impl FnOnce() -> Vec<f32>,
    ) -> std::borrow::Cow<'_, [f32]> {
        match &self.shared {
            Some(s) => std::borrow::Cow::Borrowed(s.first_encoding.get_or_init(compute)),
            None => std::borrow::Cow::Owned(compute()),
        }
    }

    /// The neighbour table the neighbourhood was built on.
    pub fn table(&self) -> &NeighborTable {
        &self.table
    }

    /// The points of the cloud.
    pub fn num_points(&self) -> usize {
        self.table.num_points()
    }

    /// The neighbours per point (32 for PCAM).
    pub fn num_neighbors(&self) -> usize {
        self.table.num_neighbors()
    }
}

/// Affine parameters of a 16-channel instance norm.
#[derive(Clone, Debug)]
pub(crate) struct Affine16 {
    weight: [f32; J],
    bias: [f32; J],
}

/// One FKAConv layer's parameters.
#[derive(Clone, Debug)]
pub struct FkaConv {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    norm_radius: f32,
    alpha: f32,
    beta: f32,
    /// `(C_out, 16·C_in)` row-major, column index `c·16 + j`.
    kernel: Vec<f32>,
    /// `kernel` packed for the bf16 product, on first use.
    kernel_bf16: std::sync::OnceLock<PackedBf16>,
    /// The same with its columns in the order of the tile projection (`cb·256 + j·16 + c` for
    /// channel `16·cb + c`), on first use.
    kernel_bf16_tiles: std::sync::OnceLock<PackedBf16>,
    fc1: [[f32; 3]; J],
    fc2: [[f32; 2 * J]; J],
    fc3: [[f32; 2 * J]; J],
    bn1: Affine16,
    bn2: Affine16,
    /// Key of this layer's alignment weights in a shared neighbourhood.
    id: u64,
}

fn array16(v: &[f32]) -> [f32; J] {
    v.try_into().expect("16 values")
}

impl FkaConv {
    /// Read the layer `prefix` (e.g. `matcher.encoders.0.layers.0.enc1.network`).
    pub fn from_weights(w: &Weights, prefix: &str) -> Self {
        let t = |name: &str| w.tensor(&format!("{prefix}.{name}"));
        let cv = t("cv.weight");
        let (c_out, c_in) = (cv.shape[0], cv.shape[1]);
        let rows = |name: &str, width: usize| -> Vec<Vec<f32>> {
            t(name)
                .data
                .chunks_exact(width)
                .map(|r| r.to_vec())
                .collect()
        };
        let mut fc1 = [[0.0; 3]; J];
        for (dst, src) in fc1.iter_mut().zip(rows("fc1.weight", 3)) {
            dst.copy_from_slice(&src);
        }
        let mut fc2 = [[0.0; 2 * J]; J];
        for (dst, src) in fc2.iter_mut().zip(rows("fc2.weight", 2 * J)) {
            dst.copy_from_slice(&src);
        }
        let mut fc3 = [[0.0; 2 * J]; J];
        for (dst, src) in fc3.iter_mut().zip(rows("fc3.weight", 2 * J)) {
            dst.copy_from_slice(&src);
        }
        FkaConv {
            c_in,
            c_out,
            norm_radius: t("norm_radius").data[0],
            alpha: t("alpha").data[0],
            beta: t("beta").data[0],
            kernel: cv.data.clone(),
            kernel_bf16: std::sync::OnceLock::new(),
            kernel_bf16_tiles: std::sync::OnceLock::new(),
            fc1,
            fc2,
            fc3,
            bn1: Affine16 {
                weight: array16(&t("bn1.weight").data),
                bias: array16(&t("bn1.bias").data),
            },
            bn2: Affine16 {
                weight: array16(&t("bn2.weight").data),
                bias: array16(&t("bn2.bias").data),
            },
            id: NEXT_CONV_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
        }
    }

    /// Apply the layer to point-major features `x` (`N × C_in`), giving `N × C_out`.
    pub fn forward(&self, x: &[f32], nb: &Neighborhood) -> Vec<f32> {
        self.forward_with(x, nb, &mut Scratch::default())
    }

    /// [`FkaConv::forward`] with buffers reused across layers.
    pub fn forward_with(&self, x: &[f32], nb: &Neighborhood, scratch: &mut Scratch) -> Vec<f32> {
        let n = nb.num_points();
        assert_eq!(x.len(), n * self.c_in);
        let k = nb.num_neighbors();
        let cached = self.shared_alignment_weights(nb, scratch);
        let wk: &[f32] = match &cached {
            Some(w) => w,
            None => &scratch.h[..],
        };
        let c_in = self.c_in;
        let c_out = self.c_out;
        let width = c_in * J;
        let bf16 = scratch.precision == Precision::Bf16;
        // In bf16 on AMX, the projection runs on tiles too, from the features rounded once.
        let x_pairs =
            (bf16 && projection_on_tiles(c_in, k)).then(|| crate::net::gemm::bf16_pairs(x));
        let packed = bf16.then(|| match x_pairs {
            Some(_) => self
                .kernel_bf16_tiles
                .get_or_init(|| PackedBf16::new(&tile_order(&self.kernel, c_in), c_out, width)),
            None => self
                .kernel_bf16
                .get_or_init(|| PackedBf16::new(&self.kernel, c_out, width)),
        });
        let mut out = vec![0.0f32; n * c_out];
        out.par_chunks_mut(POINT_BLOCK * c_out)
            .enumerate()
            .for_each_init(Vec::new, |pairs, (blk, out_blk)| {
                let i0 = blk * POINT_BLOCK;
                let count = out_blk.len() / c_out;
                let nbrs = &nb.table.indices()[i0 * k..(i0 + count) * k];
                let wk = &wk[i0 * k * J..(i0 + count) * k * J];
                #[cfg(target_arch = "x86_64")]
                if let (Some(xp), Some(b)) = (&x_pairs, packed) {
                    // Rows of Z in bf16 pairs, padded to whole blocks of the tile product.
                    let padded = count.next_multiple_of(crate::net::kernels::bf16::amx::BLOCK);
                    pairs.resize(padded * width / 2, 0);
                    let (z, pad) = pairs.split_at_mut(count * width / 2);
                    pad.fill(0);
                    // SAFETY: `projection_on_tiles` checked AMX, AVX-512BW and the shapes; the
                    // kernel asserts every index it reads.
                    unsafe { crate::net::kernels::bf16::amx::project(z, xp, c_in, nbrs, wk, k) };
                    crate::net::gemm::matmul_pairs_bt_amx(out_blk, pairs, b, count);
                    return;
                }
                with_projection_buffer(count * width, |z| {
                    project_neighborhoods(z, x, c_in, nbrs, wk, k);
                    match packed {
                        Some(b) => matmul_a_bt_bf16(out_blk, z, b, count, pairs),
                        None => matmul_a_bt(out_blk, z, &self.kernel, count, c_out, width),
                    }
                });
            });
        out
    }

    /// For a shared neighbourhood, this layer's alignment weights, computed by the first pass
    /// that needs them; otherwise `None`, with the weights computed into `scratch.h`. The lock is
    /// not held while computing, so two passes may both compute them once (same values).
    fn shared_alignment_weights(
        &self,
        nb: &Neighborhood,
        scratch: &mut Scratch,
    ) -> Option<std::sync::Arc<Vec<f32>>> {
        let Some(shared) = &nb.shared else {
            self.alignment_weights(nb, scratch);
            return None;
        };
        let hit = shared
            .alignment
            .lock()
            .expect("cache lock")
            .get(&self.id)
            .cloned();
        Some(hit.unwrap_or_else(|| {
            self.alignment_weights(nb, scratch);
            let len = nb.num_points() * nb.num_neighbors() * J;
            let w = std::sync::Arc::new(scratch.h[..len].to_vec());
            shared
                .alignment
                .lock()
                .expect("cache lock")
                .insert(self.id, w.clone());
            w
        }))
    }

    /// The kernel-alignment weights `Wk[i, k, j]` (`N × K × 16`, left in `scratch.h`), steps 1–5
    /// of spec §2.2.
    fn alignment_weights(&self, nb: &Neighborhood, scratch: &mut Scratch) {
        let n = nb.num_points();
        let k = nb.num_neighbors();
        let row = k * J;
        let Scratch { h, h2, dw, .. } = scratch;
        h.resize(n * row, 0.0);
        h2.resize(n * row, 0.0);
        dw.resize(n * k, 0.0);

        // Distance weights, normalised per point to sum to K.
        dw.par_chunks_mut(k).enumerate().for_each(|(i, d)| {
            let dist = &nb.dist[i * k..(i + 1) * k];
            let mut sum = 0.0f32;
            for (o, &r) in d.iter_mut().zip(dist) {
                *o = sigmoid(-self.alpha * r + self.beta);
                sum += *o;
            }
            let sum = sum + if sum == 0.0 { 1.0 } else { 0.0 } + 1e-6;
            for o in d.iter_mut() {
                *o = *o / sum * k as f32;
            }
        });

        // H1 = relu(IN(fc1 · L/r)) and its weighted max-pool in one pass: fc1 is linear, so the
        // instance-norm statistics follow from the offsets' moments without a pass over H1.
        let r = self.norm_radius as f64;
        let mut norm1 = [[0.0f32; J]; 2];
        for c in 0..J {
            let w = self.fc1[c].map(|v| v as f64);
            let mu = (0..3).map(|d| w[d] * nb.offset_mean[d]).sum::<f64>() / r;
            let second = (0..3)
                .flat_map(|d| (0..3).map(move |e| (d, e)))
                .map(|(d, e)| w[d] * w[e] * nb.offset_second_moment[d][e])
                .sum::<f64>()
                / (r * r);
            let var = (second - mu * mu).max(0.0);
            norm1[0][c] = mu as f32;
            norm1[1][c] = (1.0 / (var + NORM_EPS).sqrt()) as f32;
        }
        let mut m1 = vec![[0.0f32; J]; n];
        h.par_chunks_mut(row * ROWS_PER_TASK)
            .zip(nb.offsets.par_chunks(k * ROWS_PER_TASK))
            .zip(dw.par_chunks(k * ROWS_PER_TASK))
            .zip(m1.par_chunks_mut(ROWS_PER_TASK))
            .for_each(|(((hrows, offs), d), ms)| {
                first_stage(
                    hrows,
                    offs,
                    d,
                    ms,
                    &self.fc1,
                    self.norm_radius,
                    &norm1,
                    &self.bn1,
                    k,
                )
            });

        // fc2 on [H1, m1], then its instance norm, ReLU and max-pool (stats pass + one fused pass).
        h2.par_chunks_mut(row * ROWS_PER_TASK)
            .zip(h.par_chunks(row * ROWS_PER_TASK))
            .zip(m1.par_chunks(ROWS_PER_TASK))
            .for_each(|((orows, hrows), ms)| mix_features(orows, hrows, ms, &self.fc2, None, k));
        let m2 = normalize_relu_max_16(h2, &self.bn2, dw, k);

        // Wk = relu(fc3 · [H2, m2]) · dw, written over the H1 buffer.
        h.par_chunks_mut(row * ROWS_PER_TASK)
            .zip(h2.par_chunks(row * ROWS_PER_TASK))
            .zip(m2.par_chunks(ROWS_PER_TASK))
            .zip(dw.par_chunks(k * ROWS_PER_TASK))
            .for_each(|(((orows, hrows), ms), d)| {
                mix_features(orows, hrows, ms, &self.fc3, Some(d), k)
            });
    }
}

/// Reusable per-cloud buffers of the alignment MLP, and the precision of the large products.
#[derive(Default)]
pub struct Scratch {
    h: Vec<f32>,
    h2: Vec<f32>,
    dw: Vec<f32>,
    pub(crate) precision: Precision,
}

impl Scratch {
    /// Empty buffers for layers run at `precision`.
    pub fn with_precision(precision: Precision) -> Self {
        Scratch {
            precision,
            ..Scratch::default()
        }
    }
}

/// Whether the bf16 projection runs on AMX tiles for this layer (16-channel blocks, a full tile
/// of neighbours).
fn projection_on_tiles(c_in: usize, k: usize) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        use crate::net::kernels::bf16::amx;
        k == amx::PROJECTION_NEIGHBORS
            && c_in.is_multiple_of(amx::PROJECTION_CHANNELS)
            && amx::available()
            && std::arch::is_x86_feature_detected!("avx512bw")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (c_in, k);
        false
    }
}

/// `kernel` (`C_out × 16·C_in`, column `c·16 + j`) with its columns in the tile projection's
/// order: channel `c = 16·cb + cc` and kernel element `j` at column `cb·256 + j·16 + cc`.
fn tile_order(kernel: &[f32], c_in: usize) -> Vec<f32> {
    let width = c_in * J;
    let mut out = vec![0.0f32; kernel.len()];
    for (src, dst) in kernel.chunks_exact(width).zip(out.chunks_exact_mut(width)) {
        for c in 0..c_in {
            let (cb, cc) = (c / 16, c % 16);
            for j in 0..J {
                dst[cb * 256 + j * 16 + cc] = src[c * J + j];
            }
        }
    }
    out
}

/// Points per rayon task in the alignment MLP.
const ROWS_PER_TASK: usize = 32;

thread_local! {
    /// Each worker's projection buffer, kept between blocks, layers and passes: a fresh zeroed
    /// one per block of points cost 3-4 % of a pass in `memset` (every kernel overwrites it).
    static PROJECTION: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `f` on this thread's projection buffer, `len` long (a fresh one if the buffer is in use).
fn with_projection_buffer(len: usize, f: impl FnOnce(&mut [f32])) {
    PROJECTION.with(|cell| match cell.try_borrow_mut() {
        Ok(mut z) => {
            if z.len() < len {
                z.resize(len, 0.0);
            }
            f(&mut z[..len]);
        }
        Err(_) => f(&mut vec![0.0; len]),
    })
}

/// `Z[i, c, :] = Σ_k X[nbr[i,k], c] · Wk[i, k, :]` for a block of points: 16 kernel elements fill
/// one AVX-512 register (two AVX2 ones); eight channels are accumulated in registers over the
/// 32 neighbours, so Z is written once.
fn project_neighborhoods(
    z: &mut [f32],
    x: &[f32],
    c_in: usize,
    nbrs: &[u32],
    wk: &[f32],
    k: usize,
) {
    debug_assert!(nbrs.iter().all(|&n| (n as usize + 1) * c_in <= x.len()));
    #[cfg(target_arch = "x86_64")]
    if c_in.is_multiple_of(8) {
        match crate::net::kernels::level() {
            // SAFETY: features checked at run time; the kernels assert every index they read.
            crate::net::kernels::Level::Avx512 => {
                return unsafe {
                    crate::net::kernels::projection::avx512::project_avx512(z, x, c_in, nbrs, wk, k)
                };
            }
            crate::net::kernels::Level::Avx2 => {
                return unsafe {
                    crate::net::kernels::projection::avx2::project_avx2(z, x, c_in, nbrs, wk, k)
                };
            }
            crate::net::kernels::Level::Generic => {}
        }
    }
    projection::project_neighborhoods_body(z, x, c_in, nbrs, wk, k)
}

/// For a chunk of points: `H1 = relu((fc1 · L/r − μ) · σ⁻¹ · γ + β)` into `hrows` and
/// `m1 = max_k H1 · dw` into `ms`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn first_stage_body(
    hrows: &mut [f32],
    offs: &[[f32; 3]],
    dw: &[f32],
    ms: &mut [[f32; J]],
    fc1: &[[f32; 3]; J],
    r: f32,
    norm: &[[f32; J]; 2],
    affine: &Affine16,
    k: usize,
) {
    let mut wt = [[0.0f32; J]; 3];
    for c in 0..J {
        for d in 0..3 {
            wt[d][c] = fc1[c][d];
        }
    }
    let mut scale = [0.0f32; J];
    let mut shift = [0.0f32; J];
    for c in 0..J {
        scale[c] = norm[1][c] * affine.weight[c];
        shift[c] = affine.bias[c] - norm[0][c] * scale[c];
    }
    for (p, m) in ms.iter_mut().enumerate() {
        let mut mx = [f32::NEG_INFINITY; J];
        for kk in 0..k {
            let at = p * k + kk;
            let l = offs[at];
            let ln = [l[0] / r, l[1] / r, l[2] / r];
            let d = dw[at];
            let o: &mut [f32; J] = (&mut hrows[at * J..(at + 1) * J]).try_into().expect("16");
            for c in 0..J {
                let a = wt[0][c] * ln[0] + wt[1][c] * ln[1] + wt[2][c] * ln[2];
                let h = (a * scale[c] + shift[c]).max(0.0);
                o[c] = h;
                let v = h * d;
                mx[c] = if v > mx[c] { v } else { mx[c] };
            }
        }
        *m = mx;
    }
}
crate::net::kernels::dispatch!(first_stage, first_stage_body, (hrows: &mut [f32], offs: &[[f32; 3]], dw: &[f32], ms: &mut [[f32; J]], fc1: &[[f32; 3]; J], r: f32, norm: &[[f32; J]; 2], affine: &Affine16, k: usize));

/// Instance norm over all `N·K` entries of each of the 16 channels, ReLU, and the weighted
/// max-pool `m[i] = max_k h[i,k,:] · dw[i,k]`: one statistics pass and one fused pass.
fn normalize_relu_max_16(h: &mut [f32], affine: &Affine16, dw: &[f32], k: usize) -> Vec<[f32; J]> {
    let (mean, inv_std) = stats_16(h);
    let mut scale = [0.0f32; J];
    let mut shift = [0.0f32; J];
    for c in 0..J {
        scale[c] = inv_std[c] * affine.weight[c];
        shift[c] = affine.bias[c] - mean[c] * scale[c];
    }
    let n = dw.len() / k;
    let mut m = vec![[0.0f32; J]; n];
    h.par_chunks_mut(k * J * ROWS_PER_TASK)
        .zip(dw.par_chunks(k * ROWS_PER_TASK))
        .zip(m.par_chunks_mut(ROWS_PER_TASK))
        .for_each(|((hrows, d), ms)| normalize_max_chunk(hrows, d, ms, &scale, &shift, k));
    m
}

#[inline(always)]
fn normalize_max_chunk_body(
    hrows: &mut [f32],
    dw: &[f32],
    ms: &mut [[f32; J]],
    scale: &[f32; J],
    shift: &[f32; J],
    k: usize,
) {
    for (p, m) in ms.iter_mut().enumerate() {
        let mut mx = [f32::NEG_INFINITY; J];
        for kk in 0..k {
            let at = p * k + kk;
            let d = dw[at];
            let o: &mut [f32; J] = (&mut hrows[at * J..(at + 1) * J]).try_into().expect("16");
            for c in 0..J {
                let h = (o[c] * scale[c] + shift[c]).max(0.0);
                o[c] = h;
                let v = h * d;
                mx[c] = if v > mx[c] { v } else { mx[c] };
            }
        }
        *m = mx;
    }
}
crate::net::kernels::dispatch!(normalize_max_chunk, normalize_max_chunk_body, (hrows: &mut [f32], dw: &[f32], ms: &mut [[f32; J]], scale: &[f32; J], shift: &[f32; J], k: usize));

/// [`mix::mix_features_body`] by the hand-written kernel of the CPU's level, else the portable
/// code.
fn mix_features(
    orows: &mut [f32],
    hrows: &[f32],
    ms: &[[f32; J]],
    fc: &[[f32; 2 * J]; J],
    dw: Option<&[f32]>,
    k: usize,
) {
    #[cfg(target_arch = "x86_64")]
    match crate::net::kernels::level() {
        // SAFETY: the CPU features checked at run time.
        crate::net::kernels::Level::Avx512 => {
            return unsafe {
                crate::net::kernels::mix::avx512::mix_features_avx512(orows, hrows, ms, fc, dw, k)
            };
        }
        crate::net::kernels::Level::Avx2 => {
            return unsafe {
                crate::net::kernels::mix::avx2::mix_features_avx2(orows, hrows, ms, fc, dw, k)
            };
        }
        crate::net::kernels::Level::Generic => {}
    }
    mix::mix_features_body(orows, hrows, ms, fc, dw, k)
}

#[inline]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// `s[c] += x` and `q[c] += x²` in f64 over the rows of point-major `x` (`s.len()` channels),
/// row after row: each channel's sums in the same order at every SIMD level (the lanes run
/// across channels), so the same bits.
#[inline(always)]
fn channel_sums_body(x: &[f32], s: &mut [f64], q: &mut [f64]) {
    let channels = s.len();
    assert_eq!(q.len(), channels);
    for row in x.chunks_exact(channels) {
        add_row_sums(s, q, row);
    }
}

/// One row of [`channel_sums_body`]: `s[c] += x[c]`, `q[c] += x[c]²` in f64.
#[inline(always)]
fn add_row_sums(s: &mut [f64], q: &mut [f64], row: &[f32]) {
    for ((sc, qc), &y) in s.iter_mut().zip(q.iter_mut()).zip(row) {
        let y = y as f64;
        *sc += y;
        *qc += y * y;
    }
}
crate::net::kernels::dispatch!(channel_sums, channel_sums_body, (x: &[f32], s: &mut [f64], q: &mut [f64]));

/// Rows per partial sum of [`stats_16`], and partial sums computed side by side.
const STATS_ROWS: usize = 256;
const STATS_PARTS: usize = 4;

/// The partial sums of [`channel_sums_body`] over consecutive parts of `STATS_ROWS` rows of
/// 16 channels (the last may be shorter), computed side by side: each part's sums are a chain
/// of dependent f64 additions, and four chains at once hide their latency. Each part's sums
/// are those it would have alone, bit for bit.
#[inline(always)]
fn channel_sums_16_body(
    x: &[f32],
    s: &mut [[f64; J]; STATS_PARTS],
    q: &mut [[f64; J]; STATS_PARTS],
) {
    let rows = x.len() / J;
    let part_rows = |p: usize| rows.saturating_sub(p * STATS_ROWS).min(STATS_ROWS);
    // Rows present in every part, then the rest of the longer parts.
    let common = part_rows(STATS_PARTS - 1);
    for r in 0..common {
        for p in 0..STATS_PARTS {
            let at = (p * STATS_ROWS + r) * J;
            add_row_sums(&mut s[p], &mut q[p], &x[at..at + J]);
        }
    }
    for p in 0..STATS_PARTS {
        for r in common..part_rows(p) {
            let at = (p * STATS_ROWS + r) * J;
            add_row_sums(&mut s[p], &mut q[p], &x[at..at + J]);
        }
    }
}
crate::net::kernels::dispatch!(channel_sums_16, channel_sums_16_body, (x: &[f32], s: &mut [[f64; J]; STATS_PARTS], q: &mut [[f64; J]; STATS_PARTS]));

/// Per-channel mean and `1/sqrt(var + eps)` over all `N·K` entries of 16-channel `h`, with
/// fixed-order partial sums (independent of the thread count).
fn stats_16(h: &[f32]) -> ([f32; J], [f32; J]) {
    let (sum, sumsq) = h
        .par_chunks(J * STATS_ROWS * STATS_PARTS)
        .map(|group| {
            let mut s = [[0.0f64; J]; STATS_PARTS];
            let mut q = [[0.0f64; J]; STATS_PARTS];
            channel_sums_16(group, &mut s, &mut q);
            let parts = group.len().div_ceil(J * STATS_ROWS);
            s.into_iter().zip(q).take(parts)
        })
        .collect::<Vec<_>>()
        .into_iter()
        .flatten()
        .fold(([0.0; J], [0.0; J]), |(mut a, mut b), (c, d)| {
            for i in 0..J {
                a[i] += c[i];
                b[i] += d[i];
            }
            (a, b)
        });
    let count = (h.len() / J).max(1) as f64;
    let mut mean = [0.0f32; J];
    let mut inv_std = [0.0f32; J];
    for c in 0..J {
        let mu = sum[c] / count;
        let var = (sumsq[c] / count - mu * mu).max(0.0);
        mean[c] = mu as f32;
        inv_std[c] = (1.0 / (var + NORM_EPS).sqrt()) as f32;
    }
    (mean, inv_std)
}

/// Instance norm over the points of each channel of point-major `x` (`N × C`), in place, with
/// an optional ReLU (spec §5).
pub fn instance_norm(x: &mut [f32], channels: usize, weight: &[f32], bias: &[f32], relu: bool) {
    let n = x.len() / channels;
    let rows_per_chunk = 256;
    let (sum, sumsq) = x
        .par_chunks(channels * rows_per_chunk)
        .map(|chunk| {
            let mut s = vec![0.0f64; channels];
            let mut q = vec![0.0f64; channels];
            channel_sums(chunk, &mut s, &mut q);
            (s, q)
        })
        .collect::<Vec<_>>()
        .into_iter()
        // Partial sums combined in a fixed order: results do not depend on the thread count.
        .fold(
            (vec![0.0; channels], vec![0.0; channels]),
            |(mut a, mut b), (c, d)| {
                for i in 0..channels {
                    a[i] += c[i];
                    b[i] += d[i];
                }
                (a, b)
            },
        );
    let mut mean = vec![0.0f32; channels];
    let mut scale = vec![0.0f32; channels];
    for c in 0..channels {
        let mu = sum[c] / n as f64;
        let var = (sumsq[c] / n as f64 - mu * mu).max(0.0);
        mean[c] = mu as f32;
        scale[c] = (1.0 / (var + NORM_EPS).sqrt()) as f32;
    }
    x.par_chunks_mut(channels * rows_per_chunk)
        .for_each(|chunk| {
            for v in chunk.chunks_exact_mut(channels) {
                for c in 0..channels {
                    let y = (v[c] - mean[c]) * scale[c] * weight[c] + bias[c];
                    v[c] = if relu { y.max(0.0) } else { y };
                }
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::knn::neighbor_table;

    #[test]
    fn side_by_side_statistics_equal_the_sequential_partial_sums() {
        // Lengths around the part and group sizes: one row, a short part, whole groups, a tail.
        for rows in [1usize, 255, 256, 1000, 1024, 2311] {
            let h: Vec<f32> = (0..rows * J)
                .map(|i| ((i * 7919) % 1013) as f32 * 0.37 - 150.0)
                .collect();
            let (mut sum, mut sumsq) = ([0.0f64; J], [0.0f64; J]);
            for chunk in h.chunks(J * STATS_ROWS) {
                let (mut s, mut q) = ([0.0f64; J], [0.0f64; J]);
                for v in chunk.chunks_exact(J) {
                    for c in 0..J {
                        s[c] += v[c] as f64;
                        q[c] += v[c] as f64 * v[c] as f64;
                    }
                }
                for c in 0..J {
                    sum[c] += s[c];
                    sumsq[c] += q[c];
                }
            }
            let count = rows as f64;
            let (mean, inv_std) = stats_16(&h);
            for c in 0..J {
                let mu = sum[c] / count;
                let var = (sumsq[c] / count - mu * mu).max(0.0);
                assert_eq!(
                    mean[c].to_bits(),
                    (mu as f32).to_bits(),
                    "{rows} rows, channel {c}"
                );
                let want = (1.0 / (var + NORM_EPS).sqrt()) as f32;
                assert_eq!(
                    inv_std[c].to_bits(),
                    want.to_bits(),
                    "{rows} rows, channel {c}"
                );
            }
        }
    }

    #[test]
    fn a_table_of_another_cloud_is_refused() {
        let small: Vec<[f32; 3]> = (0..40).map(|i| [i as f32, (i * i) as f32, 0.5]).collect();
        let large: Vec<[f32; 3]> = (0..80).map(|i| [i as f32, 1.0, (i % 7) as f32]).collect();
        let table = neighbor_table(&large, 32).unwrap();
        let e = match Neighborhood::new(&small, table.clone()) {
            Err(e) => e.to_string(),
            Ok(_) => panic!("a table of 80 points was accepted for 40"),
        };
        assert!(e.contains("80 points for a cloud of 40"), "{e}");
        assert!(Neighborhood::new(&large, table).is_ok());
        // an out-of-range index cannot be smuggled in through the public constructor
        assert!(NeighborTable::from_indices(2, 1, vec![0, 2]).is_err());
    }
}
