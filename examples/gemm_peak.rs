//! The machine's f32 GEMM throughput with faer, for comparison with the engine's achieved rate:
//! `cargo run --release --example gemm_peak` (C = A·Bᵀ, A and B 4096×224, best of 5, 1 and 2
//! threads); then the engine's own single-threaded product at the FKAConv kernel shapes (a block
//! of 256 points × 16·C_in against C_out × 16·C_in weights), f32 (faer) and bf16 (AVX512-BF16,
//! where the CPU has it).
use faer::{Accum, Mat, Par};
use std::time::Instant;

fn main() {
    println!("{}", pcam_suite::cpu_description());
    let (m, n, k) = (4096usize, 4096usize, 224usize);
    let a = Mat::<f32>::from_fn(m, k, |i, j| ((i * 7 + j * 3) % 13) as f32 * 0.1);
    let b = Mat::<f32>::from_fn(n, k, |i, j| ((i * 5 + j * 11) % 17) as f32 * 0.1);
    let mut c = Mat::<f32>::zeros(m, n);
    let flops = 2.0 * (m * n * k) as f64;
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
}
