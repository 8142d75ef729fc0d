//! Golden-pair tests of the bundled model (`models/pcam-default.safetensors`) on the demo pair,
//! two real Stanford bunny range scans 34° apart with scanner ground truth (sub-millimetre).
//! Thresholds are set from what the shipped model measured (see `models/pcam-default.md`), with
//! margin: they catch a regression of the engine or of the model file, not noise.

use nalgebra::Matrix4;
use pcam_core::metrics::{rotation_error_deg, translation_error};
use pcam_core::refine::IcpMethod;
use pcam_core::{Model, Point3, Refinement, RegisterOptions};

fn bundled() -> Model {
    Model::load(&pcam_suite::repo_root().join("models/pcam-default.safetensors"))
        .expect("bundled model")
}

fn demo() -> (Vec<Point3>, Vec<Point3>, Matrix4<f64>) {
    let dir = pcam_suite::repo_root().join("data/demo");
    let gt: Vec<f64> = std::fs::read_to_string(dir.join("bun000_to_bun045_gt.txt"))
        .unwrap()
        .split_whitespace()
        .map(|v| v.parse().unwrap())
        .collect();
    (
        pcam_core::io::read_point_cloud(&dir.join("bun000.ply")).unwrap(),
        pcam_core::io::read_point_cloud(&dir.join("bun045.ply")).unwrap(),
        Matrix4::from_row_slice(&gt),
    )
}

fn errors(r: &pcam_core::Registration, gt: &Matrix4<f64>) -> (f64, f64) {
    let m = r.target_from_source.to_homogeneous();
    let re = rotation_error_deg(
        &m.fixed_view::<3, 3>(0, 0).into(),
        &gt.fixed_view::<3, 3>(0, 0).into(),
    );
    let te = translation_error(
        &m.fixed_view::<3, 1>(0, 3).into(),
        &gt.fixed_view::<3, 1>(0, 3).into(),
    );
    (re, te)
}

fn icp() -> Refinement {
    Refinement::Icp {
        method: IcpMethod::PointToPoint,
        max_distance: 0.01,
    }
}

#[test]
fn bundled_model_registers_the_demo_pair() {
    let model = bundled();
    let (s, t, gt) = demo();
    let net = model.register(&s, &t, &RegisterOptions::default()).unwrap();
    let (re, te) = errors(&net, &gt);
    eprintln!(
        "network only: RE {re:.2}°, TE {te:.4} m, fitness {:.3}",
        net.fitness
    );
    assert!(
        re < 15.0 && te < 0.05,
        "network only: RE {re:.2}°, TE {te:.4} m"
    );

    let refined = model
        .register(
            &s,
            &t,
            &RegisterOptions {
                refinement: icp(),
                ..RegisterOptions::default()
            },
        )
        .unwrap();
    let (re, te) = errors(&refined, &gt);
    eprintln!(
        "with ICP (1 cm): RE {re:.2}°, TE {te:.4} m, fitness {:.3}",
        refined.fitness
    );
    assert!(
        re < 2.0 && te < 0.005,
        "with ICP: RE {re:.2}°, TE {te:.4} m"
    );
    assert!(refined.fitness > 0.8);
}

#[test]
fn swapping_source_and_target_gives_the_inverse() {
    let model = bundled();
    let (s, t, _) = demo();
    let opts = RegisterOptions {
        refinement: icp(),
        ..RegisterOptions::default()
    };
    let forward = model.register(&s, &t, &opts).unwrap().target_from_source;
    let backward = model.register(&t, &s, &opts).unwrap().target_from_source;
    let round_trip = backward * forward;
    let angle = round_trip.rotation.angle().to_degrees();
    let shift = round_trip.translation.vector.norm();
    eprintln!("round trip: {angle:.3}°, {shift:.5} m");
    assert!(
        angle < 2.0 && shift < 0.005,
        "round trip {angle:.3}°, {shift:.5} m"
    );
}
