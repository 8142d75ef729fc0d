//! The network run by its backend (pcam's own engine or ONNX Runtime): matched points, raw
//! confidences and the sparse map's indices, for the exact path and every pass of the search.

use std::time::Instant;

use crate::attention::MatchMap;
use crate::error::Result;
use crate::fkaconv::Neighborhood;
use crate::gemm::Precision;
use crate::knn::NeighborTable;
use crate::network::{Network, NetworkOutput};

/// Which implementation runs the network (matcher, map, confidences). Everything around it
/// (preprocessing, kNN, Procrustes, safeguard, refinement, fitness) is the same for both.
#[derive(Clone, Debug, Default)]
pub enum Backend {
    /// pcam's own engine.
    #[default]
    Native,
    /// An ONNX graph exported from the same weights, run by ONNX Runtime (feature `onnx`).
    #[cfg(feature = "onnx")]
    Onnx(std::sync::Arc<crate::onnx::OnnxNetwork>),
}

impl Backend {
    /// The backend's name: `native` or `onnx`.
    pub fn name(&self) -> &'static str {
        match self {
            Backend::Native => "native",
            #[cfg(feature = "onnx")]
            Backend::Onnx(_) => "onnx",
        }
    }
}

/// A model's network and the backend that runs it, as the pipeline's stages see them.
#[derive(Clone, Copy)]
pub(crate) struct Matcher<'a> {
    /// The native network (its weights also serve the ONNX graph's checks).
    pub network: &'a Network,
    /// The implementation that runs it.
    pub backend: &'a Backend,
}

impl Matcher<'_> {
    /// Matched points, raw confidences and (sparse) matched indices, timed per stage (`lap`) and,
    /// natively, per encoder and attention (`matcher_timings`).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn run(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        tables: (NeighborTable, NeighborTable),
        nb_target: Option<&Neighborhood>,
        map: MatchMap,
        precision: Precision,
        lap: &mut dyn FnMut(&'static str),
        matcher_timings: &mut Vec<(&'static str, f64)>,
    ) -> Result<NetworkOutput> {
        match self.backend {
            Backend::Native => {
                let nb_s = Neighborhood::new(source, tables.0)?;
                let own_nb_t;
                let nb_t = match nb_target {
                    Some(nb) => nb,
                    None => {
                        own_nb_t = Neighborhood::new(target, tables.1)?;
                        &own_nb_t
                    }
                };
                let mut clock = Instant::now();
                let combined = self.network.match_features_timed(
                    source,
                    target,
                    &nb_s,
                    nb_t,
                    None,
                    precision,
                    &mut |stage| {
                        matcher_timings.push((stage, clock.elapsed().as_secs_f64()));
                        clock = Instant::now();
                    },
                );
                lap("matcher");
                let (matched, argmax) = combined.matches_with(target, map, precision);
                drop(combined);
                lap("map");
                let weights = self
                    .network
                    .confidence_with(source, &matched, &nb_s, precision);
                lap("confidence");
                Ok(NetworkOutput {
                    matched,
                    weights,
                    argmax,
                })
            }
            #[cfg(feature = "onnx")]
            Backend::Onnx(session) => {
                let out = session.run(source, target, &tables.0, &tables.1, map)?;
                lap("onnx");
                Ok(out)
            }
        }
    }

    /// The network on prepared float32 clouds with their tables (one rotation hypothesis);
    /// `nb_target`: the target's neighbourhood when several passes share it (native backend).
    pub(crate) fn run_plain(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        tables: (&NeighborTable, &NeighborTable),
        nb_target: Option<&Neighborhood>,
        map: MatchMap,
        precision: Precision,
    ) -> Result<NetworkOutput> {
        self.run(
            source,
            target,
            (tables.0.clone(), tables.1.clone()),
            nb_target,
            map,
            precision,
            &mut |_| {},
            &mut Vec::new(),
        )
    }
}
