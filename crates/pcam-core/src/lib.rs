//! pcam-core: the PCAM registration engine (Cao, Puy, Boulch, Marlet, ICCV 2021).
//!
//! The pipeline, in file order: [`geometry`] defines the [`Point3`] every layer shares, [`io`]
//! reads clouds, [`sampling`] voxelises and samples, [`knn`] builds one neighbour table per cloud,
//! [`state_dict`] lays out the 741 tensors of the released network (names, shapes, channel
//! lists), [`weights`] loads and checks them, [`fkaconv`] and [`network`] compute the point
//! features, [`attention`] forms the cross-attention exchanges and the combined matching,
//! [`procrustes`] fits the rigid motion, [`refine`] optionally polishes it, and [`register`] ties
//! it all together; [`options`] holds the user-facing settings every front end validates the same
//! way, and [`record`] the JSON record of a registration that every front end writes.

#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

#[doc(hidden)]
pub mod absent;
pub mod error;
pub mod geometry;
pub mod io;
pub mod metrics;
pub mod procrustes;
pub mod refine;
pub mod sampling;

pub use error::{PcamError, Result};
pub use geometry::Point3;
pub mod attention;
pub mod batch;
pub mod convention;
pub mod fkaconv;
pub mod gemm;
pub mod knn;
pub mod network;
pub mod options;
pub mod record;
pub mod register;
pub mod search;
pub mod session;
mod simd;
pub mod state_dict;
pub mod weights;
pub use convention::{InputConvention, Units};
pub use gemm::Precision;
pub use options::{
    Applied, Origin, PipelineSettings, Preset, PresetValues, RefineMethod, Resolved, Warning,
};
pub use register::{Backend, Model, Refinement, RegisterOptions, Registration};
pub use search::{Reliability, RotationSearch, SearchReport};
pub use simd::kernel_level;
#[cfg(feature = "onnx")]
pub mod onnx;
pub use attention::MatchMap;
