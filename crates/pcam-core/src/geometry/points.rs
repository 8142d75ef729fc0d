//! The point type every layer of the crate shares.
//!
//! A leaf module: it depends on nothing else in the crate, so [`crate::io`],
//! [`crate::geometry::sampling`], [`crate::geometry::metrics`] and the rest can all name
//! [`Point3`] without depending on one another (or on the crate root). Also reachable as
//! `pcam_core::Point3` and `pcam_core::geometry::Point3`.

/// A 3-D point.
pub type Point3 = [f64; 3];

/// `|a − b|²`, summed x, y, z in that order.
#[inline]
pub fn squared_distance(a: &Point3, b: &Point3) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

/// The lower and upper corners of the axis-aligned box around `points` (infinite corners, lower
/// above upper, for none).
pub(crate) fn bounds(points: &[Point3]) -> (Point3, Point3) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}
