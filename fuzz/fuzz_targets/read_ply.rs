//! The PLY reader on arbitrary bytes: it must return points or a typed error, never panic,
//! and every point it returns must be finite.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pcam_core::io::{PointCloudFormat, parse_point_cloud};

fuzz_target!(|data: &[u8]| {
    if let Ok(points) = parse_point_cloud(data, PointCloudFormat::Ply) {
        assert!(!points.is_empty());
        assert!(points.iter().flatten().all(|v| v.is_finite()));
    }
});
