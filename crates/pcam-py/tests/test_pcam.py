"""Tests of the pcam Python package (synthetic weights; the demo bunny pair at 512 points)."""

import hashlib
import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

import pcam
from conftest import GT, NUM_POINTS, SEED, SOURCE, TARGET, absent, cli_binary, same_result

# --------------------------------------------------------------------------------------------
# Reading clouds
# --------------------------------------------------------------------------------------------


def read_binary_ply_xyz(path):
    """An independent reader for the demo files (binary little-endian float32 x y z)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii")
    assert "binary_little_endian" in header
    n = int(header.split("element vertex ")[1].split()[0])
    return np.frombuffer(data[end : end + 12 * n], dtype="<f4").reshape(n, 3)


def test_read_point_cloud_matches_an_independent_reader(source):
    expected = read_binary_ply_xyz(SOURCE)
    assert source.shape == (40256, 3)
    assert source.dtype == np.float64
    assert source.flags["C_CONTIGUOUS"]
    assert np.array_equal(source, expected.astype(np.float64))
    # str and os.PathLike both work
    assert np.array_equal(pcam.read_point_cloud(str(SOURCE)), source)


def test_write_point_cloud_round_trips(tmp_path, source):
    for ext, exact in ((".npy", True), (".xyz", True), (".ply", False)):
        path = tmp_path / f"out{ext}"
        pcam.write_point_cloud(path, source[:100])
        back = pcam.read_point_cloud(path)
        if exact:
            assert np.array_equal(back, source[:100])
        else:  # PLY is float32
            assert np.array_equal(back, source[:100].astype(np.float32).astype(np.float64))
    with pytest.raises(pcam.UnsupportedFormatError):
        pcam.write_point_cloud(tmp_path / "out.foo", source[:10])
    with pytest.raises(ValueError):
        pcam.write_point_cloud(tmp_path / "out.npy", source[:, :2])


def test_read_point_cloud_errors(tmp_path):
    with pytest.raises(pcam.FileReadError) as e:
        pcam.read_point_cloud(tmp_path / "missing.ply")
    assert isinstance(e.value, OSError) and isinstance(e.value, pcam.PcamError)
    assert e.value.errno == 2
    assert e.value.path.endswith("missing.ply")
    assert "missing.ply" in str(e.value)

    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n")
    with pytest.raises(pcam.MalformedFileError) as e:
        pcam.read_point_cloud(bad)
    assert e.value.path.endswith("bad.ply") and e.value.format and e.value.reason

    other = tmp_path / "cloud.foo"
    other.write_text("1 2 3\n")
    with pytest.raises(pcam.UnsupportedFormatError) as e:
        pcam.read_point_cloud(other)
    assert ".foo" in str(e.value) and e.value.path.endswith("cloud.foo")


# --------------------------------------------------------------------------------------------
# dtypes and memory layouts give identical results
# --------------------------------------------------------------------------------------------


def test_float32_and_float64_inputs_of_the_same_values_are_identical(model, source, target):
    s32, t32 = source.astype(np.float32), target.astype(np.float32)
    r32 = pcam.register(s32, t32, num_points=NUM_POINTS, model=model)
    r64 = pcam.register(s32.astype(np.float64), t32.astype(np.float64), num_points=NUM_POINTS, model=model)
    same_result(r32, r64)
    assert r32.target_from_source.dtype == np.float64
    assert r32.target_from_source.shape == (4, 4)


def test_layouts_give_identical_results(model, source, target, base):
    # Fortran order
    r = pcam.register(np.asfortranarray(source), np.asfortranarray(target), num_points=NUM_POINTS, model=model)
    same_result(r, base)
    # strided views (every other column of a wider buffer, every row of a two-row interleave)
    wide_s = np.zeros((source.shape[0], 7))
    wide_s[:, 1:7:2] = source
    tall_t = np.zeros((2 * target.shape[0], 3))
    tall_t[::2] = target
    sv, tv = wide_s[:, 1:7:2], tall_t[::2]
    assert not sv.flags["C_CONTIGUOUS"] and not tv.flags["C_CONTIGUOUS"]
    r = pcam.register(sv, tv, num_points=NUM_POINTS, model=model)
    same_result(r, base)
    # a transposed (3, N) buffer viewed as (N, 3), and non-native byte order
    r = pcam.register(np.ascontiguousarray(source.T).T, target.astype(">f8"), num_points=NUM_POINTS, model=model)
    same_result(r, base)


def test_paths_and_array_likes_equal_arrays(model, source, target, base):
    same_result(pcam.register(SOURCE, str(TARGET), num_points=NUM_POINTS, model=model), base)
    # nested lists go through numpy.asarray(float64)
    same_result(pcam.register(source.tolist(), target, num_points=NUM_POINTS, model=model), base)


def test_float32_strided_and_fortran(model, source, target):
    s32, t32 = source.astype(np.float32), target.astype(np.float32)
    ref = pcam.register(s32, t32, num_points=NUM_POINTS, model=model)
    wide = np.zeros((s32.shape[0], 6), dtype=np.float32)
    wide[:, ::2] = s32
    r = pcam.register(wide[:, ::2], np.asfortranarray(t32), num_points=NUM_POINTS, model=model)
    same_result(r, ref)


# --------------------------------------------------------------------------------------------
# Shape / dtype / argument errors (builtin exceptions)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad, exc, words",
    [
        (np.zeros((100, 2)), ValueError, ["(N, 3)", "(100, 2)"]),
        (np.zeros(300), ValueError, ["(N, 3)", "(300,)"]),
        (np.zeros((100, 3, 1)), ValueError, ["(N, 3)", "(100, 3, 1)"]),
        (np.zeros((100, 3), dtype=np.int64), TypeError, ["float32 or float64", "int64"]),
        (np.zeros((100, 3), dtype=np.float16), TypeError, ["float16"]),
        (np.zeros((100, 3), dtype=np.complex128), TypeError, ["complex128"]),
        ({"a": 1}, TypeError, ["dict"]),
    ],
)
def test_wrong_shape_or_dtype(model, target, bad, exc, words):
    with pytest.raises(exc) as e:
        pcam.register(bad, target, model=model)
    assert not isinstance(e.value, pcam.PcamError)
    for w in words:
        assert w in str(e.value), str(e.value)
    assert "source" in str(e.value)


def test_wrong_argument_types(model, source, target):
    with pytest.raises(TypeError, match="model must be"):
        pcam.register(source, target, model=123)
    with pytest.raises(TypeError):
        pcam.register(source, target, num_points="many", model=model)
    with pytest.raises(TypeError):
        pcam.register(source, target, 0.05, model=model)  # options are keyword-only


# --------------------------------------------------------------------------------------------
# Every PcamError path
# --------------------------------------------------------------------------------------------

EXPECTED_CLASSES = {
    "Io": ("FileReadError", OSError, {"path": "/no/such/file.ply", "errno": 2}),
    "MalformedFile": ("MalformedFileError", ValueError, {"path": "bad.ply", "format": "PLY", "reason": "truncated"}),
    "UnsupportedFormat": ("UnsupportedFormatError", ValueError, {"path": "cloud.foo"}),
    "EmptyCloud": ("EmptyCloudError", ValueError, {"which": "source"}),
    "TooFewPoints": (
        "TooFewPointsError",
        ValueError,
        {"which": "target", "num_points": 10, "num_neighbors": 32, "before_voxel": 3000},
    ),
    "NonFiniteCoordinate": ("NonFiniteCoordinateError", ValueError, {"which": "source", "index": 7}),
    "DegenerateGeometry": ("DegenerateGeometryError", ValueError, {"reason": "collinear"}),
    "NoConfidentMatches": ("NoConfidentMatchesError", None, {"threshold": 0.5, "top_n": 3}),
    "InvalidWeights": ("InvalidWeightsError", ValueError, {"source_name": "w.safetensors"}),
    "Safetensors": ("SafetensorsError", ValueError, {"reason": "header too large"}),
    "InvalidOption": ("InvalidOptionError", ValueError, {"name": "voxel", "reason": "must be positive"}),
    "TooManyPoints": ("TooManyPointsError", ValueError, {"which": "source", "num_points": 200, "limit": 100}),
    "Onnx": ("OnnxError", RuntimeError, {}),
    "Cancelled": ("CancelledError", None, {}),
    "InvalidBatch": ("InvalidBatchError", ValueError, {"reason": 'two pairs are named "a"'}),
}


def test_every_core_variant_maps_to_its_own_class():
    variants = list(pcam._pcam._CORE_VARIANTS)
    assert sorted(variants) == sorted(EXPECTED_CLASSES)
    seen = set()
    for variant in variants:
        exc, rust_message = pcam._pcam._core_error_for_test(variant)
        name, mixin, attrs = EXPECTED_CLASSES[variant]
        cls = getattr(pcam, name)
        assert type(exc) is cls, (variant, type(exc))
        assert issubclass(cls, pcam.PcamError) and cls is not pcam.PcamError
        assert cls.__module__ == "pcam" and cls.__doc__
        if mixin is not None:
            assert isinstance(exc, mixin)
        assert str(exc) == rust_message
        for k, v in attrs.items():
            assert getattr(exc, k) == v, (variant, k)
        seen.add(cls)
    assert len(seen) == len(variants)  # one to one
    for name in pcam._pcam._EXCEPTION_NAMES:
        assert name in pcam.__all__


def test_empty_cloud(model, target):
    with pytest.raises(pcam.EmptyCloudError) as e:
        pcam.register(np.zeros((0, 3)), target, model=model)
    assert e.value.which == "source"


def test_too_few_points(model, source):
    with pytest.raises(pcam.TooFewPointsError) as e:
        pcam.register(source, source[:10], model=model)
    assert (e.value.which, e.value.num_points, e.value.num_neighbors) == ("target", 10, pcam.NUM_NEIGHBORS)
    assert e.value.before_voxel in (None, 10)


def test_non_finite_coordinate(model, source, target):
    s = source.copy()
    s[5, 1] = np.nan
    with pytest.raises(pcam.NonFiniteCoordinateError) as e:
        pcam.register(s, target, model=model)
    assert (e.value.which, e.value.index) == ("source", 5)


def test_degenerate_geometry(model, target):
    with pytest.raises(pcam.DegenerateGeometryError):
        pcam.register(np.ones((100, 3)), target, model=model)


def test_no_confident_matches(model, source, target):
    with pytest.raises(pcam.NoConfidentMatchesError) as e:
        pcam.register(source, target, num_points=64, threshold=2.0, model=model)
    assert e.value.threshold == 2.0 and e.value.top_n is None


def test_too_many_points(model, source, target):
    with pytest.raises(pcam.TooManyPointsError) as e:
        pcam.register(source, target, max_points=1000, model=model)
    assert (e.value.which, e.value.num_points, e.value.limit) == ("source", 40256, 1000)


def test_file_errors_through_register(model, tmp_path, target):
    with pytest.raises(pcam.FileReadError):
        pcam.register(tmp_path / "nope.ply", target, model=model)
    with pytest.raises(pcam.UnsupportedFormatError):
        (tmp_path / "x.foo").write_text("1 2 3\n")
        pcam.register(tmp_path / "x.foo", target, model=model)


@pytest.mark.parametrize(
    "options, name",
    [
        ({"voxel": -1.0}, "voxel"),
        ({"voxel": float("nan")}, "voxel"),
        ({"map": "dense"}, "map"),
        ({"refine": "bundle"}, "refine"),
        ({"top_n": 0}, "top_n"),
        ({"num_points": -1}, "num_points"),
        ({"seed": -1}, "seed"),
        ({"threshold": float("inf")}, "threshold"),
        ({"icp_distance": 0.0, "refine": "icp"}, "icp_distance"),
        ({"fitness_distance": -2.0}, "fitness_distance"),
        ({"safeguard": float("nan")}, "safeguard"),
        ({"max_points": 0}, "max_points"),
    ],
)
def test_invalid_options(model, source, target, options, name):
    with pytest.raises(pcam.InvalidOptionError) as e:
        pcam.register(source, target, model=model, **options)
    assert isinstance(e.value, ValueError)
    assert e.value.name == name
    assert name in str(e.value)


def test_invalid_option_fails_before_loading_the_model(source, target):
    with pytest.raises(pcam.InvalidOptionError):
        pcam.register(source, target, voxel=0.0, model="/no/such/model.safetensors")


def test_unused_icp_distance_warns(model, source):
    with pytest.warns(UserWarning, match="icp_distance"):
        with pytest.raises(pcam.TooFewPointsError):
            pcam.register(source[:10], source[:10], icp_distance=0.1, refine="none", model=model)


def test_a_safeguard_off_the_exact_path_warns(source, target):
    # The bundled model's default pipeline (rotation search, scale-free units) has no safeguard
    # step: a safeguard set there is reported, not silently dropped.
    small = dict(num_points=256, refine="none")
    with pytest.warns(UserWarning, match="safeguard has no effect"):
        pcam.register(source, target, safeguard=930.0, **small)


def test_sensors_at_origin_on_the_exact_path_warn(source, target):
    # The exact path gives no verdict, so the free space is not assessed there: said, not dropped.
    exact = dict(num_points=256, refine="none", units="metric", rotation_search="none")
    with pytest.warns(UserWarning, match="sensors at the origins have no effect"):
        reg = pcam.register(source, target, sensors_at_origin=True, **exact)
    assert reg.free_space_violation is None


def test_a_model_without_input_convention_warns_once_at_load(model_bytes, model_file, source):
    # The clouds go to such a network as given, in their own units: said when the model is
    # read (from a file, from bytes, or from a path passed to register), not at every call.
    for load in (
        lambda: pcam.Model.load(model_file),
        lambda: pcam.Model.from_bytes(model_bytes, "synthetic"),
    ):
        with pytest.warns(UserWarning, match="no input convention") as caught:
            m = load()
        assert len([w for w in caught if "no input convention" in str(w.message)]) == 1
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            pcam.register(source, source, num_points=256, refine="none", model=m)
    with pytest.warns(UserWarning, match=str(model_file).replace("\\", "\\\\")):
        pcam.register(source, source, num_points=256, refine="none", model=str(model_file))
    if pcam.has_bundled_model():
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert "pcam_convention" in pcam.Model.default().metadata


def test_model_errors(tmp_path):
    with pytest.raises(pcam.FileReadError):
        pcam.Model.load(tmp_path / "none.safetensors")
    with pytest.raises(pcam.FileReadError):
        pcam.Model.load(tmp_path)  # a directory
    with pytest.raises(pcam.SafetensorsError):
        pcam.Model.from_bytes(b"definitely not safetensors")
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x00" * 3)
    with pytest.raises(pcam.SafetensorsError):
        pcam.Model.load(garbage)
    # A valid safetensors container without the network's tensors.
    header = json.dumps({"foo": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}}).encode()
    wrong = tmp_path / "wrong.safetensors"
    wrong.write_bytes(struct.pack("<Q", len(header)) + header + struct.pack("<f", 1.0))
    with pytest.raises(pcam.InvalidWeightsError) as e:
        pcam.Model.load(wrong)
    assert "missing" in str(e.value) and "foo" in str(e.value)


def test_default_model():
    if pcam.has_bundled_model():
        m = pcam.Model.default()
        assert m.origin == "embedded" and len(m.sha256) == 64
        assert pcam.Model.default().sha256 == m.sha256
    else:
        with pytest.raises(pcam.PcamError, match="no model was bundled"):
            pcam.Model.default()
        with pytest.raises(pcam.PcamError, match="no model was bundled"):
            pcam.register(np.zeros((40, 3)), np.zeros((40, 3)))


def test_a_rust_panic_becomes_internal_error():
    with pytest.raises(pcam.InternalError) as e:
        pcam._pcam._panic_for_test("boom 42")
    assert isinstance(e.value, pcam.PcamError) and isinstance(e.value, RuntimeError)
    assert "boom 42" in str(e.value)
    # The interpreter is fine afterwards.
    assert pcam.has_bundled_model() in (True, False)


# --------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------


def test_model_properties(model, model_bytes, model_file, base, source, target):
    assert model.name == f"synthetic-seed-{SEED}"
    assert model.default_map == "soft"
    assert model.sha256 == hashlib.sha256(model_bytes).hexdigest()
    assert model.metadata == {"pcam_name": f"synthetic-seed-{SEED}"}
    loaded = pcam.Model.load(model_file)
    assert loaded.sha256 == model.sha256 and loaded.origin == str(model_file)
    assert "synthetic" in repr(loaded)
    # Model.register, a Model and a path as model= all agree.
    same_result(loaded.register(source, target, num_points=NUM_POINTS), base)
    same_result(pcam.register(source, target, num_points=NUM_POINTS, model=str(model_file)), base)


# --------------------------------------------------------------------------------------------
# The result and its record
# --------------------------------------------------------------------------------------------


def test_registration_attributes(base):
    T = base.target_from_source
    assert T.shape == (4, 4) and T.dtype == np.float64
    assert np.allclose(T[3], [0, 0, 0, 1])
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    assert np.array_equal(base.rotation, R) and np.array_equal(base.translation, T[:3, 3])
    assert base.weights.dtype == np.float64 and base.weights.shape == (NUM_POINTS,)
    assert np.isclose(base.weights.sum(), 1.0)
    assert base.weights_raw.dtype == np.float32 and base.weights_raw.shape == (NUM_POINTS,)
    src, matched = base.matches
    assert src.shape == matched.shape == (NUM_POINTS, 3) and src.dtype == matched.dtype == np.float64
    assert base.target_points.shape == (NUM_POINTS, 3)
    assert base.matched_indices is None  # soft map
    assert base.map == "soft" and base.refinement == "none" and base.safeguard_fired is False
    assert 0 < base.num_confident <= NUM_POINTS
    assert np.isclose(base.confidence_mass, base.weights_raw.astype(np.float64).sum())
    assert 0.0 <= base.fitness <= 1.0 and base.inlier_rmse >= 0.0 and base.fitness_distance > 0
    assert list(base.timings)[-1] == "total" and "matcher" in base.timings
    assert all(isinstance(v, float) and v >= 0 for v in base.timings.values())
    assert base.source_counts == {"input": 40256, "voxelized": 40256, "sampled": NUM_POINTS}
    assert base.target_counts["input"] == 40097
    assert base.model_name == f"synthetic-seed-{SEED}" and base.seed == 0
    assert "Registration(" in repr(base)
    # Matches are in the source's input frame: the sampled source points are input points.
    assert np.isin(src.view([("", src.dtype)] * 3), pcam.read_point_cloud(SOURCE).view([("", src.dtype)] * 3)).all()


# The record is the core's (pcam_core::record), the same object `pcam register` writes: its keys
# are those of the committed example, less the batch-only ones (name, gt).
RECORD_EXAMPLE = os.path.join(os.path.dirname(__file__), "..", "..", "..", "tests", "data", "record-v3.json")
with open(RECORD_EXAMPLE) as _f:
    RECORD_KEYS = [k for k in json.load(_f) if k not in ("name", "gt")]


def test_to_dict_schema(base, model):
    d = base.to_dict()
    assert list(d) == RECORD_KEYS
    assert d["record_version"] == 3
    json.loads(json.dumps(d))  # plain JSON types only
    assert json.loads(base.to_json()) == json.loads(json.dumps(d))
    assert d["version"] == pcam.__version__
    assert d["source"] is None and d["target"] is None  # arrays, not files
    assert d["convention"] == pcam.CONVENTION
    assert np.array_equal(np.array(d["target_from_source"]), base.target_from_source)
    assert np.array_equal(np.array(d["network_target_from_source"]), base.network_target_from_source)
    R = base.rotation
    angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    assert np.isclose(d["rotation_angle_deg"], angle, atol=1e-6)
    assert np.isclose(d["translation_norm"], np.linalg.norm(base.translation))
    assert len(d["euler_zyx_deg"]) == 3
    assert d["points"] == {"source": base.source_counts, "target": base.target_counts, "matches": NUM_POINTS}
    assert (d["fitness"], d["inlier_rmse"], d["fitness_distance"]) == (base.fitness, base.inlier_rmse, base.fitness_distance)
    c = d["confidence"]
    assert list(c) == ["mass", "num_above_threshold", "num_matches", "threshold", "top_n", "mean_raw", "min_raw", "max_raw"]
    assert c["mass"] == base.confidence_mass and c["num_above_threshold"] == base.num_confident
    assert c["num_matches"] == NUM_POINTS and c["threshold"] is None and c["top_n"] is None
    w = base.weights_raw.astype(np.float64)
    assert np.isclose(c["mean_raw"], w.mean()) and c["min_raw"] == w.min() and c["max_raw"] == w.max()
    assert d["map"] == "soft"
    assert d["refinement"] == {"method": "none", "icp_distance": None, "icp_distance_rule": None, "applied": False}
    assert d["safeguard"] is None and d["safeguard_fired"] is False and isinstance(d["planar_warning"], bool)
    assert d["model"] == {"name": model.name, "sha256": model.sha256, "origin": "bytes"}
    assert d["seed"] == 0
    assert list(d["options"]) == ["config", "voxel", "num_points", "center", "max_points", "threads", "kernels"]
    assert d["options"]["kernels"] in ("avx512", "avx2", "generic")
    assert d["options"]["num_points"] == NUM_POINTS and d["options"]["threads"] >= 1
    assert d["timings_s"] == base.timings


def test_options_reach_the_pipeline(model, source, target):
    r = pcam.register(source, target, num_points=256, map="sparse", top_n=10, refine="icp",
                      voxel=0.002, center=True, seed=3, model=model)
    assert r.map == "sparse" and r.matched_indices is not None and r.matched_indices.dtype == np.uint32
    # (the matches went through the float32 network in the centred frame: equal up to rounding)
    assert np.allclose(r.target_points[r.matched_indices], r.matches[1], rtol=0, atol=1e-6)
    assert r.num_confident == 10 and np.count_nonzero(r.weights) == 10
    assert r.refinement == "icp" and r.source_counts["voxelized"] < 40256
    d = r.to_dict()
    assert d["refinement"] == {"method": "icp", "icp_distance": 0.004, "icp_distance_rule": "2·voxel", "applied": True}
    assert d["options"]["voxel"] == 0.002 and d["options"]["center"] is True and d["seed"] == 3
    assert d["confidence"]["top_n"] == 10
    assert "icp" in r.timings
    s = pcam.register(source, target, num_points=128, safeguard=1e9, refine="opt", model=model)
    assert s.safeguard_fired and "safeguard" in s.timings
    assert s.to_dict()["refinement"]["applied"] is False  # opt is skipped when the safeguard fires


# --------------------------------------------------------------------------------------------
# Threads: the GIL is released
# --------------------------------------------------------------------------------------------


def test_two_threads_register_at_once(model, source, target):
    pairs = [(source, target), (target, source)]
    sequential = [pcam.register(s, t, num_points=NUM_POINTS, model=model) for s, t in pairs]
    start = threading.Barrier(2)

    def work(pair):
        start.wait()
        return pcam.register(pair[0], pair[1], num_points=NUM_POINTS, model=model)

    with ThreadPoolExecutor(2) as pool:
        parallel = list(pool.map(work, pairs))
    for a, b in zip(parallel, sequential):
        same_result(a, b)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="[absent: posix] named pipes (POSIX)")
def test_the_gil_is_released_while_computing(tmp_path, model, source, target):
    """Other Python threads run while a registration computes, whatever the machine's speed.

    The source is a named pipe that a separate process (independent of this interpreter's GIL)
    fills: that process can only exit once the registration's own read has opened the pipe and
    taken the data, so its exit proves the call is under way. The main thread then has to
    complete round trips with a helper thread (each one needs the GIL twice) and takes the time.
    With the GIL held, no Python thread runs between the call's start and its return, so that
    time is at least t0 + timings["total"] (t0: just before the call; "total" is measured
    inside it): the test fails deterministically. With the GIL released, the round trips take
    microseconds to milliseconds of a registration that lasts about a second.
    """
    npy = tmp_path / "source-data.npy"
    np.save(npy, source)
    fifo = tmp_path / "source.npy"
    os.mkfifo(fifo)
    writer = subprocess.Popen(["sh", "-c", 'exec cat "$1" > "$2"', "sh", str(npy), str(fifo)])
    watchdog = threading.Timer(120.0, writer.kill)  # only if the registration never reads
    watchdog.start()
    result, errors, started = [], [], []

    def work():
        try:
            started.append(time.perf_counter())
            result.append(pcam.register(fifo, target, num_points=4 * NUM_POINTS, model=model))
        except BaseException as e:  # reported by the main thread
            errors.append(e)
            writer.kill()

    ping, pong, stop = threading.Event(), threading.Event(), threading.Event()

    def helper():
        while ping.wait(120.0) and not stop.is_set():
            ping.clear()
            pong.set()

    echo = threading.Thread(target=helper, daemon=True)
    echo.start()
    worker = threading.Thread(target=work)
    worker.start()
    try:
        rc = writer.wait()
        assert rc == 0, ("the writer of the named pipe failed or was killed", rc, errors)
        rounds = 0
        for _ in range(20):
            ping.set()
            if not pong.wait(120.0):
                break
            pong.clear()
            rounds += 1
        observed = time.perf_counter()
    finally:
        watchdog.cancel()
        stop.set()
        ping.set()
        worker.join(300.0)
    assert not worker.is_alive() and not errors, errors
    (r,) = result
    assert rounds == 20
    assert r.source_counts["input"] == len(source)
    # Before the registration's end: it cannot have been holding the GIL.
    ends_no_earlier_than = started[0] + r.timings["total"]
    assert observed < ends_no_earlier_than, (observed - started[0], r.timings["total"])


# --------------------------------------------------------------------------------------------
# register_many
# --------------------------------------------------------------------------------------------


def test_register_many_equals_sequential(model, source, target, base):
    pairs = [(source, target), (target, source), (SOURCE, TARGET), (source.astype(np.float32), target)]
    opts = dict(num_points=NUM_POINTS, model=model)
    # The global pool: the same pool as register() uses, so bit-identical results.
    sequential = [pcam.register(s, t, **opts) for s, t in pairs]
    results = pcam.register_many(pairs, **opts)
    assert len(results) == len(pairs)
    for a, b in zip(results, sequential):
        assert isinstance(a, pcam.Registration)
        same_result(a, b)
    same_result(results[0], base)
    assert results[2].to_dict()["source"] == str(SOURCE)
    # Explicit pools: the pairs run at once equal each pair run alone on a pool of that size.
    for threads in (1, 3):
        together = pcam.register_many(pairs, threads=threads, **opts)
        for pair, a in zip(pairs, together):
            (alone,) = pcam.register_many([pair], threads=threads, **opts)
            same_result(a, alone)
        assert together[0].to_dict()["options"]["threads"] == threads
        # pcam-core may split its sums by the pool size (the blockwise attention does): across
        # pool sizes, results agree to float32 rounding only.
        for a, b in zip(together, sequential):
            assert np.allclose(a.target_from_source, b.target_from_source, rtol=0, atol=1e-4)
    assert pcam.register_many([], model=model) == []


def test_register_many_errors(model, source, target):
    pairs = [(source, target), (source[:10], target), (source, target[:5])]
    out = pcam.register_many(pairs, return_exceptions=True, num_points=NUM_POINTS, model=model)
    assert isinstance(out[0], pcam.Registration)
    assert isinstance(out[1], pcam.TooFewPointsError) and out[1].pair_index == 1 and out[1].which == "source"
    assert isinstance(out[2], pcam.TooFewPointsError) and out[2].pair_index == 2 and out[2].which == "target"
    with pytest.raises(pcam.TooFewPointsError) as e:
        pcam.register_many(pairs, num_points=NUM_POINTS, model=model)
    assert e.value.pair_index == 1  # the first failing pair
    with pytest.raises(TypeError, match="pairs\\[0\\]"):
        pcam.register_many([source], model=model)
    with pytest.raises(ValueError, match="2 items"):
        pcam.register_many([(source,)], model=model)
    with pytest.raises(ValueError, match="pairs\\[0\\]\\[1\\]"):
        pcam.register_many([(source, np.zeros((5, 2)))], model=model)
    with pytest.raises(TypeError):
        pcam.register_many(42, model=model)
    with pytest.raises(pcam.InvalidOptionError):
        pcam.register_many([(source, target)], threads=0, model=model)
    with pytest.raises(pcam.InvalidOptionError):
        pcam.register_many([(source, target)], map="dense", model=model)


@pytest.mark.skipif(sys.platform == "win32", reason="[absent: posix] POSIX signals")
def test_register_many_stops_on_ctrl_c(model, source, target):
    small_s, small_t = source[::8], target[::8]
    # Warm timing (the first call pays one-off costs), so that the batch surely outlasts the timer.
    pcam.register(small_s, small_t, num_points=NUM_POINTS, model=model)
    one = time.perf_counter()
    pcam.register(small_s, small_t, num_points=NUM_POINTS, model=model)
    one = time.perf_counter() - one
    pairs = [(small_s, small_t)] * 80
    timer = threading.Timer(max(0.2, one), lambda: os.kill(os.getpid(), signal.SIGINT))
    # A process started in the background by a non-interactive shell (as CI may be) inherits
    # SIGINT as ignored, and Python then installs no KeyboardInterrupt handler: install it.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    started = time.perf_counter()
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            pcam.register_many(pairs, threads=2, num_points=NUM_POINTS, model=model)
    finally:
        timer.cancel()
        signal.signal(signal.SIGINT, previous)
    elapsed = time.perf_counter() - started
    # 80 pairs take ~40 × one on 2 threads; stopping waits for the pairs in flight only.
    assert elapsed < 20 * one + 2.0, (elapsed, one)


# --------------------------------------------------------------------------------------------
# evaluate
# --------------------------------------------------------------------------------------------


def rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def rot_axis(axis, deg):
    """Rodrigues: the rotation of ``deg`` degrees about ``axis``."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = np.radians(deg)
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def rigid(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def hand_re_te(est, gt):
    """RE = arccos((trace(R_estᵀ R_gt) − 1) / 2) in degrees, TE = ‖t_est − t_gt‖."""
    cos = (np.trace(est[:3, :3].T @ gt[:3, :3]) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))), np.linalg.norm(est[:3, 3] - gt[:3, 3])


