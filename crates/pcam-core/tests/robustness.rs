//! Bad input at the engine level: every file and cloud of docs/robustness.md's table gets its
//! typed error, the readers' memory guard refuses a 10^7-point header before parsing, weights of
//! the wrong layout are refused, and clouds near 1e7 register as well as near the origin
//! (they are moved near it in float64 before anything is rounded to float32).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Instant;

use nalgebra::{Isometry3, Matrix3, Vector3};
use pcam_core::io::{self, PointCloudFormat, parse_point_cloud, parse_point_cloud_limited};
use pcam_core::refine::IcpMethod;
use pcam_core::weights::Weights;
use pcam_core::{Model, PcamError, Point3, Refinement, RegisterOptions};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn demo() -> &'static (Vec<Point3>, Vec<Point3>) {
    static DEMO: OnceLock<(Vec<Point3>, Vec<Point3>)> = OnceLock::new();
    DEMO.get_or_init(|| {
        let d = repo().join("data/demo");
        (
            io::read_point_cloud(&d.join("bun000.ply")).unwrap(),
            io::read_point_cloud(&d.join("bun045.ply")).unwrap(),
        )
    })
}

fn demo_gt() -> Isometry3<f64> {
    let text = std::fs::read_to_string(repo().join("data/demo/bun000_to_bun045_gt.txt")).unwrap();
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect();
    let r = Matrix3::from_fn(|i, j| v[4 * i + j]);
    pcam_core::register::isometry_from_parts(&r, &Vector3::new(v[3], v[7], v[11]))
}

/// The bundled default model: the far-from-origin test needs a model that actually registers.
fn bundled() -> &'static Model {
    static M: OnceLock<Model> = OnceLock::new();
    M.get_or_init(|| Model::load(&repo().join("models/pcam-default.safetensors")).unwrap())
}

fn synthetic() -> &'static Model {
    static M: OnceLock<Model> = OnceLock::new();
    M.get_or_init(|| Model::from_weights(&Weights::synthetic(1234)))
}

fn moved(points: &[Point3], d: [f64; 3]) -> Vec<Point3> {
    points
        .iter()
        .map(|p| [p[0] + d[0], p[1] + d[1], p[2] + d[2]])
        .collect()
}

/// Rotation angle (degrees) and translation distance between two isometries.
fn difference(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let angle = a.rotation.angle_to(&b.rotation).to_degrees();
    (angle, (a.translation.vector - b.translation.vector).norm())
}

/// `T` estimated on clouds moved by `s` (both), expressed for the unmoved clouds: `S⁻¹ T S`.
fn back_to_origin(t: &Isometry3<f64>, s: [f64; 3]) -> Isometry3<f64> {
    let s = Vector3::from(s);
    let tr = t.translation.vector + t.rotation * s - s;
    Isometry3::from_parts(tr.into(), t.rotation)
}

#[test]
fn clouds_near_1e7_register_like_the_same_clouds_near_the_origin() {
    let (s, t) = demo();
    let model = bundled();
    let gt = demo_gt();
    let opts = RegisterOptions {
        num_points: 1024,
        ..RegisterOptions::default()
    };
    let near = model.register(s, t, &opts).unwrap();
    let (re_near, te_near) = difference(&near.target_from_source, &gt);

    // Why: float32 has a spacing of 1 at 1.2e7, so the 25 cm bunny would collapse onto a few
    // lattice points if it were rounded there.
    let far_shift = [1.234_567_8e7, -9.876_543_2e6, 4.4e6];
    let mut lattice: Vec<[u32; 3]> = moved(s, far_shift)
        .iter()
        .map(|p| p.map(|v| (v as f32).to_bits()))
        .collect();
    lattice.sort_unstable();
    lattice.dedup();
    assert!(
        lattice.len() < 30,
        "{} distinct float32 points",
        lattice.len()
    );

    // A shift by a multiple of the offset's period (0.5 here): the network sees the same clouds
    // (up to the float64 rounding of p + s), so the result is the same motion.
    let grid_shift = [8_388_608.0, -8_388_608.0, 8_388_608.0];
    let far = model
        .register(&moved(s, grid_shift), &moved(t, grid_shift), &opts)
        .unwrap();
    let (dr, dt) = difference(
        &back_to_origin(&far.target_from_source, grid_shift),
        &near.target_from_source,
    );
    eprintln!("grid shift 2^23: rotation differs by {dr:.3e}°, translation by {dt:.3e} m");
    assert!(dr < 1e-4 && dt < 1e-5, "{dr}° {dt} m");
    assert!(
        (far.fitness - near.fitness).abs() < 1e-3,
        "{} vs {}",
        far.fitness,
        near.fitness
    );

    // Any other shift near 1e7: the network sees the clouds moved by less than the period; the
    // accuracy against the ground truth stays that of the clouds at the origin.
    let far = model
        .register(&moved(s, far_shift), &moved(t, far_shift), &opts)
        .unwrap();
    let (re_far, te_far) = difference(&back_to_origin(&far.target_from_source, far_shift), &gt);
    eprintln!(
        "near: RE {re_near:.3}° TE {:.2} mm; shift {far_shift:?}: RE {re_far:.3}° TE {:.2} mm",
        te_near * 1e3,
        te_far * 1e3
    );
    assert!(
        re_far < re_near + 1.0 && te_far < te_near + 0.005,
        "RE {re_far} TE {te_far}"
    );
    // The returned points are in the input frame.
    let p = far.source_points[0];
    assert!((0..3).all(|k| (p[k] - far_shift[k]).abs() < 1.0), "{p:?}");
}

