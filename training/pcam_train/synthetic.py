"""Deterministic synthetic PCAM weights, regenerated bit-identically by the Rust side.

Definition (all integer arithmetic modulo 2**64)::

    splitmix64(z): z = z + 0x9E3779B97F4A7C15
                   z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9
                   z = (z ^ (z >> 27)) * 0x94D049BB133111EB
                   return z ^ (z >> 31)

    tensor k (0-based position in state_dict_keys.txt), element e (C-order flat index):
      state = seed * 0x9E3779B97F4A7C15 + (k + 1) * 0xD1B54A32D192ED03 + e
      u     = float64(splitmix64(state) >> 11) * 2**-53                 # [0, 1)
      value = float32(lo + (hi - lo) * u)                                # float64 arithmetic

    (lo, hi) by key suffix (first rule that matches):
      norm_radius                          (0.05, 0.25)
      .alpha / .beta                       (0.5, 1.5)
      bn1.weight / bn2.weight / norm.weight  (0.75, 1.25)
      bn1.bias / bn2.bias / norm.bias        (-0.15, 0.15)
      conv.bias (1x1 projection bias)      (-b, b), b = 1/sqrt(shape[1] of the sibling conv.weight)
      any other .weight                    (-b, b), b = 1/sqrt(prod(shape[1:]))

Probe, seed 1234 (full table in tests/data/synthetic_weights_probe.json):
  matcher.encoders.0.layers.0.enc1.network.norm_radius  [0.15369123220443726]          (0x3e1d613c)
  matcher.encoders.0.layers.0.enc1.network.alpha        [0.6503003239631653]           (0x3f267a15)
  matcher.encoders.0.layers.0.enc1.network.beta         [1.4365448951721191]           (0x3fb7e0b4)
  matcher.encoders.0.layers.0.enc1.network.cv.weight    [0.024291105568408966, -0.0053493184968829155,
                                                         0.03385695442557335, ...]  (0x3cc6fe24, 0xbbaf4956, 0x3d0aad97)

CLI: ``python -m pcam_train.synthetic --seed S -o file.safetensors [--map soft|sparse] [--dtype f32|f16]``
(``--probe FILE`` writes the probe json instead / as well).
"""

from __future__ import annotations

import argparse
import json
import math
from collections import OrderedDict
from typing import List, Optional, Tuple

import numpy as np
import torch

from .model import load_state_dict_keys

MASK = (1 << 64) - 1
GOLDEN = 0x9E3779B97F4A7C15
TENSOR_MUL = 0xD1B54A32D192ED03
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLD = np.uint64(GOLDEN)


def splitmix64_scalar(z: int) -> int:
    """Reference scalar version (Python ints)."""
    z = (z + GOLDEN) & MASK
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
    return z ^ (z >> 31)


def splitmix64(z: np.ndarray) -> np.ndarray:
    """Vectorised splitmix64 on a uint64 array (wrapping arithmetic)."""
    assert z.dtype == np.uint64
    with np.errstate(over="ignore"):
        z = z + _GOLD
        z = (z ^ (z >> np.uint64(30))) * _M1
        z = (z ^ (z >> np.uint64(27))) * _M2
        return z ^ (z >> np.uint64(31))


def uniform01(seed: int, k: int, count: int) -> np.ndarray:
    """float64 u in [0,1) for elements 0..count-1 of tensor k."""
    base = (seed * GOLDEN + (k + 1) * TENSOR_MUL) & MASK
    with np.errstate(over="ignore"):
        state = np.uint64(base) + np.arange(count, dtype=np.uint64)
    bits = splitmix64(state) >> np.uint64(11)
    return bits.astype(np.float64) * (2.0 ** -53)


def value_range(key: str, shape: Tuple[int, ...], shapes: dict) -> Tuple[float, float]:
    if key.endswith("norm_radius"):
        return 0.05, 0.25
    if key.endswith(".alpha") or key.endswith(".beta"):
        return 0.5, 1.5
    if key.endswith(("bn1.weight", "bn2.weight", "norm.weight")):
        return 0.75, 1.25
    if key.endswith(("bn1.bias", "bn2.bias", "norm.bias")):
        return -0.15, 0.15
    if key.endswith("conv.bias"):
        wkey = key[: -len("bias")] + "weight"
        fan_in = shapes[wkey][1]
        b = 1.0 / math.sqrt(fan_in)
        return -b, b
    if key.endswith(".weight"):
        fan_in = int(np.prod(shape[1:]))
        b = 1.0 / math.sqrt(fan_in)
        return -b, b
    raise ValueError(f"no synthetic rule for key {key!r}")


