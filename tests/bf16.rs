//! `Precision::Bf16` (AMX or AVX512-BF16 products, f32 accumulation) against the f32 path: the
//! encoder features on the parity vectors, and the pose on the demo pair with the bundled model.
//! On a CPU without bf16 the option must be refused with an error naming it, and the part is
//! reported absent (`pcam_core::absent`: a failure in CI unless `PCAM_ABSENT` names bf16).

use pcam_core::gemm::bf16_available;
use pcam_core::network::Intermediates;
use pcam_core::{Model, PcamError, Precision, RegisterOptions};
use pcam_suite::{ParityRun, max_scaled_error};

#[test]
fn bf16_features_follow_f32_within_the_rounding() {
    if !bf16_available() {
        pcam_core::absent::absent(
            "bf16",
            "this CPU has no bf16 kernel (AVX512-BF16 at AVX-512)",
        );
        return;
    }
    for run in ParityRun::all() {
        let ParityRun {
            case,
            network,
            source,
            target,
            nb_source: nb_s,
            nb_target: nb_t,
        } = &run;
        let features = |precision| {
            let mut inter = Intermediates::default();
            network.match_features_timed(
                source,
                target,
                nb_s,
                nb_t,
                Some(&mut inter),
                precision,
                &mut |_| {},
            );
            inter
        };
        let (f32_run, bf16_run) = (features(Precision::F32), features(Precision::Bf16));
        for l in 0..6 {
            for (a, b, cloud) in [
                (&f32_run.encoded_source[l], &bf16_run.encoded_source[l], "P"),
                (&f32_run.encoded_target[l], &bf16_run.encoded_target[l], "Q"),
            ] {
                // Relative RMS difference of the layer's features: each product rounds both
                // factors to 8 significant bits (2⁻⁸ ≈ 4e-3 relative), and the instance norms
                // re-scale every block.
                let (num, den) = a
                    .iter()
                    .zip(b.iter())
                    .fold((0.0f64, 0.0f64), |(n, d), (x, y)| {
                        (n + (*x as f64 - *y as f64).powi(2), d + (*x as f64).powi(2))
                    });
                let err = (num / den).sqrt();
                let (worst, at) = max_scaled_error(b, a);
                eprintln!(
                    "{}: encoder {l} {cloud}: relative RMS {err:.2e}, worst {worst:.2e} at {at}",
                    case.name
                );
                assert!(
                    err < 3e-2,
                    "{}: encoder {l} {cloud}: bf16 off f32 by {err:.3e} (relative RMS)",
                    case.name
                );
                assert!(
                    err > 1e-6,
                    "{}: encoder {l} {cloud}: bf16 did not run",
                    case.name
                );
            }
        }
    }
}

#[test]
fn bf16_pose_matches_f32_on_the_demo_pair() {
    let dir = pcam_suite::repo_root().join("data/demo");
    let source = pcam_core::io::read_point_cloud(&dir.join("bun000.ply")).unwrap();
    let target = pcam_core::io::read_point_cloud(&dir.join("bun045.ply")).unwrap();
    let model =
        Model::load(&pcam_suite::repo_root().join("models/pcam-default.safetensors")).unwrap();
    let f32_opts = RegisterOptions {
        num_points: 1024,
        ..RegisterOptions::default()
    };
    let bf16_opts = RegisterOptions {
        precision: Precision::Bf16,
        ..f32_opts.clone()
    };
    if !bf16_available() {
        match model.register(&source, &target, &bf16_opts) {
            Err(PcamError::InvalidOption { name, reason }) => {
                assert_eq!(name, "precision");
                assert!(reason.contains("BF16"), "{reason}");
            }
            other => panic!("bf16 on a CPU without it must be refused, got {other:?}"),
        }
        pcam_core::absent::absent(
            "bf16",
            "the refusal checked; the bf16 pose needs a bf16 CPU",
        );
        return;
    }
    let a = model.register(&source, &target, &f32_opts).unwrap();
    let b = model.register(&source, &target, &bf16_opts).unwrap();
    let angle = a
        .target_from_source
        .rotation
        .angle_to(&b.target_from_source.rotation)
        .to_degrees();
    let shift =
        (a.target_from_source.translation.vector - b.target_from_source.translation.vector).norm();
    let target32: Vec<[f32; 3]> = target.iter().map(|p| p.map(|v| v as f32)).collect();
    let extent = pcam_suite::extent(&target32);
    eprintln!(
        "bf16 vs f32: {angle:.4}°, translation {:.2e} of the extent",
        shift / extent
    );
    assert!(angle < 0.05, "bf16 pose off f32 by {angle}°");
    assert!(shift < 1e-3 * extent, "bf16 translation off f32 by {shift}");
    assert_ne!(a.weights_raw, b.weights_raw, "bf16 did not run");
}