#[test]
fn icp_near_1e7_matches_icp_near_the_origin() {
    let (s, t) = demo();
    let opts = RegisterOptions {
        num_points: 512,
        refinement: Refinement::Icp {
            method: IcpMethod::PointToPoint,
            max_distance: 0.01,
        },
        ..RegisterOptions::default()
    };
    let model = bundled();
    let near = model.register(s, t, &opts).unwrap();
    let shift = [8_388_608.0, 8_388_608.0, -8_388_608.0];
    let far = model
        .register(&moved(s, shift), &moved(t, shift), &opts)
        .unwrap();
    let (dr, dt) = difference(
        &back_to_origin(&far.target_from_source, shift),
        &near.target_from_source,
    );
    eprintln!("ICP at 2^23: rotation differs by {dr:.3e}°, translation by {dt:.3e} m");
    assert!(dr < 1e-3 && dt < 1e-5, "{dr}° {dt} m");
}

fn bytes_of(header: &str, body: &[u8]) -> Vec<u8> {
    let mut v = header.as_bytes().to_vec();
    v.extend_from_slice(body);
    v
}

/// The parse error for `bytes`, as the one line a user sees.
fn parse_error(bytes: &[u8], format: PointCloudFormat) -> PcamError {
    match parse_point_cloud(bytes, format) {
        Ok(p) => panic!("{format:?} parsed {} points from bad input", p.len()),
        Err(e) => e,
    }
}

fn assert_malformed(bytes: &[u8], format: PointCloudFormat, expect: &str) {
    let e = parse_error(bytes, format);
    assert!(
        matches!(e, PcamError::MalformedFile { .. }),
        "{format:?}: {e:?}"
    );
    assert!(
        e.to_string().contains(expect),
        "{format:?}: '{e}' lacks '{expect}'"
    );
    assert_eq!(e.to_string().lines().count(), 1);
}

const XYZ_HEADER: &str = "property float x\nproperty float y\nproperty float z\n";

