//! Shared helpers of the integration tests and benchmarks: parity vectors exported from the torch
//! twin (`training/pcam_train/parity.py`) and demo data paths.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The repository root.
pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// `../shared/data` beside the checkout, if present.
pub fn shared_data() -> Option<PathBuf> {
    let p = repo_root().join("../shared/data");
    p.is_dir().then_some(p)
}

/// The CPU a timing was taken on, for the first line of every benchmark: its model name, the
/// vector and matrix extensions that matter here, and the threads available.
pub fn cpu_description() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| {
        info.lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
    };
    let model = field("model name").unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let flags = field("flags").unwrap_or_default();
    let flags: Vec<&str> = flags.split_whitespace().collect();
    let wanted = [
        "avx2",
        "fma",
        "avx512f",
        "avx512bw",
        "avx512vl",
        "avx512_vnni",
        "avx512_bf16",
        "amx_bf16",
        "amx_tile",
    ];
    let have: Vec<&str> = wanted
        .iter()
        .copied()
        .filter(|f| flags.contains(f))
        .collect();
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!(
        "cpu: {model}; {}; {threads} threads; pcam kernels: {}",
        if have.is_empty() {
            "no AVX2".to_string()
        } else {
            have.join(" ")
        },
        pcam_core::kernel_level()
    )
}

/// The model the benchmarks time: the bundled `models/pcam-default.safetensors`, or synthetic
/// weights (seed 1234) with `PCAM_BENCH_SYNTHETIC=1`. The network's cost does not depend on the
/// weights, but the fitness evaluation's does: with a poor pose its nearest-neighbour queries
/// land far from the target and cost about 4× more, so the bundled model is the realistic default.
pub fn bench_model() -> (pcam_core::Model, &'static str) {
    if std::env::var_os("PCAM_BENCH_SYNTHETIC").is_some_and(|v| v == "1") {
        let w = pcam_core::weights::Weights::synthetic(1234);
        return (
            pcam_core::Model::from_weights(&w),
            "synthetic weights (seed 1234)",
        );
    }
    let path = repo_root().join("models/pcam-default.safetensors");
    let model = pcam_core::Model::load(&path).expect("models/pcam-default.safetensors");
    (model, "models/pcam-default.safetensors")
}

