//! Times the network forward on random clouds with synthetic weights:
//! `cargo run --release --example forward_timing -- 4096`.
use pcam_core::MatchMap;
use pcam_core::fkaconv::Neighborhood;
use pcam_core::knn::neighbor_table;
use pcam_core::network::Network;
use pcam_core::weights::Weights;
use std::time::Instant;

fn main() {
    let n: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(1024);
    let mut state = 1u64;
    let mut rnd = || {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((state >> 40) as f32) / (1u64 << 24) as f32
    };
    let p: Vec<[f32; 3]> = (0..n).map(|_| [rnd(), rnd(), rnd()]).collect();
    let q: Vec<[f32; 3]> = (0..n).map(|_| [rnd(), rnd(), rnd()]).collect();
    let net = Network::from_weights(&Weights::synthetic(1));
    let t = Instant::now();
    let nb_p = Neighborhood::new(&p, neighbor_table(&p, 32).unwrap());
    let nb_q = Neighborhood::new(&q, neighbor_table(&q, 32).unwrap());
    println!("knn {:.3}s", t.elapsed().as_secs_f64());
    let t = Instant::now();
    let comb = net.match_features(&p, &q, &nb_p, &nb_q, None);
    println!("matcher {:.3}s", t.elapsed().as_secs_f64());
    let t = Instant::now();
    let (m, _) = comb.matches(&q, MatchMap::Soft);
    println!("map {:.3}s", t.elapsed().as_secs_f64());
    let t = Instant::now();
    let w = net.confidence(&p, &m, &nb_p);
    println!("confidence {:.3}s (w0 {})", t.elapsed().as_secs_f64(), w[0]);
}
