//! Torch checkpoints (`.pth`) read without torch and without running them: the pickle is parsed by
//! `pytorch-reader` (zip checkpoints of torch ≥ 1.6 and the legacy stream before it), after a scan
//! of every Python global it names against a fixed allow-list.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::Path;

use pcam_core::weights::{Tensor, Weights};
use pytorch_reader::{DType, PickleValue, PytorchReader};

use crate::error::{ModelsError, Result};

/// The globals a PCAM checkpoint may name: torch's tensor rebuilders and storage types, the
/// containers of a state dict, an optimizer and a scheduler, and numpy scalars (a metric saved
/// beside the weights). None is ever called; they only tell the parser what a value is.
pub const ALLOWED_GLOBALS: &[&str] = &[
    "collections.OrderedDict",
    "collections.Counter",
    "builtins.set",
    "builtins.frozenset",
    "__builtin__.set",
    "torch._utils._rebuild_tensor",
    "torch._utils._rebuild_tensor_v2",
    "torch._utils._rebuild_parameter",
    "torch.FloatStorage",
    "torch.HalfStorage",
    "torch.BFloat16Storage",
    "torch.DoubleStorage",
    "torch.LongStorage",
    "torch.IntStorage",
    "torch.ShortStorage",
    "torch.CharStorage",
    "torch.ByteStorage",
    "torch.BoolStorage",
    "numpy.core.multiarray.scalar",
    "numpy._core.multiarray.scalar",
    "numpy.dtype",
    // Protocol 2 spells the bytes of a numpy scalar as `_codecs.encode(text, 'latin1')`.
    "_codecs.encode",
];

/// Reads the 741 PCAM tensors of a checkpoint: a released training checkpoint (a dict with the
/// weights under `net`), a dict with `state_dict`, or a bare state dict; `module.` prefixes
/// (DataParallel) dropped; f32, f16, bf16 or f64, on any device. Keys and shapes are checked
/// against the architecture (every missing, unexpected or mis-shaped key is named).
pub fn read_checkpoint(path: &Path, metadata: HashMap<String, String>) -> Result<Weights> {
    let fail = |reason: String| ModelsError::Checkpoint {
        path: path.to_path_buf(),
        reason,
    };
    check_globals(path)?;
    let root = PytorchReader::read_pickle_data(path, None).map_err(|e| fail(e.to_string()))?;
    let key = match &root {
        PickleValue::Dict(d) if matches!(d.get("net"), Some(PickleValue::Dict(_))) => Some("net"),
        PickleValue::Dict(d) if matches!(d.get("state_dict"), Some(PickleValue::Dict(_))) => {
            Some("state_dict")
        }
        PickleValue::Dict(_) => None,
        other => {
            return Err(fail(format!(
                "expected a dict (a state dict or a training checkpoint), found {}",
                kind(other)
            )));
        }
    };
    let reader = match key {
        Some(k) => PytorchReader::with_top_level_key(path, k),
        None => PytorchReader::new(path),
    }
    .map_err(|e| fail(e.to_string()))?;
    let mut tensors = BTreeMap::new();
    let strip = !reader.is_empty() && reader.keys().iter().all(|k| k.starts_with("module."));
    for (name, t) in reader.tensors() {
        let bytes = t.read().map_err(|e| fail(format!("{name}: {e}")))?;
        let data = to_f32(t.dtype(), &bytes).ok_or_else(|| {
            fail(format!(
                "{name} has dtype {:?} (expected a float type)",
                t.dtype()
            ))
        })?;
        let name = if strip {
            name.trim_start_matches("module.").to_string()
        } else {
            name.clone()
        };
        tensors.insert(
            name,
            Tensor {
                shape: t.shape().to_vec(),
                data,
            },
        );
    }
    Ok(Weights::from_tensors(
        tensors,
        metadata,
        &path.display().to_string(),
    )?)
}

