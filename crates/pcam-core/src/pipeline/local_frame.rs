//! A frame near the clouds for clouds given far from their origin (georeferenced scans: UTM
//! coordinates of 10⁵-10⁷ m). The search's point-to-plane steps, its comparisons of poses by
//! their translations and its float32 stages all lose precision there; so both clouds move by
//! one offset, the search runs near the origin, and the registration moves back. A common offset
//! keeps the pair's relative geometry exactly: only the poses' frame changes.
//!
//! Clouds near their origin (within [`FAR_EXTENTS`] of their size) are left as they are, so
//! that every such registration is unchanged; so are clouds declared in their sensors' frames,
//! whose origins the free-space test needs.

use nalgebra::{Isometry3, Matrix4, Matrix6, Translation3, Vector3};

use super::checks;
use super::search::report::SearchReport;
use super::types::Registration;
use crate::geometry::Point3;
use crate::geometry::refine::pose_std;

/// The clouds are moved when the midpoint of their centroids lies farther from the origin than
/// this many bounding-box diagonals.
pub const FAR_EXTENTS: f64 = 10.0;

/// The offset the clouds were moved by: a point `p` of the input is `p - offset` in the frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct LocalFrame {
    offset: Vector3<f64>,
}

impl LocalFrame {
    /// The frame for a pair, or `None` where the clouds stay as given (near their origin, or
    /// with the sensors declared at the origins): the exact path's offset
    /// ([`checks::far_offset`]) at [`FAR_EXTENTS`] instead of its hundred diagonals.
    pub(crate) fn for_pair(
        source: &[Point3],
        target: &[Point3],
        sensors_at_origin: bool,
    ) -> Option<LocalFrame> {
        if sensors_at_origin {
            return None;
        }
        checks::far_offset(source, target, FAR_EXTENTS).map(|offset| LocalFrame {
            offset: Vector3::from(offset),
        })
    }

    /// `cloud` in the frame.
    pub(crate) fn enter(&self, cloud: &[Point3]) -> Vec<Point3> {
        cloud
            .iter()
            .map(|p| (Vector3::from(*p) - self.offset).into())
            .collect()
    }

    fn leave_points(&self, points: &mut [Point3]) {
        for p in points {
            *p = (Vector3::from(*p) + self.offset).into();
        }
    }

    /// A pose between the two clouds (either way round), from the frame to the inputs'.
    fn leave_pose(&self, pose: &Isometry3<f64>) -> Isometry3<f64> {
        let shift = Translation3::from(self.offset);
        shift * pose * shift.inverse()
    }

    /// [`LocalFrame::leave_pose`] of a row-major 4×4, by matrix products (no rotation rebuilt).
    fn leave_matrix(&self, m: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
        let shift = Translation3::from(self.offset);
        let moved = shift.to_homogeneous()
            * Matrix4::from_fn(|i, j| m[i][j])
            * shift.inverse().to_homogeneous();
        std::array::from_fn(|i| std::array::from_fn(|j| moved[(i, j)]))
    }

    /// `B` of `ξ_frame = B ξ_input` for left twists `(ω, v)` about each frame's origin: a motion
    /// that turns by `ω` about the input's origin shifts the frame's by `ω × offset` more. Its
    /// inverse (`inverse: true`) negates the shear.
    fn twist_map(&self, inverse: bool) -> Matrix6<f64> {
        let shear = self.offset.cross_matrix();
        let mut b = Matrix6::identity();
        b.fixed_view_mut::<3, 3>(3, 0)
            .copy_from(&if inverse { shear } else { -shear });
        b
    }

    /// The registration, found in the frame, in the inputs' frame: poses, points, the search's
    /// candidates, and the fine stage's information matrix, covariance and deviations.
    pub(crate) fn leave(&self, mut reg: Registration) -> Registration {
        reg.target_from_source = self.leave_pose(&reg.target_from_source);
        reg.network_target_from_source = self.leave_pose(&reg.network_target_from_source);
        self.leave_points(&mut reg.source_points);
        self.leave_points(&mut reg.matched_points);
        self.leave_points(&mut reg.target_points);
        if let Some(search) = reg.search.as_mut() {
            self.leave_search(search);
        }
        if let Some(fine) = reg.fine.as_mut() {
            let b = self.twist_map(false);
            let info = b.transpose() * from_rows6(&fine.information_matrix) * b;
            fine.information_matrix = to_rows6(&info);
            if let Some(cov) = fine.covariance {
                let b_inv = self.twist_map(true);
                let cov = b_inv * from_rows6(&cov) * b_inv.transpose();
                fine.covariance = Some(to_rows6(&cov));
                let (rotation, translation) = pose_std(&cov, &reg.target_from_source);
                fine.rotation_std_deg = Some(rotation);
                fine.translation_std = Some(translation);
            }
        }
        reg
    }