#[test]
fn bad_files_are_malformed_file_errors() {
    use PointCloudFormat::*;
    let floats: Vec<u8> = (0..30)
        .flat_map(|i| (i as f32 * 0.1).to_le_bytes())
        .collect();
    let ply_bin = |n: usize| {
        format!(
            "ply\nformat binary_little_endian 1.0\nelement vertex {n}\n{XYZ_HEADER}end_header\n"
        )
    };
    // Truncated binary PLY: 10 vertices declared, 9.5 present.
    assert_malformed(
        &bytes_of(&ply_bin(10), &floats[..114]),
        Ply,
        "truncated data",
    );
    // Header that lies about the count: 8 declared, 10 present.
    assert_malformed(
        &bytes_of(&ply_bin(8), &floats[..120]),
        Ply,
        "more bytes follow",
    );
    // Header that lies about the types: double declared, float stored.
    let doubles = "ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty double x\nproperty double y\nproperty double z\nend_header\n";
    assert_malformed(&bytes_of(doubles, &floats[..120]), Ply, "truncated data");
    // ASCII PLY that lies about its count, and one with a word in the data.
    let ascii = |n: usize, body: &str| {
        format!("ply\nformat ascii 1.0\nelement vertex {n}\n{XYZ_HEADER}end_header\n{body}")
    };
    assert_malformed(ascii(5, "0 0 0\n1 0 0\n").as_bytes(), Ply, "PLY");
    assert_malformed(ascii(2, "0 0 0\n1 zero 0\n").as_bytes(), Ply, "line 9");
    assert_malformed(ascii(2, "0 0 0\n1 nan 0\n").as_bytes(), Ply, "NaN");
    // Binary NaN / infinity get through the PLY parser and are caught after it.
    let mut nan = floats[..36].to_vec();
    nan[16..20].copy_from_slice(&f32::NAN.to_le_bytes());
    assert_malformed(&bytes_of(&ply_bin(3), &nan), Ply, "non-finite coordinate");
    nan[16..20].copy_from_slice(&f32::INFINITY.to_le_bytes());
    assert_malformed(
        &bytes_of(&ply_bin(3), &nan),
        Ply,
        "point 1 has a non-finite",
    );
    // ASCII garbage in every format.
    let garbage = b"Lorem ipsum dolor sit amet,\nconsectetur adipiscing elit\n\x01\x02 and so on\n";
    assert_malformed(garbage, Ply, "magic");
    assert_malformed(garbage, Pcd, "unknown entry");
    assert_malformed(garbage, Text, "cannot parse");
    assert_malformed(garbage, Off, "not an OFF header");
    assert_malformed(garbage, Npy, "magic");
    assert_malformed(b"\xff\xfe not utf-8", Text, "not UTF-8");
    // Empty input.
    for f in [Ply, Pcd, Text, Npy, KittiBin, Off, Obj] {
        let e = parse_error(b"", f);
        assert!(matches!(e, PcamError::MalformedFile { .. }), "{f:?}: {e}");
    }
    // NaN and infinity in text formats.
    assert_malformed(b"0 0 0\n1 0 0\nnan 1 0\n", Text, "non-finite");
    assert_malformed(b"0 0 0\n1 0 inf\n", Text, "non-finite");
    assert_malformed(b"0 0 0\n1 0 1e999\n", Text, "non-finite");
    let pcd = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA ascii\n";
    assert_malformed(
        format!("{pcd}0 0 0\n1 0 0\n").as_bytes(),
        Pcd,
        "truncated data",
    );
    assert_malformed(
        format!("{pcd}0 0 0\n1 0 0\n0 -inf 0\n").as_bytes(),
        Pcd,
        "non-finite",
    );
    let pcd_bin = pcd.replace("DATA ascii", "DATA binary");
    assert_malformed(&bytes_of(&pcd_bin, &floats[..30]), Pcd, "truncated data");
    assert_malformed(
        &bytes_of(&pcd_bin, &floats[..72]),
        Pcd,
        "bytes follow the header",
    );
    assert_malformed(b"5\n0 0 0\n1 1 1\n", Text, "declares 5 points");
}

#[test]
fn missing_file_and_directory_are_io_errors() {
    let dir = tempfile::tempdir().unwrap();
    let e = io::read_point_cloud(&dir.path().join("missing.ply")).unwrap_err();
    assert!(
        matches!(e, PcamError::Io { .. }) && e.to_string().contains("missing.ply"),
        "{e}"
    );
    let sub = dir.path().join("folder.ply");
    std::fs::create_dir(&sub).unwrap();
    let e = io::read_point_cloud(&sub).unwrap_err();
    assert!(
        matches!(e, PcamError::Io { .. }) && e.to_string().contains("directory"),
        "{e}"
    );
    let e = io::read_point_cloud(&dir.path().join("x.las")).unwrap_err();
    assert!(
        matches!(
            e,
            PcamError::Io { .. } | PcamError::UnsupportedFormat { .. }
        ),
        "{e}"
    );
}

