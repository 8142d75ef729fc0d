"""Evaluate PCAM weights on the held-out sets (eval mode, soft map, no refinement).

    python -m pcam_train.evaluate WEIGHTS [--sets val_procedural,test_meshes,test_meshes_noise,bunny]
                                  [--count 12] [--points 768] [--json out.json]

WEIGHTS: a training checkpoint, a state dict or a safetensors file (f16 weights are widened to
f32 exactly as the Rust engine does).  Sets (all deterministic, seeded per item):

* ``val_procedural``: PRNet-style pairs of the held-out procedural categories (unseen categories).
* ``test_meshes`` / ``test_meshes_noise``: PRNet-style pairs (clean / with clipped Gaussian noise)
  of the held-out ModelNet 'test' meshes and the common 3-D test models.
* ``bunny``: the true Stanford bunny scan pairs with GT (overlap ≥ 30 %), unit-sphere scale;
  ``bunny_rot60``: those of them whose GT rotation is ≤ 60° (the training range: 19 of the 23
  pairs rotate by 61°-179°, far outside the ModelNet-style 45°-per-axis training draws).

Prints RE/TE statistics and recall at (1°, 0.03), (5°, 0.1), (15°, 0.3).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from . import data as D
from .convert import check_state_dict, load_checkpoint
from .train import evaluate

SEED = 777


def build_set(name: str, count: int, points: int):
    if name == "val_procedural":
        return D.fixed_modelnet_pairs("procedural", count, seed=SEED, num_crop=points)
    if name == "test_meshes":
        return D.fixed_modelnet_pairs("meshes", count, seed=SEED, num_crop=points)
    if name == "test_meshes_noise":
        return D.fixed_modelnet_pairs("meshes", count, seed=SEED + 1, num_crop=points, noise=True)
    if name == "bunny":
        return D.bunny_val_pairs(num_points=points, seed=SEED)[:count]
    if name == "bunny_rot60":     # the bunny pairs whose GT rotation is within 60° (training range)
        from .train import rotation_error_deg
        pairs = [p for p in D.bunny_val_pairs(num_points=points, seed=SEED)
                 if rotation_error_deg(p["R"], np.eye(3)) <= 60.0]
        return pairs[:count]
    raise ValueError(name)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("weights")
    ap.add_argument("--sets", default="val_procedural,test_meshes,test_meshes_noise,bunny_rot60")
    ap.add_argument("--count", type=int, default=12)
    ap.add_argument("--points", type=int, default=768)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    sd = load_checkpoint(args.weights)
    model = check_state_dict(sd).eval()
    results = {"weights": args.weights, "points": args.points}
    for name in args.sets.split(","):
        t0 = time.time()
        pairs = [D.prepare(p) for p in build_set(name, args.count, args.points)]
        r = evaluate(model, pairs)
        r["time_s"] = round(time.time() - t0, 1)
        results[name] = r
        print(f"{name}: n {r['n']} RE med {r['RE_median']:.2f}° mean {r['RE_mean']:.2f}° "
              f"TE med {r['TE_median']:.4f} mean {r['TE_mean']:.4f} "
              f"R@1°/0.03 {r['recall_1deg_0.03']:.2f} R@5°/0.1 {r['recall_5deg_0.1']:.2f} "
              f"R@15°/0.3 {r['recall_15deg_0.3']:.2f} ({r['time_s']} s)", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