    fn leave_search(&self, search: &mut SearchReport) {
        for c in &mut search.candidates {
            c.target_from_source = self.leave_matrix(&c.target_from_source);
        }
        if let Some(p) = search.passed_over.as_mut() {
            p.target_from_source = self.leave_matrix(&p.target_from_source);
        }
        if let Some(r) = search.reverse_check.as_mut() {
            r.source_from_target = r.source_from_target.map(|m| self.leave_matrix(&m));
        }
    }
}

fn from_rows6(m: &[[f64; 6]; 6]) -> Matrix6<f64> {
    Matrix6::from_fn(|i, j| m[i][j])
}

fn to_rows6(m: &Matrix6<f64>) -> [[f64; 6]; 6] {
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(offset: [f64; 3]) -> LocalFrame {
        LocalFrame {
            offset: Vector3::from(offset),
        }
    }

    #[test]
    fn only_clouds_far_from_their_origin_move() {
        let near: Vec<Point3> = vec![[0.0, 0.0, 0.0], [2.0, 1.0, 0.5], [-1.0, 3.0, 1.0]];
        assert_eq!(LocalFrame::for_pair(&near, &near, false), None);
        let far: Vec<Point3> = near
            .iter()
            .map(|p| [p[0] + 4.5e5, p[1] + 5e6, p[2]])
            .collect();
        // The centroids' midpoint (4.5e5 + 1/3, 5e6 + 4/3, 0.5) on the grid of the clouds'
        // size (a diagonal of 4.3: a period of 8).
        let f = LocalFrame::for_pair(&far, &far, false).expect("far");
        assert_eq!(f.offset, Vector3::new(4.5e5, 5e6, 0.0));
        assert_eq!(
            LocalFrame::for_pair(&far, &far, true),
            None,
            "sensors declared"
        );
        // Ten diagonals away is still near; beyond, far.
        let at = |d: f64| -> Vec<Point3> { near.iter().map(|p| [p[0] + d, p[1], p[2]]).collect() };
        let diagonal = crate::sampling::bounding_extent(&near);
        assert_eq!(
            LocalFrame::for_pair(&at(9.0 * diagonal), &at(9.0 * diagonal), false),
            None
        );
        assert!(LocalFrame::for_pair(&at(11.0 * diagonal), &at(11.0 * diagonal), false).is_some());
    }

    #[test]
    fn a_pose_found_in_the_frame_maps_the_inputs() {
        let f = frame([3e5, -2e5, 40.0]);
        let truth = Isometry3::new(Vector3::new(1.5, -0.5, 0.2), Vector3::new(0.1, 0.3, -0.2));
        let source: Vec<Point3> = vec![[3e5 + 1.0, -2e5, 41.0], [3e5, -2e5 + 2.0, 39.0]];
        let target: Vec<Point3> = source
            .iter()
            .map(|p| (truth * nalgebra::Point3::from(*p)).coords.into())
            .collect();
        // The pose that maps the entered source onto the entered target.
        let inner = Translation3::from(-f.offset) * truth * Translation3::from(f.offset);
        let (s, t) = (f.enter(&source), f.enter(&target));
        for (p, q) in s.iter().zip(&t) {
            let moved = inner * nalgebra::Point3::from(*p);
            assert!((moved.coords - Vector3::from(*q)).norm() < 1e-6);
        }
        let back = f.leave_pose(&inner);
        assert!((back.to_homogeneous() - truth.to_homogeneous()).norm() < 1e-6);
        let h = inner.to_homogeneous();
        let m = f.leave_matrix(&std::array::from_fn(|i| std::array::from_fn(|j| h[(i, j)])));
        assert!((Matrix4::from_fn(|i, j| m[i][j]) - truth.to_homogeneous()).norm() < 1e-6);
    }

    #[test]
    fn the_information_matrix_moves_as_open3d_would_compute_it_in_the_inputs_frame() {
        // Open3D's rows for a target point q: G = [−[q]×  I]; Σ GᵀG over the points.
        let information = |points: &[Vector3<f64>]| {
            let mut h = Matrix6::zeros();
            for q in points {
                let mut g = nalgebra::Matrix3x6::zeros();
                g.fixed_view_mut::<3, 3>(0, 0)
                    .copy_from(&(-q.cross_matrix()));
                g.fixed_view_mut::<3, 3>(0, 3)
                    .copy_from(&nalgebra::Matrix3::identity());
                h += g.transpose() * g;
            }
            h
        };
        let f = frame([120.0, -75.0, 9.0]);
        let inputs: Vec<Vector3<f64>> = (0..40)
            .map(|i| {
                let t = i as f64;
                Vector3::new(
                    120.0 + t.sin() * 3.0,
                    -75.0 + (0.7 * t).cos() * 2.0,
                    9.0 + 0.1 * t,
                )
            })
            .collect();
        let inside: Vec<Vector3<f64>> = inputs.iter().map(|q| q - f.offset).collect();
        let b = f.twist_map(false);
        let moved = b.transpose() * information(&inside) * b;
        let expected = information(&inputs);
        assert!(
            (moved - expected).norm() <= 1e-9 * expected.norm(),
            "{moved} {expected}"
        );
        assert!((f.twist_map(true) * b - Matrix6::identity()).norm() < 1e-12);
    }
}
