"""Export the PCAM network (torch twin, eval mode) to an ONNX graph for ONNX Runtime.

    python -m pcam_train.export_onnx --weights models/pcam-default.safetensors --out model.onnx
    python -m pcam_train.export_onnx --synthetic-seed 1234 --out synthetic.onnx   # test weights

The graph (opset 17 by default, dynamic point counts N and M):

inputs
    P           (N, 3)  float32   source cloud
    Q           (M, 3)  float32   target cloud
    nbr_P       (N, 32) int64     32-NN table of P in itself, self included (as pcam's kNN)
    nbr_Q       (M, 32) int64     32-NN table of Q in itself
    sparse_map  (1,)    int64     0: soft map (weighted mean), 1: sparse map (argmax)
outputs
    matched     (N, 3)  float32   m_Q(p_i), the match of every source point
    weights     (N,)    float32   raw confidences w_P (sigmoid outputs, before φ / top-N / L1)
    argmax      (N,)    int64     index into Q of the largest combined log-attention of each row

The pose is not part of the graph: ONNX has no SVD operator, and pcam runs its own float64
weighted Procrustes (with φ, top-N, safeguard and refinement) on ``matched`` and ``weights``, the
same code for either backend.  The model's metadata is copied into the graph's
``metadata_props`` (``pcam_name``, ``pcam_map``, ``pcam_weights_sha256`` ...).
"""

from __future__ import annotations

import argparse
import contextlib
import os
from typing import Dict, Optional

import torch
import torch.nn as nn

from . import model as twin
from .convert import check_state_dict, load_checkpoint, sha256_file
from .model import NUM_NEIGHBORS, Geometry, PoseEstimator, match_points
from .synthetic import synthetic_state_dict

DEFAULT_OPSET = 17
INPUT_NAMES = ["P", "Q", "nbr_P", "nbr_Q", "sparse_map"]
OUTPUT_NAMES = ["matched", "weights", "argmax"]
# Format of the graph's interface; the Rust backend refuses graphs of another version.
INTERFACE_VERSION = "1"


def instance_norm_gemm_stats(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, dims,
                             eps: float = twin.IN_EPS) -> torch.Tensor:
    """:func:`pcam_train.model.instance_norm` with its mean and variance taken by matrix products.

    ONNX Runtime's ReduceMean over the non-inner axes of an FKAConv norm (N·K entries per
    channel) sums sequentially in float32; the 0.03 softmax temperature amplifies that ~10× past
    torch's and the Rust engine's error. A product with a ones vector runs through the blocked
    GEMM instead, whose accumulation is far more accurate, at almost no cost."""
    b, c = x.shape[0], x.shape[-1]
    flat = x.reshape(b, -1, c)                                   # (B, L, C)
    ones = torch.ones_like(flat[:, :, :1]).transpose(1, 2)      # (B, 1, L)
    count = flat.shape[1]
    mean = torch.matmul(ones, flat) / count                      # (B, 1, C)
    centred = flat - mean
    var = torch.matmul(ones, centred * centred) / count
    y = centred / torch.sqrt(var + eps) * weight + bias
    return y.reshape(x.shape)


@contextlib.contextmanager
def accurate_norm_statistics():
    """Route every instance norm of the twin through :func:`instance_norm_gemm_stats`."""
    saved = twin.instance_norm
    twin.instance_norm = instance_norm_gemm_stats
    try:
        yield
    finally:
        twin.instance_norm = saved


class OnnxNetwork(nn.Module):
    """The P→Q inference path of :class:`PoseEstimator` on unbatched, point-major inputs."""

    def __init__(self, model: PoseEstimator):
        super().__init__()
        self.model = model.eval()

    def forward(self, P: torch.Tensor, Q: torch.Tensor, nbr_P: torch.Tensor, nbr_Q: torch.Tensor,
                sparse_map: torch.Tensor):
        p_pm = P.unsqueeze(0)
        q_pm = Q.unsqueeze(0)
        geom_p = Geometry.build(p_pm, nbr_P.unsqueeze(0))
        geom_q = Geometry.build(q_pm, nbr_Q.unsqueeze(0))
        lam = self.model.matcher(p_pm, q_pm, geom_p, geom_q, need_col=False)["log_attn"]
        soft, _ = match_points(lam, q_pm, sparse=False, dim=2)
        sparse, idx = match_points(lam, q_pm, sparse=True, dim=2)
        # Both maps are cheap next to the matcher; one graph then serves soft and sparse models
        # and the confidence network runs once, on the selected matches.
        matched = torch.where(sparse_map.reshape(1, 1, 1) > 0, sparse, soft)
        weights = self.model.confid(p_pm, matched, geom_p)
        return matched[0], weights[0], idx[0]


