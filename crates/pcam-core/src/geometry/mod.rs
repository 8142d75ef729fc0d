//! The geometry layer, below the network: points, sampling, the kNN table, the translation search by FFT correlation, FPFH descriptors and the poses they vote for, Procrustes, the
//! metrics of a registration and the pose refinements. It depends on nothing above it.

pub mod correlation;
pub mod fpfh;
pub mod knn;
pub mod metrics;
mod points;
pub mod procrustes;
pub mod refine;
pub mod sampling;
pub mod visibility;

pub(crate) use points::bounds;
pub use points::{Point3, squared_distance};
