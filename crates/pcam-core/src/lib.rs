//! pcam-core: the PCAM registration engine (Cao, Puy, Boulch, Marlet, ICCV 2021).
//!
//! The layers, bottom up (imports point down): [`geometry`] holds the [`Point3`] every layer
//! shares, sampling, the kNN table, Procrustes, the metrics and the pose refinements
//! ([`geometry::refine`]); [`io`] reads and writes clouds; [`net`] is the network: the
//! state-dict layout and the weights, FKAConv, the cross-attention and the combined matching,
//! the GEMM, over its kernels. On top, the pipeline: [`register`] ties it all together,
//! [`search`] runs the rotation search, [`options`] holds the user-facing settings every front
//! end validates the same way, and [`record`] the JSON record of a registration that every
//! front end writes. The modules that moved into `geometry` and `net` stay reachable at their
//! old paths (`pcam_core::sampling`, `pcam_core::attention`, ...).

#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

#[doc(hidden)]
pub mod absent;
pub mod error;
pub mod geometry;
pub mod io;
pub mod net;

#[doc(hidden)]
pub use geometry::{knn, metrics, procrustes, refine, sampling};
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
pub mod convention;
pub mod options;
pub mod record;
pub mod register;
pub mod search;
pub use attention::MatchMap;
pub use convention::{InputConvention, Units};
pub use gemm::Precision;
pub use options::{
    Applied, Origin, PipelineSettings, Preset, PresetValues, RefineMethod, Resolved, Warning,
};
pub use register::{Backend, Model, Refinement, RegisterOptions, Registration};
pub use search::{Reliability, RotationSearch, SearchReport};
pub use simd::kernel_level;
