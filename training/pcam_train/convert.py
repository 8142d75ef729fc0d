"""Convert a released PCAM checkpoint to safetensors for the Rust engine.

    python -m pcam_train.convert CHECKPOINT -o model.safetensors [--dtype f32|f16]
                                 [--map soft|sparse] [--name NAME]

CHECKPOINT may be a released training checkpoint (a dict with the weights under ``'net'``),
a bare state_dict saved with ``torch.save``, or a ``.safetensors`` file.  Keys and shapes are
checked strictly against :class:`pcam_train.model.PoseEstimator`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
from collections import OrderedDict
from typing import Dict, Optional

import torch
from safetensors.torch import load_file, save_file

from .model import NUM_NEIGHBORS, PoseEstimator

_DTYPES = {"f32": torch.float32, "f16": torch.float16}


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_checkpoint(path: str) -> "OrderedDict[str, torch.Tensor]":
    """State dict from a released checkpoint, a bare state_dict or a safetensors file."""
    if path.endswith(".safetensors"):
        sd = load_file(path)
    else:
        obj = torch.load(path, map_location="cpu", weights_only=False)
        if isinstance(obj, dict) and "net" in obj and isinstance(obj["net"], dict):
            sd = obj["net"]
        elif isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
            sd = obj["state_dict"]
        elif isinstance(obj, dict):
            sd = obj
        elif isinstance(obj, torch.nn.Module):
            sd = obj.state_dict()
        else:
            raise ValueError(f"{path}: unsupported checkpoint object {type(obj).__name__}")
    sd = OrderedDict(sd)
    bad = [k for k, v in sd.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise ValueError(f"{path}: non-tensor entries {bad[:5]}")
    # nn.DataParallel checkpoints prefix every key with 'module.'
    if sd and all(k.startswith("module.") for k in sd):
        sd = OrderedDict((k[len("module."):], v) for k, v in sd.items())
    return sd


def infer_nb_encoders(sd: Dict[str, torch.Tensor]) -> int:
    ids = {int(m.group(1)) for k in sd for m in [re.match(r"matcher\.encoders\.(\d+)\.", k)] if m}
    if not ids:
        raise ValueError("no matcher.encoders.* keys: not a PCAM state dict")
    return max(ids) + 1


def check_state_dict(sd: Dict[str, torch.Tensor], nb_encoders: Optional[int] = None) -> PoseEstimator:
    """Strict key/shape check; returns a PoseEstimator with the weights loaded."""
    if nb_encoders is None:
        nb_encoders = infer_nb_encoders(sd)
    model = PoseEstimator(nb_encoders=nb_encoders)
    ref = model.state_dict()
    missing = [k for k in ref if k not in sd]
    unexpected = [k for k in sd if k not in ref]
    wrong = [(k, tuple(sd[k].shape), tuple(ref[k].shape)) for k in ref
             if k in sd and tuple(sd[k].shape) != tuple(ref[k].shape)]
    if missing or unexpected or wrong:
        raise ValueError(f"state dict mismatch: missing {missing[:5]} ({len(missing)}), "
                         f"unexpected {unexpected[:5]} ({len(unexpected)}), "
                         f"wrong shapes {wrong[:5]} ({len(wrong)})")
    model.load_state_dict({k: v.to(torch.float32) for k, v in sd.items()}, strict=True)
    return model


CONVENTION_VERSION = 1


def convention(units: str, voxel: Optional[float], num_points: int, center: bool, map_kind: str,
               max_rotation_deg: float, threshold: Optional[float] = None,
               top_n: Optional[int] = None, refine: Optional[str] = None,
               icp_distance: Optional[float] = None,
               safeguard: Optional[float] = None) -> Dict[str, object]:
    """The input convention recorded as ``pcam_convention`` (read by the engine,
    crates/pcam-core/src/convention.rs): units 'scale-free' (sizes in units of the clouds' robust
    radius) or 'metric' (input units). ``refine`` / ``icp_distance`` / ``safeguard``: the
    post-processing of the model's best configuration (absent: the engine's default pipeline)."""
    if units not in ("scale-free", "metric"):
        raise ValueError("units must be 'scale-free' or 'metric'")
    c = {"format_version": CONVENTION_VERSION, "units": units, "voxel": voxel,
         "num_points": int(num_points), "center": bool(center), "map": map_kind,
         "threshold": threshold, "top_n": top_n, "max_rotation_deg": float(max_rotation_deg)}
    for key, value in (("refine", refine), ("icp_distance", icp_distance), ("safeguard", safeguard)):
        if value is not None:
            c[key] = value
    return c


def released_convention(name: str, map_kind: str) -> Optional[Dict[str, object]]:
    """The released configuration of a model by its dataset ('3dmatch', 'kitti', 'modelnet*'), as
    the engine's ``convention::released`` has it (the paper's best row for each); ``None`` for
    anything else."""
    n = name.lower()
    if "3dmatch" in n:
        return convention("metric", 0.05, 4096, True, map_kind, 180.0,
                          threshold=0.6 if map_kind == "soft" else 0.5, refine="opt", safeguard=930.0)
    if "kitti" in n:
        return convention("metric", 0.3, 2048, False, map_kind, 10.0, refine="icp", icp_distance=0.6)
    if "modelnet" in n:
        return convention("scale-free", None, 0, False, map_kind, 45.0, refine="none")
    return None


def save_weights(sd: Dict[str, torch.Tensor], output: str, dtype: str = "f32", map_kind: str = "soft",
                 provenance: str = "", name: Optional[str] = None,
                 nb_encoders: Optional[int] = None,
                 input_convention: Optional[Dict[str, object]] = None) -> Dict[str, str]:
    """Check ``sd`` strictly and write it (in state-dict key order) as safetensors."""
    if dtype not in _DTYPES:
        raise ValueError(f"dtype must be one of {list(_DTYPES)}")
    if map_kind not in ("soft", "sparse"):
        raise ValueError("map must be soft or sparse")
    if nb_encoders is None:
        nb_encoders = infer_nb_encoders(sd)
    model = check_state_dict(sd, nb_encoders)
    tensors = OrderedDict(
        (k, sd[k].detach().to(torch.float32).to(_DTYPES[dtype]).contiguous().clone())
        for k in model.state_dict())
    metadata = {
        "format": "pt",
        "pcam_map": map_kind,
        "pcam_provenance": provenance,
        "pcam_num_neighbors": str(NUM_NEIGHBORS),
        "pcam_nb_encoders": str(nb_encoders),
        "pcam_name": name if name is not None else os.path.splitext(os.path.basename(output))[0],
        "pcam_dtype": dtype,
    }
    if input_convention is not None:
        metadata["pcam_convention"] = json.dumps(input_convention, sort_keys=True)
    d = os.path.dirname(os.path.abspath(output))
    os.makedirs(d, exist_ok=True)
    save_file(tensors, output, metadata=metadata)
    return metadata


def guess_map(path: str) -> str:
    """'sparse' if the checkpoint path names a sparse model (released folder names), else 'soft'."""
    return "sparse" if "sparse" in os.path.abspath(path).lower() else "soft"


def convert(checkpoint: str, output: str, dtype: str = "f32", map_kind: Optional[str] = None,
            name: Optional[str] = None, dataset: Optional[str] = "auto") -> Dict[str, str]:
    """``dataset``: 'auto' (from the released folder names in the path), '3dmatch', 'kitti',
    'modelnet', or None (no convention recorded)."""
    if map_kind is None and checkpoint.endswith(".safetensors"):
        from safetensors import safe_open
        with safe_open(checkpoint, "pt") as f:
            map_kind = (f.metadata() or {}).get("pcam_map")
    if map_kind is None:
        map_kind = guess_map(checkpoint)
    sd = load_checkpoint(checkpoint)
    provenance = f"{os.path.abspath(checkpoint)} sha256={sha256_file(checkpoint)}"
    conv = None
    if dataset is not None:
        conv = released_convention(os.path.abspath(checkpoint) if dataset == "auto" else dataset, map_kind)
        if conv is None and dataset != "auto":
            raise ValueError(f"unknown dataset {dataset!r} (expected 3dmatch, kitti or modelnet)")
    return save_weights(sd, output, dtype=dtype, map_kind=map_kind, provenance=provenance, name=name,
                        input_convention=conv)


def main(argv=None):
    ap = argparse.ArgumentParser(description="convert a PCAM checkpoint to safetensors")
    ap.add_argument("checkpoint")
    ap.add_argument("-o", "--output", required=True)
    ap.add_argument("--dtype", choices=sorted(_DTYPES), default="f32")
    ap.add_argument("--map", choices=["soft", "sparse"], default=None,
                    help="which map the model was trained with (recorded as metadata); default: the "
                         "input's pcam_map metadata (safetensors), else 'sparse' if the checkpoint "
                         "path contains 'sparse', else 'soft'")
    ap.add_argument("--name", default=None)
    ap.add_argument("--dataset", default="auto", choices=["auto", "3dmatch", "kitti", "modelnet", "none"],
                    help="the released configuration recorded as the input convention (auto: from the "
                         "folder names of the released archive in the path; none: no convention)")
    args = ap.parse_args(argv)
    meta = convert(args.checkpoint, args.output, dtype=args.dtype, map_kind=args.map, name=args.name,
                   dataset=None if args.dataset == "none" else args.dataset)
    print(f"wrote {args.output}")
    for k, v in meta.items():
        print(f"  {k}: {v}")


if __name__ == "__main__":
    main()
