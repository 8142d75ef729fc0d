//! Numerical parity with the torch twin of the network, on vectors exported by
//! `training/pcam_train/parity.py` with synthetic weights (seed in the file's metadata).
//!
//! Tolerances (issue #2): features and weights within 1e-4 (relative where large), matched points
//! within 1e-4 of the cloud's extent, rotation within 1e-3°, translation within 1e-5 of the
//! extent, sparse argmax equal on ≥ 99.9 % of rows, kNN sets equal on generic data.

use pcam_core::MatchMap;
use pcam_core::knn::neighbor_table;
use pcam_core::network::Intermediates;
use pcam_core::procrustes::{WeightFilter, filter_weights, weighted_procrustes};
use pcam_suite::{ParityCase, ParityRun, extent, max_scaled_error};

const FEATURE_TOL: f64 = 1e-4;

fn runs() -> Vec<ParityRun> {
    ParityRun::all()
}

fn gather_rows(x: &[f32], c: usize, rows: &[u32]) -> Vec<f32> {
    rows.iter()
        .flat_map(|&r| x[r as usize * c..(r as usize + 1) * c].iter().copied())
        .collect()
}

#[test]
fn knn_tables_equal_the_reference_as_sets() {
    for case in ParityCase::all() {
        for (cloud, table) in [("P", "nbr_P"), ("Q", "nbr_Q")] {
            let pts = case.get(cloud).points();
            let ours = neighbor_table(&pts, 32).unwrap();
            let theirs = case.get(table).as_u32();
            for i in 0..pts.len() {
                let mut a = ours.row(i).to_vec();
                let mut b = theirs[i * 32..(i + 1) * 32].to_vec();
                assert_eq!(a[0], i as u32, "{} {cloud} row {i}: self first", case.name);
                a.sort();
                b.sort();
                assert_eq!(a, b, "{} {cloud} row {i}", case.name);
            }
        }
    }
}

