//! Reading point-cloud files end to end: the tiny fixtures in `tests/fixtures/`, writer round
//! trips, and (when `../shared/data` sits beside the checkout) the real data files, whose
//! MANIFEST figures also check `evaluate_registration`, `isometry_from_matrix` and ICP.

use std::path::{Path, PathBuf};

use pcam_core::PcamError;
use pcam_core::io::{read_point_cloud, write_npy, write_ply, write_xyz};
use pcam_core::metrics::{
    evaluate_registration, isometry_from_matrix, rotation_error_deg, translation_error,
};
use pcam_core::refine::{IcpMethod, IcpOptions, icp};
use pcam_core::sampling::voxel_downsample;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn shared_data() -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
    p.is_dir().then_some(p)
}

#[test]
fn fixtures_read() {
    let tetra = read_point_cloud(&fixture("tetra_ascii.ply")).unwrap();
    assert_eq!(
        tetra,
        vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0]
        ]
    );
    assert_eq!(
        read_point_cloud(&fixture("points.xyz")).unwrap(),
        vec![[1.5, -2.0, 3.25], [0.5, 0.25, -0.125], [-1e-3, 200.0, 0.0]]
    );
    let pcd = read_point_cloud(&fixture("cloud_ascii.pcd")).unwrap();
    assert_eq!(pcd.len(), 3);
    assert_eq!(pcd[2], [10.0, 20.0, 30.0]);
    assert_eq!(
        read_point_cloud(&fixture("scan.pts")).unwrap(),
        vec![[0.5, 1.5, 2.5], [3.5, 4.5, 5.5]]
    );
    assert_eq!(
        read_point_cloud(&fixture("mesh_modelnet_header.off"))
            .unwrap()
            .len(),
        4
    );
    match read_point_cloud(&fixture("truncated_vertex_count.ply")) {
        Err(e @ PcamError::MalformedFile { .. }) => {
            let msg = e.to_string();
            assert!(
                msg.contains("truncated_vertex_count.ply") && msg.contains("truncated"),
                "{msg}"
            );
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn writers_round_trip_through_the_dispatcher() {
    let pts: Vec<[f64; 3]> = (0..100)
        .map(|i| {
            let t = i as f64 * 0.1;
            [t.cos(), t.sin(), 0.01 * t]
        })
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let ply = dir.path().join("c.ply");
    write_ply(&ply, &pts).unwrap();
    let back = read_point_cloud(&ply).unwrap();
    for (i, (a, b)) in back.iter().zip(&pts).enumerate() {
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() < 1e-6, "point {i}: {a:?} vs {b:?}");
        }
    }
    let xyz = dir.path().join("c.XYZ");
    write_xyz(&xyz, &pts).unwrap();
    assert_eq!(read_point_cloud(&xyz).unwrap(), pts);
    let npy = dir.path().join("c.npy");
    write_npy(&npy, &pts).unwrap();
    assert_eq!(read_point_cloud(&npy).unwrap(), pts);
}

fn matrix_from_16(fields: &[&str]) -> [[f64; 4]; 4] {
    let v: Vec<f64> = fields.iter().map(|s| s.parse().unwrap()).collect();
    assert_eq!(v.len(), 16);
    let mut m = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            m[i][j] = v[4 * i + j];
        }
    }
    m
}

/// The first data row of a MANIFEST pairs table, split on tabs.
fn first_pair(tsv: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(tsv).unwrap();
    text.lines()
        .nth(1)
        .unwrap()
        .split('\t')
        .map(String::from)
        .collect()
}

