//! pcam-core: the PCAM registration engine (Cao, Puy, Boulch, Marlet, ICCV 2021).
//!
//! The layers, bottom up (imports point down): [`geometry`] holds the [`Point3`] every layer
//! shares, sampling, the kNN table, Procrustes, FPFH descriptors, the metrics and the pose
//! refinements ([`geometry::refine`]); [`io`] reads and writes clouds; [`net`] is the network:
//! the state-dict layout and the weights, FKAConv, the cross-attention and the combined
//! matching, the GEMM, over its kernels. On top, [`pipeline`] ties it all together (the input
//! convention, preprocessing, the exact path, the rotation search, [`Model::register`]);
//! [`options`] holds the user-facing settings every front end validates the same way, and
//! [`record`] the JSON record of a registration that every front end writes. The modules that
//! moved stay reachable at their old paths (`pcam_core::sampling`, `pcam_core::attention`,
//! `pcam_core::search`, ...).

#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

#[doc(hidden)]
pub mod absent;
pub mod error;
pub mod geometry;
pub mod io;
pub mod net;

#[doc(hidden)]
pub use geometry::{correlation, knn, metrics, procrustes, refine, sampling};
// The old private path of the kernels (`crate::simd::kernel_level`), until the pipeline is swept.
use net::kernels as simd;
#[cfg(feature = "onnx")]
#[doc(hidden)]
pub use net::onnx;
#[doc(hidden)]
pub use net::{attention, fkaconv, gemm, network, state_dict, weights};

pub use error::{PcamError, Result};
pub use geometry::Point3;
pub mod batch;
pub mod options;
pub mod pipeline;
pub mod record;
pub mod session;
pub use attention::MatchMap;
pub use gemm::Precision;
pub use options::{
    Applied, Origin, PipelineSettings, Preset, PresetValues, RefineMethod, Resolved, Warning,
};
pub use pipeline::convention::InputConvention;
pub use pipeline::matcher::Backend;
pub use pipeline::model::Model;
pub use pipeline::rotations::RotationSearch;
pub use pipeline::search::report::{ReasonCode, Reliability, ReverseCheck, SearchReport};
pub use pipeline::types::Units;
pub use pipeline::types::{Refinement, RegisterOptions, Registration};
pub use simd::kernel_level;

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
        FineReport, HypothesisScore, ReasonCode, Reliability, SearchReport,
    };
    pub use crate::pipeline::search::score::{FITNESS_SPACINGS, ICP_SPACINGS, SCORE_SPACINGS};
    pub use crate::pipeline::search::verdict::{
        AMBIGUOUS_SCORE_RATIO, FREE_SPACE_MARGIN_RATIO, LOW_FITNESS, LOW_FITNESS_FREE_SPACE_JUDGED,
        MAX_FREE_SPACE_VIOLATION, MAX_LOW_FITNESS_RMSE_RATIO, MAX_RELIABLE_RMSE_RATIO,
        MIN_RELIABLE_FITNESS, verdict,
    };
}
