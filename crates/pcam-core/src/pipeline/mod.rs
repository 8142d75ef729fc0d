//! The registration pipeline, in layers whose imports point down: the shared [`types`], the
//! model's input [`convention`] and the [`released`] configurations, the rotation hypotheses
//! ([`rotations`]), the input checks and the preprocessing (written once), the network run by
//! its backend, then the two paths built on them — the exact PCAM path and the [`search`] — and
//! on top the [`model`] whose [`model::Model::register`] picks one (and runs the search in a
//! [`local_frame`] near clouds given far from their origin).

pub(crate) mod checks;
pub mod convention;
pub(crate) mod exact;
pub(crate) mod laps;
pub mod local_frame;
pub mod matcher;
pub mod model;
pub(crate) mod prepare;
pub mod released;
pub mod rotations;
pub mod search;
pub mod types;
