//! Pose refinement and robust fallbacks (spec §12 steps 5–7): Open3D-style ICP (point-to-point
//! and point-to-plane), RANSAC over given correspondences (the DGR safeguard), and DGR's
//! gradient-based "opt." refinement.
//!
//! All transforms are `target_from_source` (`p_tgt = R p_src + t`). Sums over points are taken
//! over fixed-size chunks in a fixed order, so results do not depend on the number of threads.
//!
//! This file re-exports their public items, so every `refine::` path stays as it was; the
//! algorithms live in `icp.rs`, `fine.rs`, `ransac.rs` and `dgr.rs`, and what they share (the
//! chunk size of the parallel sums) in `parallel.rs`, below them.

mod compatibility;
mod dgr;
mod fine;
mod icp;
mod parallel;
mod ransac;

pub use compatibility::{CompatibilityOptions, MAX_COMPATIBILITY_MATCHES, compatible_poses};
pub use dgr::{DgrOptions, DgrResult, dgr_optimize, dgr_optimize_detailed};
pub use fine::{
    FINE_END_SPACINGS, FINE_NORMAL_NEIGHBORS, FINE_SOURCE_POINTS, FineLevel, FineResult,
    MIN_CONSTRAINT_RATIO, MIN_FINE_CORRESPONDENCES, information_matrix, pose_std,
};
pub(crate) use fine::{fine_icp, quality_and_information};
pub(crate) use icp::icp_with_index;
pub use icp::{ICP_NORMAL_NEIGHBORS, IcpMethod, IcpOptions, IcpResult, icp};
pub use ransac::{RansacOptions, RansacResult, ransac_correspondences, ransac_distinct_poses};

#[cfg(test)]
mod tests {
    //! The fixtures shared by the per-algorithm tests.

    use nalgebra::{Isometry3, Rotation3, Vector3};
    use rand::{Rng, SeedableRng};

    use crate::geometry::Point3;
    use crate::geometry::metrics::{isometry_from_parts, transform_point};

    pub(super) fn motion(deg: f64, axis: [f64; 3], t: [f64; 3]) -> Isometry3<f64> {
        let r = Rotation3::from_axis_angle(
            &nalgebra::Unit::new_normalize(Vector3::from(axis)),
            deg.to_radians(),
        );
        isometry_from_parts(r.matrix(), &Vector3::from(t))
    }

    pub(super) use crate::geometry::metrics::pose_errors;

    pub(super) fn noisy_pairs(
        n: usize,
        outlier_ratio: f64,
        noise: f64,
        gt: &Isometry3<f64>,
        seed: u64,
    ) -> (Vec<Point3>, Vec<Point3>) {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let src: Vec<Point3> = (0..n)
            .map(|_| {
                [
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-0.5..0.5),
                ]
            })
            .collect();
        let matched = src
            .iter()
            .map(|p| {
                if rng.random::<f64>() < outlier_ratio {
                    [
                        rng.random_range(-1.5..1.5),
                        rng.random_range(-1.5..1.5),
                        rng.random_range(-1.0..1.0),
                    ]
                } else {
                    let q = transform_point(gt, p);
                    [
                        q[0] + noise * (rng.random::<f64>() - 0.5),
                        q[1] + noise * (rng.random::<f64>() - 0.5),
                        q[2] + noise * (rng.random::<f64>() - 0.5),
                    ]
                }
            })
            .collect();
        (src, matched)
    }
}
