//! The machine's f32 GEMM throughput with faer, for comparison with the engine's achieved rate:
//! `cargo run --release --example gemm_peak` (C = A·Bᵀ, A and B 4096×224, best of 5, 1 and 2
//! threads).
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
}
