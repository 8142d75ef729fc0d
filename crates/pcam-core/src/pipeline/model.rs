//! A loaded PCAM model: its network, the backend that runs it, its metadata, and
//! [`Model::register`], the one entry point of a registration.

use std::path::Path;

use super::checks::{check_cloud, check_input, rename};
use super::convention::{InputConvention, METADATA_KEY};
use super::exact::register_exact;
use super::local_frame::LocalFrame;
use super::matcher::{Backend, Matcher};
use super::rotations::RotationSearch;
use super::search::register_search;
use super::types::{RegisterOptions, Registration, Units};
use crate::Point3;
use crate::attention::MatchMap;
use crate::error::Result;
use crate::gemm::Precision;
use crate::knn::{NUM_NEIGHBORS, neighbor_table};
use crate::network::{Network, NetworkOutput};
use crate::weights::Weights;

/// A loaded PCAM model.
#[derive(Clone, Debug)]
pub struct Model {
    network: Network,
    backend: Backend,
    /// Name from the file's metadata, or the file name.
    pub name: String,
    /// The map the model was trained for (metadata `pcam_map`), soft by default.
    pub default_map: MatchMap,
    /// The safetensors file's metadata.
    pub metadata: std::collections::HashMap<String, String>,
}

impl Model {
    /// A model from loaded weights (name and map from their metadata).
    pub fn from_weights(weights: &Weights) -> Self {
        let default_map = weights
            .metadata
            .get("pcam_map")
            .and_then(|m| m.parse().ok())
            .unwrap_or_default();
        let name = weights
            .metadata
            .get("pcam_name")
            .cloned()
            .unwrap_or_else(|| weights.source_name.clone());
        Model {
            network: Network::from_weights(weights),
            backend: Backend::Native,
            name,
            default_map,
            metadata: weights.metadata.clone(),
        }
    }

    /// Load a safetensors file in the released state_dict layout.
    pub fn load(path: &Path) -> Result<Self> {
        Ok(Self::from_weights(&Weights::from_file(path)?))
    }

    /// Load safetensors bytes (e.g. an embedded model).
    pub fn from_bytes(bytes: &[u8], source_name: &str) -> Result<Self> {
        Ok(Self::from_weights(&Weights::from_bytes(
            bytes,
            source_name,
        )?))
    }

    /// The input convention of the model file (`pcam_convention`), if it carries one.
    pub fn convention(&self) -> Result<Option<InputConvention>> {
        self.metadata
            .get(METADATA_KEY)
            .map(|text| InputConvention::from_json(text))
            .transpose()
    }

    /// The native network.
    pub fn network(&self) -> &Network {
        &self.network
    }

    /// This model with its network run by `backend`.
    pub fn with_backend(mut self, backend: Backend) -> Self {
        self.backend = backend;
        self
    }

    /// The implementation that runs the network.
    pub fn backend(&self) -> &Backend {
        &self.backend
    }

    /// The network and its backend, as the pipeline's stages take them.
    fn matcher(&self) -> Matcher<'_> {
        Matcher {
            network: &self.network,
            backend: &self.backend,
        }
    }

    /// The network on prepared clouds (float32, at least 32 points each): kNN tables, matcher,
    /// map and confidences.
    pub fn infer(
        &self,
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        map: MatchMap,
    ) -> Result<NetworkOutput> {
        check_cloud(source, "source")?;
        check_cloud(target, "target")?;
        let table_s = neighbor_table(source, NUM_NEIGHBORS).map_err(rename("source"))?;
        let table_t = neighbor_table(target, NUM_NEIGHBORS).map_err(rename("target"))?;
        self.matcher().run(
            source,
            target,
            (table_s, table_t),
            None,
            map,
            Precision::F32,
            &mut |_| {},
            &mut Vec::new(),
        )
    }

    /// Register `source` onto `target`. With a rotation search or scale-free units this is the
    /// search pipeline of [`super::search`]; otherwise the exact PCAM path of [`super::exact`].
    pub fn register(
        &self,
        source: &[Point3],
        target: &[Point3],
        opts: &RegisterOptions,
    ) -> Result<Registration> {
        // The clouds first: settings derived from degenerate clouds (a spacing of 0 from
        // identical points) would otherwise be reported as a bad option the user never set.
        check_input(source, "source", opts.max_input_points)?;
        check_input(target, "target", opts.max_input_points)?;
        opts.validate()?;
        let max_rotation = self.convention()?.map(|c| c.max_rotation_deg);
        let search = opts.rotation_search.resolve(max_rotation);
        if search != RotationSearch::None || opts.units == Units::ScaleFree {
            let frame = LocalFrame::for_pair(source, target, opts.sensors_at_origin);
            let entered = frame.map(|f| (f.enter(source), f.enter(target)));
            let (s, t) = match &entered {
                Some((s, t)) => (s.as_slice(), t.as_slice()),
                None => (source, target),
            };
            let reg = register_search(self.matcher(), self.default_map, s, t, opts, search)?;
            return Ok(match frame {
                Some(f) => f.leave(reg),
                None => reg,
            });
        }
        register_exact(self.matcher(), self.default_map, source, target, opts)
    }
}
