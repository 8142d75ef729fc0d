//! Full registrations (kNN, network, confidence, Procrustes; no refinement) at N = M = 1024 and
//! 4096 on two real bunny range scans, with the bundled model (`PCAM_BENCH_SYNTHETIC=1`:
//! synthetic weights). `cargo bench --bench register`; stage breakdown printed once per size.

use criterion::{Criterion, criterion_group, criterion_main};
use pcam_core::{Point3, RegisterOptions};
use std::hint::black_box;

fn clouds() -> (Vec<Point3>, Vec<Point3>) {
    let root = pcam_suite::repo_root();
    let demo = root.join("data/demo");
    let (a, b) = (demo.join("bun000.ply"), demo.join("bun045.ply"));
    let read = |p: &std::path::Path| pcam_core::io::read_point_cloud(p).expect("demo cloud");
    (read(&a), read(&b))
}

fn bench(c: &mut Criterion) {
    println!("{}", pcam_suite::cpu_description());
    let (model, weights) = pcam_suite::bench_model();
    println!("weights: {weights}");
    let (source, target) = clouds();
    // Each registration runs inside the pool, as `pcam register` runs it (a parallel region
    // started outside the pool blocks and wakes its caller per region).
    let pool = rayon::ThreadPoolBuilder::new()
        .build()
        .expect("thread pool");
    let mut group = c.benchmark_group("register");
    group.sample_size(10);
    for n in [1024usize, 4096] {
        let opts = RegisterOptions {
            num_points: n,
            ..RegisterOptions::default()
        };
        let r = model
            .register(&source, &target, &opts)
            .expect("registration");
        println!("N = M = {n}: {}", pcam_suite::stage_breakdown(&r));
        group.bench_function(format!("N=M={n}"), |b| {
            b.iter(|| pool.install(|| black_box(model.register(&source, &target, &opts).unwrap())))
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
