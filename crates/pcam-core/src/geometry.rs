//! The point type every layer of the crate shares.
//!
//! A leaf module: it depends on nothing else in the crate, so [`crate::io`], [`crate::sampling`],
//! [`crate::metrics`] and the rest can all name [`Point3`] without depending on one another (or
//! on the crate root). Also reachable as `pcam_core::Point3`.

/// A 3-D point.
pub type Point3 = [f64; 3];
