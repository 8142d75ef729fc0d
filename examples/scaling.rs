//! One full registration (kNN, network, confidence, Procrustes; no refinement) of the demo pair
//! at N = M = the given size, with the bundled model (`PCAM_BENCH_SYNTHETIC=1`: synthetic weights).
//! Prints the stage breakdown; run under `/usr/bin/time -v` for the peak RSS:
//! `cargo run --release --example scaling -- 4096 [repeats] [bf16]`. With `bf16` (a CPU with AMX
//! or AVX512-BF16) each repeat also runs `Precision::Bf16`, and the line gives both medians,
//! their ratio and the pose difference.
use pcam_core::RegisterOptions;
use std::time::Instant;

fn main() {
    // Inside the pool, as `pcam register` runs: parallel regions started from a thread outside
    // it block and wake per region (23 % of a 384-point pass on one thread in the scheduler).
    rayon::ThreadPoolBuilder::new()
        .build()
        .expect("thread pool")
        .install(run);
}

fn run() {
    let mut args = std::env::args().skip(1);
    let n: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(4096);
    let repeats: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(1);
    let with_bf16 = args.next().is_some_and(|s| s == "bf16");
    let dir = pcam_suite::repo_root().join("data/demo");
    let source = pcam_core::io::read_point_cloud(&dir.join("bun000.ply")).expect("demo source");
    let target = pcam_core::io::read_point_cloud(&dir.join("bun045.ply")).expect("demo target");
    println!("{}", pcam_suite::cpu_description());
    let (model, weights) = pcam_suite::bench_model();
    println!("weights: {weights}");
    let opts = RegisterOptions {
        num_points: n,
        ..RegisterOptions::default()
    };
    let mut totals = Vec::new();
    let mut bf16_totals = Vec::new();
    let mut pose_diff = (0.0f64, 0.0f64);
    for _ in 0..repeats {
        let t = Instant::now();
        let r = model
            .register(&source, &target, &opts)
            .expect("registration");
        let total = t.elapsed().as_secs_f64();
        totals.push(total);
        println!(
            "N = M = {}: total {:.3} s: {}",
            r.source_counts.sampled,
            total,
            pcam_suite::stage_breakdown(&r)
        );
        if with_bf16 {
            let bf16 = RegisterOptions {
                precision: pcam_core::Precision::Bf16,
                ..opts.clone()
            };
            let t = Instant::now();
            let b = model
                .register(&source, &target, &bf16)
                .expect("bf16 registration");
            let total = t.elapsed().as_secs_f64();
            bf16_totals.push(total);
            let angle = r
                .target_from_source
                .rotation
                .angle_to(&b.target_from_source.rotation);
            let shift = (r.target_from_source.translation.vector
                - b.target_from_source.translation.vector)
                .norm();
            pose_diff = (angle.to_degrees(), shift);
            println!(
                "  bf16 ({}): total {:.3} s: {}",
                pcam_core::gemm::bf16_kernel().unwrap_or("none"),
                total,
                pcam_suite::stage_breakdown(&b)
            );
        }
    }
    totals.sort_by(f64::total_cmp);
    println!(
        "median {:.3} s over {} run(s), {} threads",
        totals[totals.len() / 2],
        repeats,
        rayon::current_num_threads()
    );
    if !bf16_totals.is_empty() {
        bf16_totals.sort_by(f64::total_cmp);
        let (f, b) = (totals[totals.len() / 2], bf16_totals[bf16_totals.len() / 2]);
        println!(
            "bf16 median {b:.3} s = {:.2}x the f32 time; pose vs f32: {:.4}° and {:.2e} in translation",
            b / f,
            pose_diff.0,
            pose_diff.1
        );
    }
}