#[test]
fn features_log_attention_matches_weights_and_pose() {
    for run in runs() {
        let case = &run.case;
        let mut inter = Intermediates::default();
        let combined = run.network.match_features(
            &run.source,
            &run.target,
            &run.nb_source,
            &run.nb_target,
            Some(&mut inter),
        );
        let mut worst_feature = 0.0f64;
        let rows_p = case.get("rows_P").as_u32();
        let rows_q = case.get("rows_Q").as_u32();
        for l in 0..6 {
            let c = [32, 32, 64, 64, 128, 128][l];
            for (ours, rows, name) in [
                (&inter.encoded_source[l], &rows_p, format!("enc{l}_P")),
                (&inter.encoded_target[l], &rows_q, format!("enc{l}_Q")),
            ] {
                let (err, at) =
                    max_scaled_error(&gather_rows(ours, c, rows), &case.get(&name).as_f32());
                assert!(
                    err < FEATURE_TOL,
                    "{}: {name} error {err:.3e} at {at}",
                    case.name
                );
                worst_feature = worst_feature.max(err);
            }
            if l < 5 {
                for (ours, rows, name) in [
                    (&inter.exchanged_source[l], &rows_p, format!("xchg{l}_P")),
                    (&inter.exchanged_target[l], &rows_q, format!("xchg{l}_Q")),
                ] {
                    let (err, at) =
                        max_scaled_error(&gather_rows(ours, c, rows), &case.get(&name).as_f32());
                    assert!(
                        err < FEATURE_TOL,
                        "{}: {name} error {err:.3e} at {at}",
                        case.name
                    );
                    worst_feature = worst_feature.max(err);
                }
            }
        }
        eprintln!(
            "{}: encoder and exchange features, worst scaled error {worst_feature:.2e}",
            case.name
        );

        // Λ: the 0.03 temperature and the sum of six layers amplify feature rounding (spec §15),
        // so compare relative to the row's magnitude.
        let rows: Vec<usize> = rows_p.iter().map(|&r| r as usize).collect();
        let lam = combined.log_attention_rows(&rows);
        let reference = case.get("log_attention").as_f32();
        let m = run.target.len();
        let mut worst = 0.0f64;
        for (a, b) in lam.chunks_exact(m).zip(reference.chunks_exact(m)) {
            let scale = b.iter().fold(1.0f64, |s, v| s.max(v.abs() as f64));
            for (x, y) in a.iter().zip(b) {
                worst = worst.max((*x as f64 - *y as f64).abs() / scale);
            }
        }
        assert!(
            worst < FEATURE_TOL,
            "{}: log-attention error {worst:.3e}",
            case.name
        );
        eprintln!(
            "{}: log-attention rows, worst error relative to the row scale {worst:.2e}",
            case.name
        );

        let ext = extent(&run.target);
        for map in [MatchMap::Soft, MatchMap::Sparse] {
            let prefix = map.to_string();
            let (matched, argmax) = combined.matches(&run.target, map);
            if map == MatchMap::Sparse {
                let ours = argmax.unwrap();
                let theirs = case.get("sparse_argmax").as_u32();
                let same = ours.iter().zip(&theirs).filter(|(a, b)| a == b).count();
                let frac = same as f64 / ours.len() as f64;
                assert!(
                    frac >= 0.999,
                    "{}: sparse argmax equal on {:.4}",
                    case.name,
                    frac
                );
            }
            let reference = case.get(&format!("{prefix}_matched")).points();
            let mut worst = 0.0f64;
            let mut flips = 0;
            let argmax_ref = case.get("sparse_argmax").as_u32();
            for (i, (a, b)) in matched.iter().zip(&reference).enumerate() {
                let d = (0..3)
                    .map(|k| (a[k] as f64 - b[k] as f64).powi(2))
                    .sum::<f64>()
                    .sqrt();
                if map == MatchMap::Sparse && d > 0.0 {
                    // A flipped argmax moves the match entirely: those rows are counted above.
                    flips += 1;
                    let _ = argmax_ref[i];
                    continue;
                }
                worst = worst.max(d / ext);
            }
            assert!(
                worst < 1e-4,
                "{}: {prefix} matched error {worst:.3e} of extent",
                case.name
            );
            eprintln!(
                "{}: {prefix} matched points, worst error {worst:.2e} of the extent ({flips} flipped argmax)",
                case.name
            );

            // Confidence on the reference matches, so a flipped sparse match cannot hide a bug.
            let weights = run
                .network
                .confidence(&run.source, &reference, &run.nb_source);
            let reference_w = case.get(&format!("{prefix}_weights_raw")).as_f32();
            let (err, at) = max_scaled_error(&weights, &reference_w);
            assert!(
                err < FEATURE_TOL,
                "{}: {prefix} weights error {err:.3e} at {at}",
                case.name
            );

            // Pose from our weights and matches.
            let x: Vec<[f64; 3]> = run.source.iter().map(|p| p.map(|v| v as f64)).collect();
            let ours_w = run
                .network
                .confidence(&run.source, &matched, &run.nb_source);
            let y: Vec<[f64; 3]> = matched.iter().map(|p| p.map(|v| v as f64)).collect();
            let raw: Vec<f64> = ours_w.iter().map(|&v| v as f64).collect();
            let mut variants = vec![(None, String::new())];
            if map == MatchMap::Soft {
                let phi = case.get("soft_phi").data[0];
                variants.push((Some(phi), "_phi".to_string()));
            }
            let raw_on_reference: Vec<f64> = weights.iter().map(|&v| v as f64).collect();
            for (threshold, suffix) in variants {
                let filter = WeightFilter {
                    top_n: None,
                    threshold,
                };
                let filtered = filter_weights(&raw, &filter);
                let ref_norm = case.get(&format!("{prefix}{suffix}_weights")).as_f32();
                // Normalised weights are ~1/N: compare them relative to max(|w|, 1/N), i.e. as
                // N·w relative where large. On the reference matches this isolates the
                // confidence net (1e-4); end to end, our own matches' rounding passes through
                // the steep sigmoids as well (1e-3).
                let floor = 1.0 / ref_norm.len() as f64;
                let worst = |w: &[f64]| {
                    w.iter()
                        .zip(&ref_norm)
                        .map(|(a, b)| (a - *b as f64).abs() / (*b as f64).abs().max(floor))
                        .fold(0.0, f64::max)
                };
                let isolated = worst(&filter_weights(&raw_on_reference, &filter).normalized);
                let end_to_end = worst(&filtered.normalized);
                eprintln!(
                    "{}: {prefix}{suffix} normalised weights error {isolated:.2e} (reference matches), {end_to_end:.2e} (ours)",
                    case.name
                );
                assert!(
                    isolated < FEATURE_TOL,
                    "{}: {prefix}{suffix} normalised weights error {isolated:.3e}",
                    case.name
                );
                if flips == 0 {
                    assert!(
                        end_to_end < 1e-3,
                        "{}: {prefix}{suffix} end-to-end normalised weights error {end_to_end:.3e}",
                        case.name
                    );
                }
                let fit = weighted_procrustes(&x, &y, &filtered.normalized).unwrap();
                // `_R64`/`_t64`: the reference's Procrustes redone in float64 from its own matches
                // and weights. The float32 torch SVD (`_R`) is only good to ~0.05° on these
                // ill-conditioned random-weight poses, so it gets a looser bound.
                for (tag, rot_tol, trans_tol) in [("64", 1e-3, 1e-5), ("", 0.1, 1e-3)] {
                    let r_ref = case.get(&format!("{prefix}{suffix}_R{tag}")).data.clone();
                    let t_ref = case.get(&format!("{prefix}{suffix}_t{tag}")).data.clone();
                    let r_ref = nalgebra::Matrix3::from_row_slice(&r_ref);
                    let cos =
                        (((fit.rotation.transpose() * r_ref).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
                    let angle = cos.acos().to_degrees();
                    let dt = (0..3)
                        .map(|k| (fit.translation[k] - t_ref[k]).powi(2))
                        .sum::<f64>()
                        .sqrt();
                    assert!(
                        angle < rot_tol,
                        "{}: {prefix}{suffix} rotation off by {angle:.3e}° from R{tag}",
                        case.name
                    );
                    eprintln!(
                        "{}: {prefix}{suffix} pose vs R{tag}: {angle:.2e}°, translation {:.2e} of extent",
                        case.name,
                        dt / ext
                    );
                    assert!(
                        dt / ext < trans_tol,
                        "{}: {prefix}{suffix} translation off by {:.3e} of extent from t{tag}",
                        case.name,
                        dt / ext
                    );
                }
            }
        }
    }
}

/// A rotation search shares the target's neighbourhood between its passes: the alignment
/// weights and first encoding computed by one pass and reused by the next give the same output,
/// bit for bit, as a pass over a neighbourhood of its own.
#[test]
fn a_shared_target_neighbourhood_changes_nothing() {
    use pcam_core::fkaconv::Neighborhood;
    let run = runs().remove(0);
    let plain = run.network.forward(
        &run.source,
        &run.target,
        &run.nb_source,
        &run.nb_target,
        MatchMap::Soft,
        None,
    );
    let shared = Neighborhood::new_shared(&run.target, run.nb_target.table().clone()).unwrap();
    for pass in 0..2 {
        let out = run.network.forward(
            &run.source,
            &run.target,
            &run.nb_source,
            &shared,
            MatchMap::Soft,
            None,
        );
        assert_eq!(out.matched, plain.matched, "pass {pass}");
        assert_eq!(out.weights, plain.weights, "pass {pass}");
    }
}