def load_model(weights: Optional[str] = None, synthetic_seed: Optional[int] = None):
    """(PoseEstimator in eval mode, metadata dict) from a weight file or synthetic weights."""
    if (weights is None) == (synthetic_seed is None):
        raise ValueError("give exactly one of weights and synthetic_seed")
    meta: Dict[str, str] = {}
    if weights is not None:
        if not os.path.isfile(weights):
            raise FileNotFoundError(f"no weight file {weights}")
        sd = load_checkpoint(weights)
        if weights.endswith(".safetensors"):
            from safetensors import safe_open
            with safe_open(weights, "pt") as f:
                meta.update({k: v for k, v in (f.metadata() or {}).items() if k.startswith("pcam_")})
        meta["pcam_weights_sha256"] = sha256_file(weights)
        meta["pcam_weights_file"] = os.path.basename(weights)
    else:
        sd = synthetic_state_dict(int(synthetic_seed))
        meta["pcam_synthetic_seed"] = str(int(synthetic_seed))
        meta.setdefault("pcam_name", f"synthetic-{int(synthetic_seed)}")
    model = check_state_dict(sd).eval()
    if model.nb_encoders != 6:
        raise ValueError(f"only 6-encoder models are exported, this one has {model.nb_encoders}")
    return model, meta


def example_inputs(n: int = 256, m: int = 320, seed: int = 0):
    """Random clouds with their true kNN tables, used to trace the graph."""
    from .model import knn
    gen = torch.Generator().manual_seed(seed)
    p = torch.rand(n, 3, generator=gen)
    q = torch.rand(m, 3, generator=gen)
    return p, q, knn(p), knn(q), torch.zeros(1, dtype=torch.int64)


def export(out: str, weights: Optional[str] = None, synthetic_seed: Optional[int] = None,
           opset: int = DEFAULT_OPSET) -> Dict[str, str]:
    """Write the ONNX graph to ``out`` and return its metadata."""
    import onnx

    if opset < 17:
        raise ValueError(f"opset must be at least 17, got {opset}")
    model, meta = load_model(weights, synthetic_seed)
    net = OnnxNetwork(model)
    inputs = example_inputs()
    dynamic_axes = {"P": {0: "N"}, "Q": {0: "M"}, "nbr_P": {0: "N"}, "nbr_Q": {0: "M"},
                    "matched": {0: "N"}, "weights": {0: "N"}, "argmax": {0: "N"}}
    os.makedirs(os.path.dirname(os.path.abspath(out)) or ".", exist_ok=True)
    tmp = out + ".tmp"
    with torch.no_grad(), accurate_norm_statistics():
        torch.onnx.export(net, inputs, tmp, input_names=INPUT_NAMES, output_names=OUTPUT_NAMES,
                          dynamic_axes=dynamic_axes, opset_version=opset, do_constant_folding=True,
                          dynamo=False)
    graph = onnx.load(tmp)
    meta.update({
        "pcam_onnx_interface": INTERFACE_VERSION,
        "pcam_num_neighbors": str(NUM_NEIGHBORS),
        "pcam_exporter": f"pcam_train.export_onnx, torch {torch.__version__}, opset {opset}",
    })
    meta.setdefault("pcam_map", "soft")
    del graph.metadata_props[:]
    for k, v in sorted(meta.items()):
        entry = graph.metadata_props.add()
        entry.key, entry.value = k, v
    graph.producer_name = "pcam_train.export_onnx"
    onnx.checker.check_model(graph)
    onnx.save(graph, tmp)
    os.replace(tmp, out)
    return meta


def main(argv=None):
    ap = argparse.ArgumentParser(description="export the PCAM network to ONNX")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--weights", help="safetensors (or torch) weights in the released layout")
    src.add_argument("--synthetic-seed", type=int, help="deterministic synthetic weights (tests)")
    ap.add_argument("--out", required=True, help="the .onnx file to write")
    ap.add_argument("--opset", type=int, default=DEFAULT_OPSET)
    args = ap.parse_args(argv)
    try:
        meta = export(args.out, args.weights, args.synthetic_seed, args.opset)
    except (ValueError, FileNotFoundError) as e:
        ap.exit(1, f"error: {e}\n")
    print(f"wrote {args.out} ({os.path.getsize(args.out) / 1e6:.1f} MB)")
    for k, v in sorted(meta.items()):
        print(f"  {k}: {v}")


if __name__ == "__main__":
    main()