def test_evaluate_against_hand_computed_errors():
    # Each estimate is its GT moved by a known rotation (RE is its angle, whatever the GT's own
    # rotation) and a known offset of the translation (TE); the default thresholds are RE < 15°
    # and TE < 0.3, both strict.
    R_a = rot_axis([1, 2, 2], 25)
    cases = [  # (gt, estimate, known RE, known TE)
        (rigid(R_a, [0.5, -1.0, 2.0]), rigid(R_a @ rot_axis([0, 1, 0], 12), [0.5, -0.9, 2.0]), 12.0, 0.1),
        (rigid(rot_z(-20), [1.0, 2.0, 3.0]), rigid(rot_z(10), [1.0, 2.25, 3.0]), 30.0, 0.25),
        (rigid(np.eye(3), [0.0, 0.0, 0.0]), rigid(rot_axis([1, 0, 0], 5), [0.0, 0.3, 0.0]), 5.0, 0.3),
        (rigid(np.eye(3), [4.0, 5.0, 6.0]), rigid(np.eye(3), [4.0, 5.0, 6.0]), 0.0, 0.0),
        (rigid(rot_z(70), [0.0, 0.0, 1.0]), rigid(rot_axis([3, 0, 4], 14.9) @ rot_z(70), [0.0, 0.0, 1.29]), 14.9, 0.29),
    ]
    gt = [c[0] for c in cases]
    est = [c[1] for c in cases]
    hand = [hand_re_te(e, g) for e, g in zip(est, gt)]
    # arccos is ill-conditioned at 0°: RE there is right to ~1e-6° only (see the clip below).
    re_tol = [1e-5 if re == 0.0 else 1e-9 for _, _, re, _ in cases]
    for (_, _, re, te), (h_re, h_te), tol in zip(cases, hand, re_tol):  # the constructions are right
        assert h_re == pytest.approx(re, abs=tol) and h_te == pytest.approx(te, abs=1e-12)
    expected_success = [True, False, False, True, True]  # RE too large: 2nd; TE not < 0.3: 3rd
    assert [re < 15.0 and te < 0.3 for re, te in hand] == expected_success

    out = pcam.evaluate(est, gt)
    assert len(out["pairs"]) == 5
    for k, (p, (_, _, re, te), (h_re, h_te)) in enumerate(zip(out["pairs"], cases, hand)):
        assert p["re"] == pytest.approx(h_re, abs=re_tol[k]), k
        assert p["te"] == pytest.approx(h_te, abs=1e-12), k
        assert p["re"] == pytest.approx(re, abs=re_tol[k]) and p["te"] == pytest.approx(te, abs=1e-12), k
        assert p["success"] is expected_success[k], k
    # Identical rotations: the released clip of the cosine to 1 − 1e-16 gives
    # arccos(1 − 2⁻⁵³) ≈ 8.5e-7°, not exactly 0.
    assert out["pairs"][3]["re"] == pytest.approx(np.degrees(np.arccos(1 - 2.0**-53)), rel=1e-12)
    assert out["pairs"][3]["te"] == 0.0
    # The aggregates, from the hand-computed errors: 3 of the 5 succeed.
    ok = [h for h, good in zip(hand, expected_success) if good]
    assert out["num_pairs"] == 5 and out["num_success"] == 3
    assert out["recall"] == pytest.approx(3 / 5)
    assert out["re_all"] == pytest.approx(np.mean([h[0] for h in hand]), abs=1e-5)
    assert out["te_all"] == pytest.approx(np.mean([h[1] for h in hand]), abs=1e-12)
    assert out["re"] == pytest.approx(np.mean([h[0] for h in ok]), abs=1e-5)
    assert out["re"] == pytest.approx((12.0 + 0.0 + 14.9) / 3, abs=1e-5)
    assert out["te"] == pytest.approx((0.1 + 0.0 + 0.29) / 3, abs=1e-12)
    assert out["rot_threshold"] == 15.0 and out["trans_threshold"] == 0.3
    # Other thresholds (every pair passes 35° / 0.5, only the 5° one fails 10° / 0.31), a
    # (K, 4, 4) stack, nested lists and a single matrix.
    loose = pcam.evaluate(np.stack(est), [g.tolist() for g in gt], rot_threshold=35.0, trans_threshold=0.5)
    assert loose["recall"] == 1.0 and loose["num_success"] == 5
    assert loose["re"] == pytest.approx(loose["re_all"]) and loose["te"] == pytest.approx(loose["te_all"])
    tight = pcam.evaluate(est, gt, rot_threshold=10.0, trans_threshold=0.31)
    assert [p["success"] for p in tight["pairs"]] == [False, False, True, True, False]
    single = pcam.evaluate(est[0], gt[0])
    assert single["num_pairs"] == 1 and single["recall"] == 1.0
    assert single["re"] == pytest.approx(12.0, abs=1e-9) and single["te"] == pytest.approx(0.1, abs=1e-12)
    none_ok = pcam.evaluate(est[1], gt[1])
    assert none_ok["recall"] == 0.0 and none_ok["re"] is None and none_ok["te"] is None
    assert none_ok["re_all"] == pytest.approx(30.0, abs=1e-9) and none_ok["te_all"] == pytest.approx(0.25)


