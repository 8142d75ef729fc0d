"""Shared fixtures: synthetic weights (no trained model needed) and the demo pair; the rules
for parts a machine may lack (``absent``)."""

import os
from pathlib import Path

import numpy as np
import pytest

import pcam

REPO = Path(__file__).resolve().parents[3]
DEMO = REPO / "data" / "demo"
SOURCE = DEMO / "bun000.ply"
TARGET = DEMO / "bun045.ply"
GT = DEMO / "bun000_to_bun045_gt.txt"
SEED = 1234
NUM_POINTS = 512


@pytest.fixture(scope="session")
def model_bytes():
    return pcam._pcam._synthetic_model_bytes(SEED)


@pytest.fixture(scope="session")
def model(model_bytes):
    # Synthetic weights carry no input convention, which loading them says (tested on its own).
    with pytest.warns(UserWarning, match="no input convention"):
        return pcam.Model.from_bytes(model_bytes, "synthetic")


@pytest.fixture(scope="session")
def model_file(tmp_path_factory, model_bytes):
    path = tmp_path_factory.mktemp("model") / "synthetic.safetensors"
    path.write_bytes(model_bytes)
    return path


@pytest.fixture(scope="session")
def source():
    return pcam.read_point_cloud(SOURCE)


@pytest.fixture(scope="session")
def target():
    return pcam.read_point_cloud(TARGET)


@pytest.fixture(scope="session")
def base(model, source, target):
    """The reference result: the demo pair at 512 points, seed 0."""
    return pcam.register(source, target, num_points=NUM_POINTS, model=model)


def cli_binary():
    """The Rust command, if it was built (target/release/pcam, or $PCAM_CLI)."""
    explicit = os.environ.get("PCAM_CLI")
    if explicit:
        return Path(explicit)
    target_dir = Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    if not target_dir.is_absolute():
        target_dir = REPO / target_dir
    return target_dir / "release" / "pcam"


def same_result(a, b):
    """Bit-identical registrations (transform, weights, matches, fitness, inlier RMSE: pcam-core
    sums the squared distances over fixed chunks in order, whatever the thread count)."""
    assert np.array_equal(a.target_from_source, b.target_from_source)
    assert np.array_equal(a.weights, b.weights)
    assert np.array_equal(a.weights_raw, b.weights_raw)
    for x, y in zip(a.matches, b.matches):
        assert np.array_equal(x, y)
    assert a.fitness == b.fitness
    assert a.inlier_rmse == b.inlier_rmse
    assert a.confidence_mass == b.confidence_mass


def _load_absent_parts():
    """training/tests/absent_parts.py, by path (one definition for both suites)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "pcam_absent_parts", REPO / "training" / "tests" / "absent_parts.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# Parts a machine may lack (shared data, the onnx wheel, a bf16 CPU, ...): a skip on a
# developer's machine, a failure in CI unless PCAM_ABSENT declares the part. The two report
# hooks fail any other skip in CI. See training/tests/absent_parts.py.
_parts = _load_absent_parts()
absent = _parts.absent
import_or_absent = _parts.import_or_absent
present_or_absent = _parts.present_or_absent
in_ci = _parts.in_ci
pytest_runtest_makereport = _parts.pytest_runtest_makereport
pytest_make_collect_report = _parts.pytest_make_collect_report