/// A header or file that declares 10^7 points is refused by the guard before any point is
/// parsed (and without the 10^7 points existing: the files below are a few bytes long).
#[test]
fn the_memory_guard_refuses_declared_counts_before_parsing() {
    use PointCloudFormat::*;
    let ten_million = 10_000_000usize;
    let limit = 1000;
    let check = |bytes: &[u8], f: PointCloudFormat, expect: usize| {
        let clock = Instant::now();
        match parse_point_cloud_limited(bytes, f, limit) {
            Err(PcamError::TooManyPoints {
                num_points,
                limit: l,
                ..
            }) => {
                assert_eq!((num_points, l), (expect, limit), "{f:?}");
            }
            other => panic!("{f:?}: {other:?}"),
        }
        assert!(clock.elapsed().as_secs_f64() < 0.5);
    };
    for enc in ["ascii", "binary_little_endian", "binary_big_endian"] {
        let h = format!(
            "ply\nformat {enc} 1.0\nelement vertex {ten_million}\n{XYZ_HEADER}end_header\n0 0 0\n"
        );
        check(h.as_bytes(), Ply, ten_million);
    }
    let pcd = format!(
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {ten_million}\nHEIGHT 1\nPOINTS {ten_million}\nDATA binary\n"
    );
    check(pcd.as_bytes(), Pcd, ten_million);
    check(
        format!("OFF\n{ten_million} 0 0\n0 0 0\n").as_bytes(),
        Off,
        ten_million,
    );
    check(
        format!("{ten_million}\n0 0 0\n").as_bytes(),
        Text,
        ten_million,
    );
    let dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({ten_million}, 3), }}");
    let mut npy = b"\x93NUMPY\x01\x00".to_vec();
    let padded = format!("{dict:<118}\n");
    npy.extend_from_slice(&(padded.len() as u16).to_le_bytes());
    npy.extend_from_slice(padded.as_bytes());
    check(&npy, Npy, ten_million);
    // Formats without a count: the points are counted, and those past the limit not parsed.
    let lines: String = (0..1500).map(|i| format!("{i} 0 1\n")).collect();
    check(lines.as_bytes(), Text, 1500);
    let obj: String = (0..1200)
        .map(|i| format!("v {i} 0 1\nvn 0 0 1\n"))
        .collect();
    check(obj.as_bytes(), Obj, 1200);
    check(&vec![0u8; 16 * 1001], KittiBin, 1001);
    // At the limit, the file reads.
    let at_limit: String = (0..limit).map(|i| format!("{i} 0 1\n")).collect();
    assert_eq!(
        parse_point_cloud_limited(at_limit.as_bytes(), Text, limit)
            .unwrap()
            .len(),
        limit
    );
}

/// A real 10^7-point binary PLY (120 MB, in a temporary folder): the reader's guard refuses it
/// from its header; with the guard above its size it reads, and the registration's own guard
/// (`max_input_points`) refuses it before any work.
#[test]
fn a_real_ten_million_point_file_is_guarded() {
    let n = 10_000_000usize;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("big.ply");
    let clock = Instant::now();
    {
        use std::io::Write;
        let mut f = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
        write!(
            f,
            "ply\nformat binary_little_endian 1.0\nelement vertex {n}\n{XYZ_HEADER}end_header\n"
        )
        .unwrap();
        let mut buf = Vec::with_capacity(12 * 65536);
        for i in 0..n {
            let v = i as f32 * 1e-6;
            for c in [v, (i % 1000) as f32 * 1e-3, 0.5] {
                buf.extend_from_slice(&c.to_le_bytes());
            }
            if buf.len() >= 12 * 65536 {
                f.write_all(&buf).unwrap();
                buf.clear();
            }
        }
        f.write_all(&buf).unwrap();
    }
    let written = clock.elapsed().as_secs_f64();
    let clock = Instant::now();
    let e = io::read_point_cloud_limited(&path, n - 1).unwrap_err();
    let refused = clock.elapsed().as_secs_f64();
    assert!(
        matches!(e, PcamError::TooManyPoints { num_points, .. } if num_points == n),
        "{e}"
    );
    let clock = Instant::now();
    let points = io::read_point_cloud_limited(&path, n).unwrap();
    let read = clock.elapsed().as_secs_f64();
    assert_eq!(points.len(), n);
    let opts = RegisterOptions {
        max_input_points: 5_000_000,
        ..RegisterOptions::default()
    };
    let e = synthetic()
        .register(&points, &points[..1000], &opts)
        .unwrap_err();
    assert!(
        matches!(e, PcamError::TooManyPoints { which: "source", num_points, limit: 5_000_000 } if num_points == n),
        "{e}"
    );
    eprintln!(
        "10^7 points: written in {written:.2} s, refused by the header guard in {refused:.3} s, read in {read:.2} s"
    );
}