#[test]
fn shared_data_files_and_manifest_figures() {
    let Some(data) = shared_data() else {
        pcam_core::absent::absent("shared-data", "../shared/data is missing");
        return;
    };
    // Meshes and scans of every kind shipped.
    let zipper =
        read_point_cloud(&data.join("stanford_bunny/reconstruction/bun_zipper.ply")).unwrap();
    assert_eq!(zipper.len(), 35_947);
    assert_eq!(
        read_point_cloud(&data.join("stanford_bunny/reconstruction/bun_zipper_res4.ply"))
            .unwrap()
            .len(),
        453
    );
    for obj in ["teapot.obj", "spot.obj", "suzanne.obj"] {
        let p = data.join("objects/common_3d_test_models").join(obj);
        assert!(read_point_cloud(&p).unwrap().len() > 100, "{obj}");
    }
    // The manifest lists this ModelNet sample: it is part of the shared data.
    let off = data.join("objects/modelnet_samples/ModelNet10/sofa/train/sofa_0001.off");
    assert!(read_point_cloud(&off).unwrap().len() > 100);

    // 3DMatch: fraction of source points within 2.5 cm of the target after T.
    let row = first_pair(&data.join("3dmatch/pairs.tsv"));
    let frag = data.join("3dmatch/fragments").join(&row[1]);
    let src = read_point_cloud(&frag.join(format!("{}.ply", row[2]))).unwrap();
    let tgt = read_point_cloud(&frag.join(format!("{}.ply", row[3]))).unwrap();
    let fields: Vec<&str> = row[8].split_whitespace().collect();
    let t = isometry_from_matrix(&matrix_from_16(&fields)).unwrap();
    let q = evaluate_registration(&src, &tgt, &t, 0.025).unwrap();
    let expected: f64 = row[5].parse().unwrap();
    assert!(
        (q.fitness - expected).abs() < 0.002,
        "3DMatch fitness {} vs {expected}",
        q.fitness
    );

    // Bunny: fraction within 2 mm.
    let row = first_pair(&data.join("stanford_bunny/pairs.tsv"));
    let scans = data.join("stanford_bunny/range_scans");
    let src = read_point_cloud(&scans.join(format!("{}.ply", row[0]))).unwrap();
    let tgt = read_point_cloud(&scans.join(format!("{}.ply", row[1]))).unwrap();
    let fields: Vec<&str> = row[6].split_whitespace().collect();
    let t = isometry_from_matrix(&matrix_from_16(&fields)).unwrap();
    let q = evaluate_registration(&src, &tgt, &t, 0.002).unwrap();
    let expected: f64 = row[3].parse().unwrap();
    assert!(
        (q.fitness - expected).abs() < 0.002,
        "bunny fitness {} vs {expected}",
        q.fitness
    );

    // LiDAR pair: 71.9 % within 10 cm at T, 62.3 % at identity; ICP on 0.2 m voxels from
    // identity lands near T (the MANIFEST reports 0.33° and 1.7 cm for its own ICP).
    let lidar = data.join("lidar_pair_koide");
    let src = read_point_cloud(&lidar.join("source.ply")).unwrap();
    let tgt = read_point_cloud(&lidar.join("target.ply")).unwrap();
    let text = std::fs::read_to_string(lidar.join("T_target_source.txt")).unwrap();
    let fields: Vec<&str> = text.split_whitespace().collect();
    let t = isometry_from_matrix(&matrix_from_16(&fields)).unwrap();
    let at_t = evaluate_registration(&src, &tgt, &t, 0.1).unwrap();
    assert!((at_t.fitness - 0.719).abs() < 0.002, "{}", at_t.fitness);
    let at_id = evaluate_registration(&src, &tgt, &nalgebra::Isometry3::identity(), 0.1).unwrap();
    assert!((at_id.fitness - 0.623).abs() < 0.002, "{}", at_id.fitness);
    let s = voxel_downsample(&src, 0.2).unwrap();
    let g = voxel_downsample(&tgt, 0.2).unwrap();
    for method in [IcpMethod::PointToPoint, IcpMethod::PointToPlane] {
        let opts = IcpOptions {
            max_distance: 0.6,
            max_iterations: 60,
            method,
            ..IcpOptions::default()
        };
        let res = icp(&s, &g, &nalgebra::Isometry3::identity(), &opts).unwrap();
        let re = rotation_error_deg(
            res.target_from_source
                .rotation
                .to_rotation_matrix()
                .matrix(),
            t.rotation.to_rotation_matrix().matrix(),
        );
        let te = translation_error(
            &res.target_from_source.translation.vector,
            &t.translation.vector,
        );
        eprintln!(
            "lidar ICP {method:?}: {re:.3} deg, {te:.4} m, fitness {:.3}, {} iterations",
            res.fitness, res.iterations
        );
        assert!(re < 1.0 && te < 0.05, "{method:?}: {re} deg, {te} m");
    }
}
