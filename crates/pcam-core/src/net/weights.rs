//! Network weights in the original state_dict layout, read from safetensors.
//!
//! A safetensors file written straight from a released checkpoint's `state_dict` loads with no
//! renaming. f32, f16 and bf16 tensors are accepted (halves are upcast to f32).

use crate::error::{PcamError, Result};
use crate::net::state_dict::state_dict_spec;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// One dense f32 tensor, row-major (C order) like torch.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// Its dimensions, outermost first.
    pub shape: Vec<usize>,
    /// Its values, row-major, widened to f32.
    pub data: Vec<f32>,
}

/// A validated set of PCAM weights: exactly the 741 tensors of the released network.
#[derive(Clone, Debug)]
pub struct Weights {
    tensors: BTreeMap<String, Tensor>,
    /// The safetensors `__metadata__` (map, provenance, name, ...).
    pub metadata: HashMap<String, String>,
    /// Where the weights came from, for messages.
    pub source_name: String,
}

impl Weights {
    /// Read and validate a safetensors file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| PcamError::io(path, e))?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }

    /// Parse and validate safetensors bytes.
    pub fn from_bytes(bytes: &[u8], source_name: &str) -> Result<Self> {
        let parse_err = |reason: String| PcamError::Safetensors {
            source_name: source_name.to_string(),
            reason,
        };
        let (_, meta) =
            safetensors::SafeTensors::read_metadata(bytes).map_err(|e| parse_err(e.to_string()))?;
        let metadata = meta.metadata().clone().unwrap_or_default();
        let st =
            safetensors::SafeTensors::deserialize(bytes).map_err(|e| parse_err(e.to_string()))?;
        let mut tensors = BTreeMap::new();
        let mut bad_dtype = Vec::new();
        for (name, view) in st.tensors() {
            let data = match decode(view.dtype(), view.data()) {
                Some(d) => d,
                None => {
                    bad_dtype.push(format!("{name} has dtype {:?}", view.dtype()));
                    continue;
                }
            };
            tensors.insert(
                name.to_string(),
                Tensor {
                    shape: view.shape().to_vec(),
                    data,
                },
            );
        }
        if !bad_dtype.is_empty() {
            return Err(PcamError::InvalidWeights {
                source_name: source_name.to_string(),
                reason: format!(
                    "unsupported dtype (expected F32, F16 or BF16): {}",
                    bad_dtype.join("; ")
                ),
            });
        }
        let w = Weights {
            tensors,
            metadata,
            source_name: source_name.to_string(),
        };
        w.validate()?;
        Ok(w)
    }

    /// Build from in-memory tensors (validated).
    pub fn from_tensors(
        tensors: BTreeMap<String, Tensor>,
        metadata: HashMap<String, String>,
        source_name: &str,
    ) -> Result<Self> {
        let w = Weights {
            tensors,
            metadata,
            source_name: source_name.to_string(),
        };
        w.validate()?;
        Ok(w)
    }

    /// Check every key and shape against the architecture; list what is missing, unexpected or
    /// mis-shaped.
    fn validate(&self) -> Result<()> {
        let spec = state_dict_spec();
        let mut problems = Vec::new();
        let mut missing = Vec::new();
        for (key, shape) in &spec {
            match self.tensors.get(key) {
                None => missing.push(key.as_str()),
                Some(t) if &t.shape != shape => problems.push(format!(
                    "{key} has shape {:?}, expected {:?}",
                    t.shape, shape
                )),
                Some(t) if t.data.iter().any(|v| !v.is_finite()) => {
                    problems.push(format!("{key} has non-finite values"))
                }
                _ => {}
            }
        }
        let known: std::collections::HashSet<&str> = spec.iter().map(|(k, _)| k.as_str()).collect();
        let unexpected: Vec<&str> = self
            .tensors
            .keys()
            .map(|k| k.as_str())
            .filter(|k| !known.contains(k))
            .collect();
        if !missing.is_empty() {
            problems.insert(
                0,
                format!(
                    "{} missing tensor(s): {}",
                    missing.len(),
                    abbreviate(&missing)
                ),
            );
        }
        if !unexpected.is_empty() {
            problems.push(format!(
                "{} unexpected tensor(s): {}",
                unexpected.len(),
                abbreviate(&unexpected)
            ));
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(PcamError::InvalidWeights {
                source_name: self.source_name.clone(),
                reason: problems.join("; "),
            })
        }
    }

    /// The tensor `key` (validated to exist with its architectural shape).
    pub fn tensor(&self, key: &str) -> &Tensor {
        self.tensors
            .get(key)
            .unwrap_or_else(|| panic!("validated weights lack {key}"))
    }

    /// Every tensor by its state-dict name.
    pub fn tensors(&self) -> &BTreeMap<String, Tensor> {
        &self.tensors
    }