def synthetic_arrays(seed: int, entries: Optional[List[Tuple[str, Tuple[int, ...]]]] = None):
    """OrderedDict key -> float32 numpy array."""
    if entries is None:
        entries = load_state_dict_keys()
    shapes = dict(entries)
    out = OrderedDict()
    for k, (key, shape) in enumerate(entries):
        count = int(np.prod(shape)) if shape else 1
        lo, hi = value_range(key, shape, shapes)
        u = uniform01(seed, k, count)
        vals = (np.float64(lo) + (np.float64(hi) - np.float64(lo)) * u).astype(np.float32)
        out[key] = vals.reshape(shape)
    return out


def synthetic_state_dict(seed: int) -> "OrderedDict[str, torch.Tensor]":
    return OrderedDict((k, torch.from_numpy(v)) for k, v in synthetic_arrays(seed).items())


def probe(seed: int = 1234, first: int = 5) -> dict:
    """Probe table: per tensor, its shape, first values (float repr and float32 bits) and the
    correctly rounded float64 sum (math.fsum, order independent) of all its elements."""
    import hashlib
    digest = hashlib.sha256()
    tensors = []
    for k, (key, arr) in enumerate(synthetic_arrays(seed).items()):
        digest.update(arr.astype("<f4").tobytes())
        flat = arr.reshape(-1)
        head = flat[:first]
        tensors.append({
            "index": k,
            "key": key,
            "shape": list(arr.shape),
            "first": [repr(float(v)) for v in head],
            "first_bits": ["0x%08x" % int(b) for b in head.view(np.uint32)],
            "sum": math.fsum(float(v) for v in flat.astype(np.float64)),
        })
    return {
        "seed": seed,
        "note": "synthetic PCAM weights (pcam_train.synthetic); 'first' are float32 values printed "
                "as exact float64 reprs, 'first_bits' their IEEE-754 bit patterns, 'sum' the "
                "correctly rounded float64 sum (math.fsum) of all elements; 'sha256_f32le' hashes "
                "all tensors' little-endian float32 bytes concatenated in key order.",
        "num_tensors": len(tensors),
        "sha256_f32le": digest.hexdigest(),
        "tensors": tensors,
    }


def write_probe(data: dict, path: str) -> None:
    """json with one line per tensor."""
    head = {k: v for k, v in data.items() if k != "tensors"}
    with open(path, "w") as f:
        f.write("{\n")
        for k, v in head.items():
            f.write(f" {json.dumps(k)}: {json.dumps(v)},\n")
        f.write(' "tensors": [\n')
        rows = [json.dumps(t) for t in data["tensors"]]
        f.write(",\n".join("  " + r for r in rows))
        f.write("\n ]\n}\n")


def main(argv=None):
    from .convert import save_weights
    ap = argparse.ArgumentParser(description="write deterministic synthetic PCAM weights")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("-o", "--output", help="output .safetensors")
    ap.add_argument("--dtype", choices=["f32", "f16"], default="f32")
    ap.add_argument("--map", choices=["soft", "sparse"], default="soft")
    ap.add_argument("--name", default=None)
    ap.add_argument("--probe", help="also write the probe json to this path")
    args = ap.parse_args(argv)
    if not args.output and not args.probe:
        ap.error("nothing to do: give -o and/or --probe")
    if args.output:
        sd = synthetic_state_dict(args.seed)
        save_weights(sd, args.output, dtype=args.dtype, map_kind=args.map,
                     provenance=f"synthetic seed={args.seed} (pcam_train.synthetic)",
                     name=args.name or f"synthetic-{args.seed}")
        print(f"wrote {args.output}")
    if args.probe:
        write_probe(probe(args.seed), args.probe)
        print(f"wrote {args.probe}")


if __name__ == "__main__":
    main()
