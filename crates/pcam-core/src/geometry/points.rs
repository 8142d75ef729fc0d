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