def test_evaluate_accepts_registrations(base):
    gt = np.loadtxt(GT)
    out = pcam.evaluate([base], [gt])
    R_e, R_g = base.rotation, gt[:3, :3]
    re = np.degrees(np.arccos(np.clip((np.trace(R_e.T @ R_g) - 1) / 2, -1 + 1e-16, 1 - 1e-16)))
    te = np.linalg.norm(gt[:3, 3] - base.translation)
    assert out["pairs"][0]["re"] == pytest.approx(re, abs=1e-9)
    assert out["pairs"][0]["te"] == pytest.approx(te, abs=1e-12)
    assert pcam.evaluate(base, gt)["pairs"] == out["pairs"]


def test_evaluate_errors():
    eye = np.eye(4)
    with pytest.raises(ValueError, match="2 transforms"):
        pcam.evaluate([eye, eye], [eye])
    with pytest.raises(ValueError):
        pcam.evaluate([], [])
    scaled = eye.copy()
    scaled[:3, :3] *= 2
    with pytest.raises(pcam.InvalidOptionError, match="not rigid"):
        pcam.evaluate([scaled], [eye])
    with pytest.raises(pcam.InvalidOptionError):
        pcam.evaluate(eye, eye, rot_threshold=0.0)
    with pytest.raises(ValueError, match="4x4"):
        pcam.evaluate(np.eye(3), np.eye(3))


