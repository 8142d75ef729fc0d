"""Export a training checkpoint to safetensors for the Rust engine.

    python -m pcam_train.export CHECKPOINT -o models/x.safetensors [--dtype f32|f16]
                                [--map soft|sparse] [--name NAME] [--note TEXT]

CHECKPOINT is a ``pcam_train.train`` checkpoint (``last.pt``: weights under ``'net'``), a bare
state dict or a safetensors file.  Keys and shapes are checked strictly against
:class:`pcam_train.model.PoseEstimator`.  Metadata: ``pcam_map``, ``pcam_name``,
``pcam_provenance`` (the checkpoint's path, sha256, training step, wall time, seed and config
file), ``pcam_dtype``, ``pcam_nb_encoders``, ``pcam_num_neighbors``.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Dict, Optional

import torch

from .convert import convention, load_checkpoint, save_weights, sha256_file


def export(checkpoint: str, output: str, dtype: str = "f32", map_kind: Optional[str] = None,
           name: Optional[str] = None, note: str = "") -> Dict[str, str]:
    sd = load_checkpoint(checkpoint)
    info = {"checkpoint": os.path.abspath(checkpoint), "sha256": sha256_file(checkpoint)}
    sparse = False
    cfg = {}
    if not checkpoint.endswith(".safetensors"):
        obj = torch.load(checkpoint, map_location="cpu", weights_only=False)
        if isinstance(obj, dict) and "step" in obj:
            info["step"] = int(obj["step"])
            extra = obj.get("extra", {}) or {}
            if "wall_used" in extra:
                info["train_wall_s"] = round(float(extra["wall_used"]), 1)
            cfg = extra.get("config") or {}
            for k in ("seed", "kappa", "crop_schedule", "steps", "milestones", "run_dir"):
                if k in cfg:
                    info[k] = cfg[k]
            sparse = bool(cfg.get("sparse", False))
    if note:
        info["note"] = note
    if map_kind is None:
        map_kind = "sparse" if sparse else "soft"
    provenance = "pcam_train.train " + json.dumps(info, sort_keys=True)
    # The trainer's scan convention: unit sphere, voxel a fraction of the robust radius, the last
    # crop size, rotations up to max_angle_deg per axis.
    crops = cfg.get("crop_schedule") or [[0, 768]]
    conv = convention("scale-free", float(cfg.get("voxel_fraction", 0.025)), int(crops[-1][1]), True,
                      map_kind, float(cfg.get("max_angle_deg", 45.0)))
    return save_weights(sd, output, dtype=dtype, map_kind=map_kind, provenance=provenance, name=name,
                        input_convention=conv)


def main(argv=None):
    ap = argparse.ArgumentParser(description="export a PCAM training checkpoint to safetensors")
    ap.add_argument("checkpoint")
    ap.add_argument("-o", "--output", required=True)
    ap.add_argument("--dtype", choices=["f32", "f16"], default="f32")
    ap.add_argument("--map", choices=["soft", "sparse"], default=None,
                    help="map recorded in the metadata (default: from the training config)")
    ap.add_argument("--name", default=None)
    ap.add_argument("--note", default="")
    args = ap.parse_args(argv)
    meta = export(args.checkpoint, args.output, args.dtype, args.map, args.name, args.note)
    print(f"wrote {args.output} ({os.path.getsize(args.output)} bytes)")
    for k, v in meta.items():
        print(f"  {k}: {v}")


if __name__ == "__main__":
    main()