fn kind(v: &PickleValue) -> String {
    match v {
        PickleValue::None => "None".into(),
        PickleValue::Bool(_) => "a bool".into(),
        PickleValue::Int(_) => "an int".into(),
        PickleValue::Float(_) => "a float".into(),
        PickleValue::String(_) => "a string".into(),
        PickleValue::List(_) => "a list".into(),
        PickleValue::Dict(_) => "a dict".into(),
        PickleValue::Bytes(_) => "bytes".into(),
        PickleValue::Unsupported(name) => name.clone(),
    }
}

fn to_f32(dtype: DType, b: &[u8]) -> Option<Vec<f32>> {
    Some(match dtype {
        DType::F32 => b
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        DType::F16 => b
            .chunks_exact(2)
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        DType::BF16 => b
            .chunks_exact(2)
            .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        DType::F64 => b
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")) as f32)
            .collect(),
        _ => return None,
    })
}

/// Refuses a checkpoint whose pickle names a global outside [`ALLOWED_GLOBALS`].
pub fn check_globals(path: &Path) -> Result<()> {
    let fail = |reason: String| ModelsError::Checkpoint {
        path: path.to_path_buf(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|e| ModelsError::io(path, e))?;
    let zip_container = bytes.starts_with(b"PK\x03\x04");
    let pickles: Vec<Vec<u8>> = if zip_container {
        let mut archive = zip::ZipArchive::new(std::io::Cursor::new(&bytes))
            .map_err(|e| fail(format!("corrupt zip container: {e}")))?;
        let names: Vec<String> = crate::archive::entry_names(&archive)
            .into_iter()
            .filter(|n| n.ends_with("data.pkl"))
            .collect();
        if names.is_empty() {
            return Err(fail("the zip container holds no data.pkl".into()));
        }
        let mut out = Vec::new();
        for n in names {
            let mut entry = archive.by_name(&n).map_err(|e| fail(format!("{n}: {e}")))?;
            let mut buf = Vec::new();
            entry
                .read_to_end(&mut buf)
                .map_err(|e| fail(format!("{n}: {e}")))?;
            out.push(buf);
        }
        out
    } else {
        // The legacy stream: magic, protocol, system info, the object, the storage keys; raw
        // storage bytes follow, and are not pickles.
        vec![bytes]
    };
    for p in &pickles {
        let globals = scan_globals(p, if zip_container { 1 } else { 5 })
            .map_err(|e| fail(format!("pickle: {e}")))?;
        if let Some(g) = globals
            .into_iter()
            .find(|g| !ALLOWED_GLOBALS.contains(&g.as_str()))
        {
            return Err(ModelsError::DisallowedGlobal {
                path: path.to_path_buf(),
                global: g,
            });
        }
    }
    Ok(())
}

/// The globals a pickle names (the scan lives in its own file).
pub use crate::pickle::scan_globals;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn globals_are_found_in_every_spelling() {
        // protocol 2: GLOBAL 'collections OrderedDict', EMPTY_TUPLE, REDUCE, STOP
        let p = b"\x80\x02ccollections\nOrderedDict\nq\x00)R.";
        assert_eq!(scan_globals(p, 1).unwrap(), vec!["collections.OrderedDict"]);
        // protocol 4: SHORT_BINUNICODE 'os', MEMOIZE, SHORT_BINUNICODE 'system', MEMOIZE,
        // STACK_GLOBAL, then the names again through BINGET.
        let p = b"\x80\x04\x8c\x02os\x94\x8c\x06system\x94\x93h\x00h\x01\x93.";
        assert_eq!(scan_globals(p, 1).unwrap(), vec!["os.system", "os.system"]);
        assert!(scan_globals(b"\x80\x02\x82\x01.", 1).is_err());
        assert!(
            scan_globals(b"\x80\x02X\x10\x00\x00\x00ab", 1)
                .unwrap_err()
                .contains("truncated")
        );
        assert!(
            scan_globals(b"\x80\x02\xff.", 1)
                .unwrap_err()
                .contains("unknown opcode")
        );
    }
}
