//! pcam-core: the PCAM registration engine (Cao, Puy, Boulch, Marlet, ICCV 2021).
//!
//! The pipeline, in file order: [`geometry`] defines the [`Point3`] every layer shares, [`io`]
//! reads clouds, [`sampling`] voxelises and samples, [`knn`] builds one neighbour table per cloud,
//! [`state_dict`] lays out the 741 tensors of the released network (names, shapes, channel
//! lists), [`weights`] loads and checks them, [`fkaconv`] and [`network`] compute the point
//! features, [`attention`] forms the cross-attention exchanges and the combined matching,
//! [`procrustes`] fits the rigid motion, [`refine`] optionally polishes it, and [`pipeline`] ties
//! it all together (the exact path, the rotation search, [`Model::register`]); [`options`] holds the user-facing settings every front end validates the same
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
pub mod fkaconv;
pub mod gemm;
pub mod knn;
pub mod network;
pub mod options;
pub mod pipeline;
pub mod record;
mod simd;
pub mod state_dict;
pub mod weights;
pub use gemm::Precision;
pub use options::{
    Applied, Origin, PipelineSettings, Preset, PresetValues, RefineMethod, Resolved, Warning,
};
pub use pipeline::convention::InputConvention;
pub use pipeline::matcher::Backend;
pub use pipeline::model::Model;
pub use pipeline::rotations::RotationSearch;
pub use pipeline::search::report::{Reliability, SearchReport};
pub use pipeline::types::Units;
pub use pipeline::types::{Refinement, RegisterOptions, Registration};
pub use simd::kernel_level;
#[cfg(feature = "onnx")]
pub mod onnx;
pub use attention::MatchMap;

/// The old path of the input convention: [`pipeline::convention`], [`pipeline::released`].
#[doc(hidden)]
pub mod convention {
    pub use crate::pipeline::convention::*;
    pub use crate::pipeline::released::released;
}

/// The old path of the registration's types and model: [`pipeline::types`], [`pipeline::model`].
#[doc(hidden)]
pub mod register {
    pub use crate::pipeline::matcher::Backend;
    pub use crate::pipeline::model::Model;
    pub use crate::pipeline::types::{
        PointCounts, Refinement, RegisterOptions, Registration, default_icp_distance,
        isometry_from_parts, isometry_matrix,
    };
}

/// The old path of the rotation search: [`pipeline::rotations`], [`pipeline::search`].
#[doc(hidden)]
pub mod search {
    pub use crate::pipeline::rotations::{RotationSearch, YAW_HYPOTHESES, cube_rotations};
    pub use crate::pipeline::search::fine::FINE_SPACING_QUANTILE;
    pub use crate::pipeline::search::passes::SECOND_STAGE_HYPOTHESES;
    pub use crate::pipeline::search::report::{
        FineReport, HypothesisScore, Reliability, SearchReport,
    };
    pub use crate::pipeline::search::score::{FITNESS_SPACINGS, ICP_SPACINGS, SCORE_SPACINGS};
    pub use crate::pipeline::search::verdict::{
        AMBIGUOUS_SCORE_RATIO, MAX_RELIABLE_RMSE_RATIO, MIN_RELIABLE_FITNESS, verdict,
    };
}
