//! The machine's f32 GEMM throughput with faer, for comparison with the engine's achieved rate:
//! `cargo run --release --example gemm_peak` (C = A·Bᵀ, A and B 4096×224, best of 5, 1 and 2
//! threads); then the engine's own single-threaded product at the FKAConv kernel shapes (a block
//! of 256 points × 16·C_in against C_out × 16·C_in weights), f32 (faer) and bf16 (AVX512-BF16,
//! where the CPU has it). Last, whole FKAConv layers of the bundled model on the demo cloud
//! (4096 points, 32 neighbours, one thread) at pcam's kernel level (`PCAM_SIMD` caps it): the
//! alignment MLP, the neighbour projection and the kernel GEMM, against the 1-thread peak.
use faer::{Accum, Mat, Par};
use std::time::Instant;

fn main() {
    println!("{}", pcam_suite::cpu_description());
    let (m, n, k) = (4096usize, 4096usize, 224usize);
    let a = Mat::<f32>::from_fn(m, k, |i, j| ((i * 7 + j * 3) % 13) as f32 * 0.1);
    let b = Mat::<f32>::from_fn(n, k, |i, j| ((i * 5 + j * 11) % 17) as f32 * 0.1);
    let mut c = Mat::<f32>::zeros(m, n);
    let flops = 2.0 * (m * n * k) as f64;
    let mut peak_1 = 0.0f64;
    for threads in [1usize, 2] {
        let par = if threads == 1 {
            Par::Seq
        } else {
            Par::rayon(threads)
        };
        let mut best = f64::INFINITY;
        for _ in 0..5 {
            let t = Instant::now();
            faer::linalg::matmul::matmul(
                c.as_mut(),
                Accum::Replace,
                a.as_ref(),
                b.transpose(),
                1.0f32,
                par,
            );
            best = best.min(t.elapsed().as_secs_f64());
        }
        println!(
            "{threads} thread(s): {:.1} ms, {:.0} GFLOP/s",
            best * 1e3,
            flops / best / 1e9
        );
        if threads == 1 {
            peak_1 = flops / best / 1e9;
        }
    }
    for (c_in, c_out) in [(16usize, 32usize), (32, 64), (64, 128), (128, 128)] {
        let (m, n, k) = (256usize, c_out, 16 * c_in);
        let a: Vec<f32> = (0..m * k)
            .map(|i| ((i * 7) % 13) as f32 * 0.1 - 0.6)
            .collect();
        let b: Vec<f32> = (0..n * k)
            .map(|i| ((i * 5) % 17) as f32 * 0.1 - 0.8)
            .collect();
        let mut c = vec![0.0f32; m * n];
        let flops = 2.0 * (m * n * k) as f64;
        let reps = 20;
        let time = |f: &mut dyn FnMut()| {
            let mut best = f64::INFINITY;
            for _ in 0..5 {
                let t = Instant::now();
                for _ in 0..reps {
                    f();
                }
                best = best.min(t.elapsed().as_secs_f64() / reps as f64);
            }
            best
        };
        let f32_s = time(&mut || pcam_core::gemm::matmul_a_bt(&mut c, &a, &b, m, n, k));
        let mut line = format!(
            "FKAConv GEMM {m}×{n}×{k}, 1 thread: f32 {:.0} GFLOP/s",
            flops / f32_s / 1e9
        );
        if pcam_core::gemm::bf16_available() {
            let packed = pcam_core::gemm::PackedBf16::new(&b, n, k);
            let mut pairs = Vec::new();
            let bf_s =
                time(&mut || pcam_core::gemm::matmul_a_bt_bf16(&mut c, &a, &packed, m, &mut pairs));
            line += &format!(
                ", bf16 ({}) {:.0} GFLOP/s ({:.2}x the f32 time)",
                pcam_core::gemm::bf16_kernel().unwrap_or("none"),
                flops / bf_s / 1e9,
                bf_s / f32_s
            );
        }
        println!("{line}");
    }
    fkaconv_layers(peak_1);
}

/// One FKAConv layer per width, timed whole (`FkaConv::forward_with`), one thread. Its
/// multiply-adds per point: the alignment MLP `K·(3·16 + 2·32·16)`, the projection `K·16·C` and the
/// kernel GEMM `16·C·C`.
fn fkaconv_layers(peak_1: f64) {
    use pcam_core::fkaconv::{FkaConv, Neighborhood, Scratch};
    let root = pcam_suite::repo_root();
    let weights =
        pcam_core::weights::Weights::from_file(&root.join("models/pcam-default.safetensors"))
            .expect("the bundled model");
    let cloud = pcam_core::io::read_point_cloud(&root.join("data/demo/bun000.ply")).expect("demo");
    let (n, k) = (4096usize, 32usize);
    let points: Vec<[f32; 3]> = pcam_core::sampling::random_sample(&cloud, n, 0)
        .iter()
        .map(|p| p.map(|v| v as f32 * 10.0))
        .collect();
    let table = pcam_core::knn::neighbor_table(&points, k).expect("kNN");
    let nb = Neighborhood::new(&points, table).expect("neighbourhood");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    println!(
        "FKAConv layers, N = {n}, K = {k}, 1 thread, pcam kernels: {}",
        pcam_core::kernel_level()
    );
    for (prefix, c) in [
        ("confid.encoder1.layers.1.enc1.network", 16usize),
        ("matcher.encoders.0.layers.1.enc1.network", 32),
        ("matcher.encoders.2.layers.1.enc1.network", 64),
        ("matcher.encoders.4.layers.1.enc1.network", 128),
    ] {
        let conv = FkaConv::from_weights(&weights, prefix);
        assert_eq!((conv.c_in, conv.c_out), (c, c), "{prefix}");
        let x: Vec<f32> = (0..n * c)
            .map(|i| ((i * 7) % 13) as f32 * 0.1 - 0.6)
            .collect();
        let mut scratch = Scratch::default();
        let best = pool.install(|| {
            let mut best = f64::INFINITY;
            for _ in 0..5 {
                let t = Instant::now();
                std::hint::black_box(conv.forward_with(&x, &nb, &mut scratch));
                best = best.min(t.elapsed().as_secs_f64());
            }
            best
        });
        let per_point = k * (3 * 16 + 2 * 32 * 16) + k * 16 * c + 16 * c * c;
        let gflops = 2.0 * (n * per_point) as f64 / best / 1e9;
        println!(
            "  C = {c:3}: {:.1} ms, {gflops:.0} GFLOP/s ({:.0} % of the 1-thread GEMM peak)",
            best * 1e3,
            100.0 * gflops / peak_1
        );
    }
}