    /// Deterministic synthetic weights, regenerated bit-identically by
    /// `training/pcam_train/synthetic.py`: the parity vectors use them instead of a committed
    /// 19 MB weight file. `norm_radius`, `alpha`, `beta` and the instance-norm affines are moved
    /// away from their defaults so that parity tests exercise them.
    pub fn synthetic(seed: u64) -> Self {
        let spec = state_dict_spec();
        let mut tensors = BTreeMap::new();
        for (k, (key, shape)) in spec.iter().enumerate() {
            let count: usize = shape.iter().product();
            let (lo, hi) = synthetic_range(key, shape, &spec);
            let base = seed
                .wrapping_mul(0x9E37_79B9_7F4A_7C15)
                .wrapping_add((k as u64 + 1).wrapping_mul(0xD1B5_4A32_D192_ED03));
            let data = (0..count as u64)
                .map(|e| {
                    let u = (splitmix64(base.wrapping_add(e)) >> 11) as f64
                        * (1.0 / (1u64 << 53) as f64);
                    (lo + (hi - lo) * u) as f32
                })
                .collect();
            tensors.insert(
                key.clone(),
                Tensor {
                    shape: shape.clone(),
                    data,
                },
            );
        }
        let mut metadata = HashMap::new();
        metadata.insert("pcam_name".into(), format!("synthetic-seed-{seed}"));
        Weights {
            tensors,
            metadata,
            source_name: format!("synthetic weights (seed {seed})"),
        }
    }

    /// Serialise as f32 safetensors in state_dict order.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        let spec = state_dict_spec();
        let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = spec
            .iter()
            .map(|(k, _)| {
                let t = self.tensor(k);
                let b = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
                (k.clone(), t.shape.clone(), b)
            })
            .collect();
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = bytes
            .iter()
            .map(|(k, s, b)| {
                let v = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                    .expect("consistent tensor");
                (k.clone(), v)
            })
            .collect();
        let meta = if self.metadata.is_empty() {
            None
        } else {
            Some(self.metadata.clone())
        };
        safetensors::tensor::serialize(views, meta).map_err(|e| PcamError::Safetensors {
            source_name: self.source_name.clone(),
            reason: e.to_string(),
        })
    }
}

fn abbreviate(items: &[&str]) -> String {
    const SHOW: usize = 8;
    if items.len() <= SHOW {
        items.join(", ")
    } else {
        format!(
            "{}, … ({} more)",
            items[..SHOW].join(", "),
            items.len() - SHOW
        )
    }
}

fn decode(dtype: safetensors::Dtype, bytes: &[u8]) -> Option<Vec<f32>> {
    use safetensors::Dtype;
    match dtype {
        Dtype::F32 => Some(
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        ),
        Dtype::F16 => Some(
            bytes
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
        ),
        Dtype::BF16 => Some(
            bytes
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
        ),
        _ => None,
    }
}

pub(crate) fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn synthetic_range(key: &str, shape: &[usize], spec: &[(String, Vec<usize>)]) -> (f64, f64) {
    let uniform = |fan_in: usize| {
        let b = 1.0 / (fan_in as f64).sqrt();
        (-b, b)
    };
    if key.ends_with("norm_radius") {
        (0.05, 0.25)
    } else if key.ends_with(".alpha") || key.ends_with(".beta") {
        (0.5, 1.5)
    } else if key.ends_with("bn1.weight")
        || key.ends_with("bn2.weight")
        || key.ends_with("norm.weight")
    {
        (0.75, 1.25)
    } else if key.ends_with("bn1.bias") || key.ends_with("bn2.bias") || key.ends_with("norm.bias") {
        (-0.15, 0.15)
    } else if key.ends_with("conv.bias") {
        let wkey = format!("{}weight", key.strip_suffix("bias").unwrap_or(key));
        let c_in = spec
            .iter()
            .find(|(k, _)| *k == wkey)
            .map(|(_, s)| s[1])
            .unwrap_or(1);
        uniform(c_in)
    } else {
        uniform(shape[1..].iter().product())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_round_trips_through_safetensors() {
        let w = Weights::synthetic(5);
        let bytes = w.to_safetensors().unwrap();
        let back = Weights::from_bytes(&bytes, "memory").unwrap();
        assert_eq!(back.tensors(), w.tensors());
    }

    #[test]
    fn missing_and_misshaped_tensors_are_named() {
        let w = Weights::synthetic(5);
        let mut t = w.tensors().clone();
        t.remove("confid.cv4.network.alpha");
        t.get_mut("matcher.encoders.0.layers.0.conv.weight")
            .unwrap()
            .shape = vec![32, 4, 1];
        t.insert(
            "extra.thing".into(),
            Tensor {
                shape: vec![1],
                data: vec![0.0],
            },
        );
        let err = Weights::from_tensors(t, HashMap::new(), "test")
            .unwrap_err()
            .to_string();
        assert!(err.contains("confid.cv4.network.alpha"), "{err}");
        assert!(
            err.contains("matcher.encoders.0.layers.0.conv.weight has shape [32, 4, 1]"),
            "{err}"
        );
        assert!(err.contains("extra.thing"), "{err}");
    }

    #[test]
    fn garbage_bytes_are_an_error() {
        assert!(matches!(
            Weights::from_bytes(b"not a safetensors file", "x"),
            Err(PcamError::Safetensors { .. })
        ));
    }
}