#[test]
fn degenerate_clouds_are_typed_errors() {
    let model = synthetic();
    let (s, t) = demo();
    let opts = RegisterOptions {
        num_points: 256,
        ..RegisterOptions::default()
    };
    let degenerate = |e: PcamError, expect: &str| {
        assert!(matches!(e, PcamError::DegenerateGeometry { .. }), "{e:?}");
        assert!(e.to_string().contains(expect), "'{e}' lacks '{expect}'");
    };
    let same = vec![[0.1, 0.2, 0.3]; 500];
    degenerate(
        model.register(&same, t, &opts).unwrap_err(),
        "all 500 points of the source cloud are identical",
    );
    degenerate(
        model.register(s, &same[..1], &opts).unwrap_err(),
        "the target cloud has a single point",
    );
    // Five places repeated: fewer distinct points than neighbours, whatever the voxel.
    let five: Vec<Point3> = (0..1000)
        .map(|i| {
            let k = (i % 5) as f64;
            [0.1 * k, 0.03 * k * k, 0.2 - 0.01 * k * k * k]
        })
        .collect();
    let voxelised = RegisterOptions {
        voxel: Some(0.01),
        ..opts.clone()
    };
    degenerate(
        model.register(&five, t, &voxelised).unwrap_err(),
        "the source cloud has 5 distinct points among its 1000, fewer than the 32 neighbours",
    );
    let line: Vec<Point3> = (0..500)
        .map(|i| [i as f64 * 1e-3, 2e-3 * i as f64, 0.5])
        .collect();
    degenerate(
        model.register(s, &line, &opts).unwrap_err(),
        "target cloud are collinear",
    );
    // Two distinct points, many times each: collinear too.
    let two: Vec<Point3> = (0..100).map(|i| [(i % 2) as f64, 0.0, 0.0]).collect();
    degenerate(model.register(&two, t, &opts).unwrap_err(), "collinear");
    // Distinct in float64, one point in float32.
    let tiny: Vec<Point3> = (0..100)
        .map(|i| {
            [
                1e-50 * i as f64,
                1e-50 * (i % 7) as f64,
                1e-50 * (i % 3) as f64,
            ]
        })
        .collect();
    degenerate(model.register(&tiny, t, &opts).unwrap_err(), "float32");
    // Too large for float32 arithmetic.
    let huge: Vec<Point3> = s
        .iter()
        .map(|p| [p[0] * 1e300, p[1] * 1e300, p[2] * 1e300])
        .collect();
    degenerate(
        model.register(&huge, t, &opts).unwrap_err(),
        "float32 network",
    );
    let e = model.register(&s[..31], t, &opts).unwrap_err();
    assert!(
        matches!(
            e,
            PcamError::TooFewPoints {
                which: "source",
                num_points: 31,
                num_neighbors: 32,
                before_voxel: None | Some(31),
            }
        ),
        "{e}"
    );
    // A planar scan is valid: registered, with the planar warning.
    let plane: Vec<Point3> = s.iter().map(|p| [p[0], p[1], 0.25]).collect();
    let r = model.register(&plane, &plane, &opts).unwrap();
    assert!(r.planar_warning);
    assert!(r.matrix().iter().flatten().all(|v| v.is_finite()));
}

#[test]
fn weight_files_of_the_wrong_layout_or_truncated_are_refused() {
    let good = Weights::synthetic(3).to_safetensors().unwrap();
    for cut in [0, 7, 8, 100, good.len() / 2, good.len() - 1] {
        let e = Weights::from_bytes(&good[..cut], "cut.safetensors").unwrap_err();
        assert!(matches!(e, PcamError::Safetensors { .. }), "{cut}: {e}");
        assert!(e.to_string().contains("cut.safetensors"), "{cut}: {e}");
    }
    // A valid safetensors file of another network.
    let other = safetensors_with(&[("encoder.weight", vec![4, 4])]);
    let e = Weights::from_bytes(&other, "other.safetensors").unwrap_err();
    assert!(matches!(e, PcamError::InvalidWeights { .. }), "{e}");
    assert!(
        e.to_string().contains("missing tensor") && e.to_string().contains("unexpected tensor"),
        "{e}"
    );
    // The right names, one tensor with a wrong shape.
    let w = Weights::synthetic(3);
    let mut tensors = w.tensors().clone();
    let key = tensors.keys().next().unwrap().clone();
    tensors.get_mut(&key).unwrap().shape.push(1);
    let e = Weights::from_tensors(tensors, Default::default(), "reshaped").unwrap_err();
    assert!(
        matches!(e, PcamError::InvalidWeights { .. }) && e.to_string().contains(&key),
        "{e}"
    );
}

/// A minimal safetensors container with f32 zeros of the given shapes.
fn safetensors_with(tensors: &[(&str, Vec<usize>)]) -> Vec<u8> {
    let mut header = String::from("{");
    let mut offset = 0usize;
    for (k, (name, shape)) in tensors.iter().enumerate() {
        let bytes = 4 * shape.iter().product::<usize>();
        if k > 0 {
            header.push(',');
        }
        header.push_str(&format!(
            "\"{name}\":{{\"dtype\":\"F32\",\"shape\":{shape:?},\"data_offsets\":[{offset},{}]}}",
            offset + bytes
        ));
        offset += bytes;
    }
    header.push('}');
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(header.as_bytes());
    out.resize(out.len() + offset, 0);
    out
}