/// One line per stage of a registration's timings, then the matcher's per-encoder detail.
pub fn stage_breakdown(r: &pcam_core::Registration) -> String {
    let ms = |list: &[(&'static str, f64)]| {
        list.iter()
            .map(|(s, t)| format!("{s} {:.0} ms", t * 1e3))
            .collect::<Vec<_>>()
            .join(", ")
    };
    if r.matcher_timings.is_empty() {
        return ms(&r.timings);
    }
    format!(
        "{}\n    matcher: {}",
        ms(&r.timings),
        ms(&r.matcher_timings)
    )
}

/// A dense array read from a parity file: f32 data (integers converted) and its shape.
#[derive(Clone, Debug)]
pub struct Array {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

impl Array {
    pub fn as_f32(&self) -> Vec<f32> {
        self.data.iter().map(|&v| v as f32).collect()
    }
    pub fn as_u32(&self) -> Vec<u32> {
        self.data.iter().map(|&v| v as u32).collect()
    }
    pub fn points(&self) -> Vec<[f32; 3]> {
        assert_eq!(self.shape.last(), Some(&3));
        self.data
            .chunks_exact(3)
            .map(|c| [c[0] as f32, c[1] as f32, c[2] as f32])
            .collect()
    }
}

/// One parity case: every tensor of the file plus its metadata.
pub struct ParityCase {
    pub name: String,
    pub arrays: HashMap<String, Array>,
    pub metadata: HashMap<String, String>,
}

/// A parity case ready to run: the synthetic network of its weight seed, both clouds, and their
/// neighbourhoods built from the reference's own kNN tables.
pub struct ParityRun {
    pub case: ParityCase,
    pub network: pcam_core::network::Network,
    pub source: Vec<[f32; 3]>,
    pub target: Vec<[f32; 3]>,
    pub nb_source: pcam_core::fkaconv::Neighborhood,
    pub nb_target: pcam_core::fkaconv::Neighborhood,
}

impl ParityRun {
    /// Every committed parity case, prepared.
    pub fn all() -> Vec<ParityRun> {
        ParityCase::all().into_iter().map(ParityRun::new).collect()
    }

    pub fn new(case: ParityCase) -> Self {
        use pcam_core::fkaconv::Neighborhood;
        use pcam_core::knn::NeighborTable;
        let seed: u64 = case.metadata["weight_seed"].parse().unwrap();
        let network = pcam_core::network::Network::from_weights(
            &pcam_core::weights::Weights::synthetic(seed),
        );
        let source = case.get("P").points();
        let target = case.get("Q").points();
        let table = |name: &str, n: usize| {
            NeighborTable::from_indices(n, 32, case.get(name).as_u32()).unwrap()
        };
        let nb_source = Neighborhood::new(&source, table("nbr_P", source.len())).unwrap();
        let nb_target = Neighborhood::new(&target, table("nbr_Q", target.len())).unwrap();
        ParityRun {
            case,
            network,
            source,
            target,
            nb_source,
            nb_target,
        }
    }
}

impl ParityCase {
    pub fn load(path: &Path) -> Self {
        let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).expect("header");
        let st = safetensors::SafeTensors::deserialize(&bytes).expect("safetensors");
        let mut arrays = HashMap::new();
        for (name, view) in st.tensors() {
            let raw = view.data();
            let data: Vec<f64> = match view.dtype() {
                safetensors::Dtype::F32 => raw
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
                    .collect(),
                safetensors::Dtype::F64 => raw
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                    .collect(),
                safetensors::Dtype::I64 => raw
                    .chunks_exact(8)
                    .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f64)
                    .collect(),
                safetensors::Dtype::I32 => raw
                    .chunks_exact(4)
                    .map(|c| i32::from_le_bytes(c.try_into().unwrap()) as f64)
                    .collect(),
                other => panic!("{name}: unsupported dtype {other:?}"),
            };
            arrays.insert(
                name.to_string(),
                Array {
                    shape: view.shape().to_vec(),
                    data,
                },
            );
        }
        ParityCase {
            name: path.file_name().unwrap().to_string_lossy().into_owned(),
            arrays,
            metadata: meta.metadata().clone().unwrap_or_default(),
        }
    }

    pub fn get(&self, name: &str) -> &Array {
        self.arrays
            .get(name)
            .unwrap_or_else(|| panic!("{}: no tensor {name}", self.name))
    }

    /// All parity files under `tests/data`.
    pub fn all() -> Vec<ParityCase> {
        let dir = repo_root().join("tests/data");
        let mut paths: Vec<PathBuf> = std::fs::read_dir(&dir)
            .expect("tests/data")
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("parity_") && n.ends_with(".safetensors"))
            })
            .collect();
        paths.sort();
        assert!(
            paths.len() >= 2,
            "expected at least two parity files in {}",
            dir.display()
        );
        paths.iter().map(|p| ParityCase::load(p)).collect()
    }
}

/// Largest `|a − b| / max(1, |b|)` over two equally long slices, and where it occurs.
/// Bounding-box diagonal of a cloud: the scale the point-error tolerances are relative to.
pub fn extent(points: &[[f32; 3]]) -> f64 {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for d in 0..3 {
            lo[d] = lo[d].min(p[d] as f64);
            hi[d] = hi[d].max(p[d] as f64);
        }
    }
    (0..3).map(|d| (hi[d] - lo[d]).powi(2)).sum::<f64>().sqrt()
}

pub fn max_scaled_error(a: &[f32], b: &[f32]) -> (f64, usize) {
    assert_eq!(a.len(), b.len());
    let mut worst = (0.0f64, 0usize);
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let e = ((*x as f64) - (*y as f64)).abs() / (*y as f64).abs().max(1.0);
        if e > worst.0 || e.is_nan() {
            worst = (e, i);
        }
    }
    worst
}

/// The demo pair (`data/demo`): the two bunny scans and their ground truth, 16 row-major values
/// of `target_from_source`.
pub fn demo_pair() -> (Vec<pcam_core::Point3>, Vec<pcam_core::Point3>, Vec<f64>) {
    let dir = repo_root().join("data/demo");
    let gt: Vec<f64> = std::fs::read_to_string(dir.join("bun000_to_bun045_gt.txt"))
        .unwrap()
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(gt.len(), 16, "a 4x4 row-major matrix");
    (
        pcam_core::io::read_point_cloud(&dir.join("bun000.ply")).unwrap(),
        pcam_core::io::read_point_cloud(&dir.join("bun045.ply")).unwrap(),
        gt,
    )
}
