//! The input format of the `register` fuzz target, shared (by path) by
//! `fuzz/fuzz_targets/register.rs` and `tests/fuzz_regressions.rs`: the decoding and the
//! property every successful result must have.
//!
//! Layout: one flag byte, one byte giving the number of source points (the rest of the data
//! makes the target), then the coordinates. Flags: bit 0 sparse map, bit 1 centring, bit 2
//! coordinates as raw little-endian f64 (any value, NaN and 1e300 included) instead of i16/256
//! (which makes duplicates, planes and lines common), bit 3 point-to-point ICP, bit 4 a voxel
//! size of 1/16, bit 5 a confidence threshold of 0.5, bit 6 the RANSAC safeguard. At most 96
//! points per cloud keep one run in the milliseconds.

use pcam_core::refine::IcpMethod;
use pcam_core::{MatchMap, Refinement, RegisterOptions, Registration};

/// Source, target and options of one input.
pub type RegisterCase = (Vec<[f64; 3]>, Vec<[f64; 3]>, RegisterOptions);

pub fn decode(data: &[u8]) -> Option<RegisterCase> {
    if data.len() < 2 {
        return None;
    }
    let (flags, num_source) = (data[0], data[1] as usize);
    let points: Vec<[f64; 3]> = if flags & 4 != 0 {
        data[2..]
            .chunks_exact(24)
            .map(|c| {
                std::array::from_fn(|k| f64::from_le_bytes(c[8 * k..8 * k + 8].try_into().unwrap()))
            })
            .collect()
    } else {
        data[2..]
            .chunks_exact(6)
            .map(|c| {
                std::array::from_fn(|k| i16::from_le_bytes([c[2 * k], c[2 * k + 1]]) as f64 / 256.0)
            })
            .collect()
    };
    let split = num_source.min(points.len());
    let (s, t) = points.split_at(split);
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
    Some((
        s[..s.len().min(96)].to_vec(),
        t[..t.len().min(96)].to_vec(),
        opts,
    ))
}

/// A successful registration must be a finite rigid motion.
pub fn check(r: &Registration) -> Result<(), String> {
    let m = r.matrix();
    if !m.iter().flatten().all(|v| v.is_finite()) {
        return Err(format!("non-finite transform {m:?}"));
    }
    let det = r
        .target_from_source
        .rotation
        .to_rotation_matrix()
        .matrix()
        .determinant();
    if (det - 1.0).abs() >= 1e-6 {
        return Err(format!("rotation determinant {det}"));
    }
    Ok(())
}
