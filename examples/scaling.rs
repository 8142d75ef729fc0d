//! One full registration (kNN, network, confidence, Procrustes; no refinement) of the demo pair
//! at N = M = the given size, with the bundled model (`PCAM_BENCH_SYNTHETIC=1`: synthetic weights).
//! Prints the stage breakdown; run under `/usr/bin/time -v` for the peak RSS:
//! `cargo run --release --example scaling -- 4096 [repeats]`.
use pcam_core::RegisterOptions;
use std::time::Instant;

fn main() {
    let mut args = std::env::args().skip(1);
    let n: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(4096);
    let repeats: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(1);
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
    }
    totals.sort_by(f64::total_cmp);
    println!(
        "median {:.3} s over {} run(s), {} threads",
        totals[totals.len() / 2],
        repeats,
        rayon::current_num_threads()
    );
}