# --------------------------------------------------------------------------------------------
# python -m pcam, and parity with the Rust command
# --------------------------------------------------------------------------------------------

COMPARED = ["target_from_source", "network_target_from_source", "fitness", "inlier_rmse", "fitness_distance",
            "rotation_angle_deg", "translation_norm", "euler_zyx_deg"]


def assert_records_close(a, b, tol=1e-9):
    for k in COMPARED:
        assert np.allclose(np.array(a[k], dtype=float), np.array(b[k], dtype=float), rtol=0, atol=tol), k
    assert a["points"] == b["points"]
    for k in ("num_above_threshold", "num_matches", "threshold", "top_n"):
        assert a["confidence"][k] == b["confidence"][k], k
    for k in ("mass", "mean_raw", "min_raw", "max_raw"):
        assert a["confidence"][k] == pytest.approx(b["confidence"][k], rel=1e-9, abs=1e-12), k
    for k in ("map", "refinement", "safeguard", "safeguard_fired", "planar_warning", "model", "seed", "convention"):
        assert a[k] == b[k], k


def test_python_m_pcam_register(model, model_file, tmp_path):
    out = tmp_path / "T.json"
    cmd = [sys.executable, "-m", "pcam", "register", str(SOURCE), str(TARGET), "-o", str(out),
           "--model", str(model_file), "--num-points", str(NUM_POINTS), "--seed", "0", "-q"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""
    record = json.loads(out.read_text())
    assert list(record) == RECORD_KEYS
    expected = pcam.register(SOURCE, TARGET, num_points=NUM_POINTS, seed=0, model=model_file).to_dict()
    assert_records_close(record, expected, tol=0)
    assert record["source"] == str(SOURCE) and record["options"]["config"] is None
    # --format txt prints the matrix, --transformed / --save-matches write files; errors exit 1.
    txt = subprocess.run(cmd[:6] + ["--model", str(model_file), "--num-points", "64", "--format", "txt", "--threads", "1",
                          "--transformed", str(tmp_path / "moved.npy"), "--save-matches", str(tmp_path / "m.tsv")],
                         capture_output=True, text=True, timeout=300)
    assert txt.returncode == 0, txt.stderr
    rows = [list(map(float, line.split())) for line in txt.stdout.splitlines()]
    assert len(rows) == 4 and rows[3] == [0.0, 0.0, 0.0, 1.0]
    T = np.array(rows)
    moved = np.load(tmp_path / "moved.npy")
    src = pcam.read_point_cloud(SOURCE)
    assert moved.shape == src.shape and np.allclose(moved, src @ T[:3, :3].T + T[:3, 3], atol=1e-12)
    table = np.loadtxt(tmp_path / "m.tsv", skiprows=1)
    assert table.shape == (64, 8) and np.isclose(table[:, 7].sum(), 1.0)
    bad = subprocess.run(cmd[:6] + ["--model", str(model_file), "--voxel", "-1"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 1 and "voxel" in bad.stderr


def test_results_equal_the_rust_command(model_file, tmp_path):
    exe = cli_binary()
    if not exe.is_file():
        absent("pcam-bin", f"the Rust command {exe} is not built (cargo build --release -p pcam-cli)")
    out = tmp_path / "T.json"
    cmd = [str(exe), "register", str(SOURCE), str(TARGET), "-o", str(out), "--model", str(model_file),
           "--num-points", str(NUM_POINTS), "--seed", "0"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    cli = json.loads(out.read_text())
    py = pcam.register(SOURCE, TARGET, num_points=NUM_POINTS, seed=0, model=model_file).to_dict()
    core = Path(__file__).resolve().parents[2] / "pcam-core" / "src"
    newest = max(p.stat().st_mtime for p in core.rglob("*.rs"))
    hint = ""
    if exe.stat().st_mtime < newest:
        hint = f" ({exe} is older than crates/pcam-core/src: rebuild it with cargo build --release -p pcam-cli)"
    try:
        assert_records_close(cli, py, tol=1e-9)
    except AssertionError as e:
        raise AssertionError(f"the Rust command and the Python package disagree{hint}: {e}") from None
    # Same field names, at the top level and one level down (name / gt are CLI-only optionals).
    assert [k for k in cli if k not in ("name", "gt")] == list(py)
    for k, v in py.items():
        if isinstance(v, dict) and k != "timings_s":
            assert list(cli[k]) == list(v), k
    assert cli["source"] == py["source"] and cli["target"] == py["target"]


def test_presets_are_the_core_table(model_file, tmp_path):
    """python -m pcam --config reads the core's preset table (the one `pcam --config` reads)."""
    from pcam.cli import PRESETS
    assert PRESETS["3dmatch-sparse-safeguard"] == {
        "map": "sparse", "threshold": 0.5, "voxel": 0.05, "num_points": 4096, "center": True,
        "refine": "opt", "safeguard": 930.0}
    assert PRESETS["kitti-soft-icp"] == {"map": "soft", "voxel": 0.3, "num_points": 2048,
                                         "refine": "icp", "icp_distance": 0.6}
    assert PRESETS["modelnet-soft"] == {"map": "soft", "num_points": 0}
    assert len(PRESETS) == 14
    exe = cli_binary()
    if exe.is_file():
        help_text = subprocess.run([str(exe), "register", "--help"], capture_output=True, text=True).stdout
        # The "- name: ..." lines of --config's section (--format lists its values the same way).
        config = help_text[help_text.index("--config"):]
        config = config[: config.index("\n      --", 1)] if "\n      --" in config[1:] else config
        listed = [line.strip()[2:].split(":")[0] for line in config.splitlines()
                  if line.strip().startswith("- ") and ":" in line]
        assert listed == list(PRESETS)
    out = tmp_path / "T.json"
    cmd = [sys.executable, "-m", "pcam", "register", str(SOURCE), str(TARGET), "-o", str(out), "-q",
           "--model", str(model_file), "--config", "modelnet-sparse", "--num-points", "64"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    record = json.loads(out.read_text())
    assert record["map"] == "sparse" and record["options"]["num_points"] == 64
    assert record["options"]["config"] == "modelnet-sparse"


def test_defaults_run_the_real_scan_pipeline_of_the_bundled_model():
    """No option at all: the bundled model's input convention, the rotation search, ICP; the
    demo pair lands on its scanner ground truth and is called reliable; the record says why."""
    from conftest import GT, SOURCE, TARGET

    src = pcam.read_point_cloud(SOURCE)
    # turned 120° about z: far beyond the model's trained ±45°
    c, s_ = np.cos(np.radians(120)), np.sin(np.radians(120))
    turn = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
    reg = pcam.register(src @ turn.T, TARGET)
    gt = np.loadtxt(GT).reshape(4, 4)
    gt_turned = gt.copy()
    gt_turned[:3, :3] = gt[:3, :3] @ turn.T
    est = reg.target_from_source
    cos = (np.trace(est[:3, :3].T @ gt_turned[:3, :3]) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 2.0
    assert np.linalg.norm(est[:3, 3] - gt_turned[:3, 3]) < 0.005
    assert reg.reliable is True and reg.reliability_reasons == [] and reg.reliability_codes == []
    d = reg.to_dict()
    assert d["reliability_codes"] == []
    search = d["search"]
    assert search["mode"] == "data" and search["hypothesis_labels"] == ["fpfh descriptors"]
    # the descriptors' hypothesis alone: the 24 run only with data-then-full
    assert search["hypotheses"] == 1 and search["stopped_early"] is False
    origins = {a["name"]: a["origin"] for a in d["applied"]}
    assert origins["units"] == "model" and origins["rotation_search"] == "model"
    # the free space is assessed only with the sensors declared at the clouds' origins
    assert reg.free_space_violation is None and d["free_space_violation"] is None
    declared = pcam.register(SOURCE, TARGET, sensors_at_origin=True)
    assert 0.0 <= declared.free_space_violation <= 1.0
    assert declared.to_dict()["free_space_violation"] == declared.free_space_violation
    # no closer fit of the demo pair crosses the free space: none passed over (the record's key)
    assert search["passed_over"] is None
    assert declared.to_dict()["search"]["passed_over"] is None
    # the reverse check runs only when asked for, and agrees on the demo pair
    assert search["reverse_check"] is None
    checked = pcam.register(SOURCE, TARGET, reverse_check=True)
    check = checked.to_dict()["search"]["reverse_check"]
    assert check["consistent"] is True and check["rotation_difference_deg"] < 0.5
    assert checked.reliable is True and "reverse check" in checked.timings
    # the exact path, one set of keywords away
    exact = pcam.register(SOURCE, TARGET, units="metric", rotation_search="none", refine="none",
                          num_points=64)
    assert exact.reliable is None and exact.to_dict()["search"] is None
    with pytest.raises(pcam.InvalidOptionError, match="rotation_search"):
        pcam.register(SOURCE, TARGET, rotation_search="sideways")


def test_kitti_files_have_their_free_space_judged_unless_told_otherwise(tmp_path, source, target):
    # KITTI .bin scans are in their sensor's frame by the format's definition
    paths = []
    for name, cloud in (("source", source), ("target", target)):
        rows = np.zeros((len(cloud), 4), dtype="<f4")
        rows[:, :3] = cloud
        path = tmp_path / f"{name}.bin"
        rows.tofile(path)
        paths.append(str(path))
    reg = pcam.register(*paths)
    origins = {a["name"]: a["origin"] for a in reg.to_dict()["applied"]}
    assert origins["sensors_at_origin"] == "input-format"
    assert 0.0 <= reg.free_space_violation <= 1.0
    off = pcam.register(*paths, sensors_at_origin=False)
    assert off.free_space_violation is None
    assert {a["name"]: a["origin"] for a in off.to_dict()["applied"]}["sensors_at_origin"] == "explicit"
    # the same points in memory say nothing of their format
    assert pcam.register(source, target).free_space_violation is None


def test_model_load_by_released_name_reads_the_cache(tmp_path, monkeypatch, source, target):
    monkeypatch.setenv("PCAM_HOME", str(tmp_path))
    with pytest.raises(pcam.ModelNotFoundError) as e:
        pcam.Model.load("3dmatch-soft")
    assert e.value.name == "3dmatch-soft" and e.value.reason == "not fetched"
    assert "pcam models fetch 3dmatch-soft" in str(e.value)
    assert isinstance(e.value, LookupError)
    with pytest.raises(pcam.ModelNotFoundError) as e:
        pcam.Model.load("3dmatch")
    assert e.value.reason == "unknown" and "kitti-sparse" in str(e.value)
    # A file in the cache's place (as `pcam models fetch` leaves it) loads by name.
    (tmp_path / "models").mkdir()
    data = pcam._pcam._synthetic_model_bytes(5)
    (tmp_path / "models" / "kitti-sparse.safetensors").write_bytes(data)
    by_name = pcam.Model.load("kitti-sparse")
    by_bytes = pcam.Model.from_bytes(data)
    kw = dict(num_points=256, voxel=None, refine="none")
    a = pcam.register(source, target, model=by_name, **kw)
    b = pcam.register(source, target, model=by_bytes, **kw)
    assert (a.target_from_source == b.target_from_source).all()
    # A path that does not exist is still a file error, not a name lookup.
    with pytest.raises(pcam.FileReadError):
        pcam.Model.load(str(tmp_path / "missing.safetensors"))


def test_an_unrelated_pair_is_flagged_with_a_code_for_each_reason():
    # a helix: nothing of the bunny in it
    a = np.arange(6000) * 0.01
    helix = np.stack([0.05 * np.cos(a), 0.05 * np.sin(a), 0.002 * a], axis=1)
    reg = pcam.register(SOURCE, helix)
    assert reg.reliable is False
    codes = reg.reliability_codes
    assert len(codes) == len(reg.reliability_reasons) > 0
    known = {"low_fitness", "low_fitness_not_tight", "loose_fit", "ambiguous", "free_space_crossed",
             "chosen_over_closer_fit", "reverse_disagrees", "fine_refused"}
    assert set(codes) <= known, codes
    assert reg.to_dict()["reliability_codes"] == codes
