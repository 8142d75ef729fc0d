//! `Model::register` on arbitrary small clouds, with a synthetic model: it must return a finite
//! rigid motion or a typed error, never panic.
//!
//! Input layout: one flag byte, one byte giving the number of source points (the rest of the
//! data makes the target), then the coordinates. Flags: bit 0 sparse map, bit 1 centring, bit 2
//! coordinates as raw little-endian f64 (any value, NaN and 1e300 included) instead of i16/256
//! (which makes duplicates, planes and lines common), bit 3 point-to-point ICP, bit 4 a voxel
//! size of 1/16, bit 5 a confidence threshold of 0.5, bit 6 the RANSAC safeguard.
#![no_main]

use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use pcam_core::refine::IcpMethod;
use pcam_core::weights::Weights;
use pcam_core::{MatchMap, Model, Refinement, RegisterOptions};

fn model() -> &'static Model {
    static MODEL: OnceLock<Model> = OnceLock::new();
    MODEL.get_or_init(|| Model::from_weights(&Weights::synthetic(7)))
}

fn decode(bytes: &[u8], raw: bool) -> Vec<[f64; 3]> {
    if raw {
        bytes
            .chunks_exact(24)
            .map(|c| {
                std::array::from_fn(|k| f64::from_le_bytes(c[8 * k..8 * k + 8].try_into().unwrap()))
            })
            .collect()
    } else {
        bytes
            .chunks_exact(6)
            .map(|c| {
                std::array::from_fn(|k| i16::from_le_bytes([c[2 * k], c[2 * k + 1]]) as f64 / 256.0)
            })
            .collect()
    }
}

fuzz_target!(|data: &[u8]| {
    if data.len() < 2 {
        return;
    }
    let (flags, num_source) = (data[0], data[1] as usize);
    let raw = flags & 4 != 0;
    let points = decode(&data[2..], raw);
    // At most 96 points per cloud keeps one run in the milliseconds.
    let split = num_source.min(points.len());
    let (source, target) = points.split_at(split);
    let (source, target) = (
        &source[..source.len().min(96)],
        &target[..target.len().min(96)],
    );
    let opts = RegisterOptions {
        map: Some(if flags & 1 != 0 {
            MatchMap::Sparse
        } else {
            MatchMap::Soft
        }),
        center: flags & 2 != 0,
        refinement: if flags & 8 != 0 {
            Refinement::Icp {
                method: IcpMethod::PointToPoint,
                max_distance: 0.5,
            }
        } else {
            Refinement::None
        },
        voxel: (flags & 16 != 0).then_some(1.0 / 16.0),
        threshold: (flags & 32 != 0).then_some(0.5),
        safeguard: (flags & 64 != 0).then_some(0.5),
        num_points: 0,
        ..RegisterOptions::default()
    };
    if let Ok(r) = model().register(source, target, &opts) {
        let m = r.matrix();
        assert!(
            m.iter().flatten().all(|v| v.is_finite()),
            "non-finite transform {m:?}"
        );
        let rot = r.target_from_source.rotation.to_rotation_matrix();
        let det = rot.matrix().determinant();
        assert!((det - 1.0).abs() < 1e-6, "rotation determinant {det}");
    }
});
