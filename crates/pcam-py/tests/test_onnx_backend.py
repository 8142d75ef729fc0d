"""``backend=`` of pcam.Model: the ONNX Runtime backend (wheels built with the ``onnx`` feature)
against the native engine, and the clear errors of a default wheel.

The ONNX comparison needs PCAM_ONNX_DEFAULT (a graph exported from
models/pcam-default.safetensors) and ORT_DYLIB_PATH; scripts/test.sh builds an ``onnx`` wheel
and provides both (with PCAM_ONNX_REQUIRED=1, a missing one fails instead of skipping).
"""

import os
from pathlib import Path

import numpy as np
import pytest

import pcam
from conftest import absent

REPO = Path(__file__).resolve().parents[3]
WEIGHTS = REPO / "models" / "pcam-default.safetensors"
DEMO = REPO / "data" / "demo"


def has_onnx_backend():
    try:
        pcam.Model.from_bytes(pcam._pcam._synthetic_model_bytes(1)).with_backend(
            "onnx", onnx_model="/nonexistent.onnx")
    except pcam.OnnxError as e:
        return "no ONNX Runtime backend" not in str(e)
    return True


ONNX_BUILD = has_onnx_backend()


def test_unknown_backend_and_stray_options_are_invalid_options():
    model = pcam.Model.from_bytes(pcam._pcam._synthetic_model_bytes(1))
    assert model.backend == "native"
    with pytest.raises(pcam.InvalidOptionError, match="'native' or 'onnx'"):
        model.with_backend("tensorrt")
    with pytest.raises(pcam.InvalidOptionError, match="need backend='onnx'"):
        model.with_backend("native", onnx_provider="cuda")
    assert model.with_backend("native").backend == "native"


def test_onnx_backend_errors_are_clear_in_either_build():
    # The default wheel names the missing feature; an onnx wheel names the missing graph file.
    expected = "no ONNX graph at /nonexistent/model.onnx" if ONNX_BUILD else "--features onnx"
    with pytest.raises(pcam.OnnxError, match=expected):
        pcam.Model.load(WEIGHTS, backend="onnx", onnx_model="/nonexistent/model.onnx")


def onnx_graph():
    graph = os.environ.get("PCAM_ONNX_DEFAULT")
    ready = ONNX_BUILD and graph and os.path.isfile(graph) and os.environ.get("ORT_DYLIB_PATH")
    if not ready:
        if os.environ.get("PCAM_ONNX_REQUIRED") == "1":
            pytest.fail("ONNX tests required: an onnx wheel, PCAM_ONNX_DEFAULT and ORT_DYLIB_PATH")
        absent("onnx", "needs a wheel with the onnx feature, PCAM_ONNX_DEFAULT and ORT_DYLIB_PATH")
    return graph


def test_onnx_backend_gives_the_native_registration():
    graph = onnx_graph()
    native = pcam.Model.load(WEIGHTS)
    onnx = pcam.Model.load(WEIGHTS, backend="onnx", onnx_model=graph)
    assert onnx.backend == "onnx" and "backend='onnx'" in repr(onnx)
    assert onnx.sha256 == native.sha256
    src = pcam.read_point_cloud(DEMO / "bun000.ply")
    tgt = pcam.read_point_cloud(DEMO / "bun045.ply")
    exact = dict(num_points=1024, units="metric", rotation_search="none", refine="none")
    a = native.register(src, tgt, **exact)
    b = onnx.register(src, tgt, **exact)
    np.testing.assert_allclose(b.target_from_source, a.target_from_source, atol=1e-4)
    np.testing.assert_allclose(b.weights_raw, a.weights_raw, atol=1e-3)
    assert "onnx" in b.timings and "matcher" not in b.timings
    # pcam.register takes such a model too, and with_backend goes back to the native engine.
    c = pcam.register(src, tgt, model=onnx, map="sparse", **exact)
    assert c.matched_indices is not None
    # the default pipeline (rotation search, ICP) runs on ONNX Runtime too, to the same pose
    d = native.register(src, tgt)
    e = onnx.register(src, tgt)
    np.testing.assert_allclose(e.target_from_source, d.target_from_source, atol=1e-3)
    assert onnx.with_backend("native").backend == "native"


def test_onnx_backend_errors():
    graph = onnx_graph()
    with pytest.raises(pcam.InvalidOptionError, match="onnx_model"):
        pcam.Model.load(WEIGHTS, backend="onnx")
    with pytest.raises(pcam.OnnxError, match="no ONNX graph"):
        pcam.Model.load(WEIGHTS, backend="onnx", onnx_model="/nonexistent/m.onnx")
    with pytest.raises(pcam.InvalidOptionError, match="provider"):
        pcam.Model.load(WEIGHTS, backend="onnx", onnx_model=graph, onnx_provider="tpu")
    # The CPU-only onnxruntime wheel: CUDA is refused, not silently replaced by the CPU.
    with pytest.raises(pcam.OnnxError, match="CUDA execution provider is not available"):
        pcam.Model.load(WEIGHTS, backend="onnx", onnx_model=graph, onnx_provider="cuda")
    other = pcam.Model.from_bytes(pcam._pcam._synthetic_model_bytes(7))
    with pytest.raises(pcam.OnnxError, match="exported from other weights"):
        other.with_backend("onnx", onnx_model=graph)
