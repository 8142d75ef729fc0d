"""The ONNX export (pcam_train.export_onnx) run by ONNX Runtime against the torch twin, on the
parity vectors of tests/data (synthetic weights, seed in their metadata).

Tolerances are those of the Rust engine's parity test (tests/parity.rs): matched points within
1e-4 of the cloud's extent, raw confidences within 1e-4, sparse argmax equal on >= 99.9 % of rows.
"""

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import import_or_absent

onnx = import_or_absent("onnx", "onnx")
ort = import_or_absent("onnxruntime", "onnx")

from safetensors import safe_open
from safetensors.numpy import load_file

from pcam_train import export_onnx
from pcam_train.model import knn

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "tests" / "data"
PARITY = sorted(DATA.glob("parity_*.safetensors"))


def parity_seed(path):
    with safe_open(str(path), "np") as f:
        return int(f.metadata()["weight_seed"])


@pytest.fixture(scope="module")
def graph(tmp_path_factory):
    seeds = {parity_seed(p) for p in PARITY}
    assert len(seeds) == 1, seeds
    path = tmp_path_factory.mktemp("onnx") / "synthetic.onnx"
    meta = export_onnx.export(str(path), synthetic_seed=seeds.pop())
    return path, meta


def session(path, threads=1):
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def run(sess, p, q, nbr_p, nbr_q, sparse):
    return sess.run(None, {"P": p, "Q": q, "nbr_P": nbr_p, "nbr_Q": nbr_q,
                           "sparse_map": np.array([int(sparse)], dtype=np.int64)})


def extent(points):
    return float(np.linalg.norm(points.max(0) - points.min(0)))


def test_graph_is_valid_opset_17_with_dynamic_point_counts(graph):
    path, meta = graph
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    names = [i.name for i in model.graph.input]
    assert names == export_onnx.INPUT_NAMES
    assert [o.name for o in model.graph.output] == export_onnx.OUTPUT_NAMES
    dims = {i.name: [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim]
            for i in model.graph.input}
    assert dims["P"] == ["N", 3] and dims["Q"] == ["M", 3]
    assert dims["nbr_P"] == ["N", 32] and dims["nbr_Q"] == ["M", 32]
    props = {p.key: p.value for p in model.metadata_props}
    assert props["pcam_onnx_interface"] == export_onnx.INTERFACE_VERSION
    assert props["pcam_synthetic_seed"] == meta["pcam_synthetic_seed"]


@pytest.mark.parametrize("parity_path", PARITY, ids=lambda p: p.name)
def test_onnxruntime_matches_the_torch_reference(graph, parity_path):
    t = load_file(str(parity_path))
    sess = session(graph[0])
    ext = extent(t["Q"])
    for sparse, prefix in ((False, "soft"), (True, "sparse")):
        matched, weights, argmax = run(sess, t["P"], t["Q"], t["nbr_P"], t["nbr_Q"], sparse)
        assert matched.shape == t["P"].shape and matched.dtype == np.float32
        assert weights.shape == (len(t["P"]),)
        same = float((argmax == t["sparse_argmax"]).mean())
        assert same >= 0.999, f"{prefix}: argmax equal on {same:.4f}"
        err_m = float(np.linalg.norm(matched - t[f"{prefix}_matched"], axis=1).max()) / ext
        if sparse:
            ok = argmax == t["sparse_argmax"]
            err_m = float(np.linalg.norm((matched - t["sparse_matched"])[ok], axis=1).max()) / ext
        err_w = float(np.abs(weights - t[f"{prefix}_weights_raw"]).max())
        print(f"{parity_path.name} {prefix}: matched {err_m:.2e} of extent, weights {err_w:.2e}")
        assert err_m < 1e-4, f"{prefix} matched error {err_m:.3e} of extent"
        assert err_w < 1e-4, f"{prefix} weights error {err_w:.3e}"


def test_other_point_counts_and_threads_agree_with_torch(graph):
    """A size the graph was not traced with (dynamic axes really are dynamic), N != M."""
    path, _ = graph
    model, _ = export_onnx.load_model(synthetic_seed=int(graph[1]["pcam_synthetic_seed"]))
    gen = torch.Generator().manual_seed(7)
    p = torch.rand(150, 3, generator=gen)
    q = torch.rand(97, 3, generator=gen)
    inputs = (p, q, knn(p), knn(q), torch.ones(1, dtype=torch.int64))
    torch.set_num_threads(1)
    with torch.no_grad():
        ref = export_onnx.OnnxNetwork(model)(*inputs)
    for threads in (1, 2):
        out = run(session(path, threads), *(x.numpy() for x in inputs[:4]), True)
        np.testing.assert_array_equal(out[2], ref[2].numpy())
        np.testing.assert_allclose(out[0], ref[0].numpy(), atol=1e-6)
        np.testing.assert_allclose(out[1], ref[1].numpy(), atol=1e-4)


def test_export_refuses_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="opset"):
        export_onnx.export(str(tmp_path / "x.onnx"), synthetic_seed=1, opset=13)
    with pytest.raises(FileNotFoundError):
        export_onnx.export(str(tmp_path / "x.onnx"), weights=str(tmp_path / "missing.safetensors"))
    with pytest.raises(ValueError, match="exactly one"):
        export_onnx.load_model()
    assert not os.path.exists(tmp_path / "x.onnx")
