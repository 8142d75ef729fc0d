"""Bad input through the Python bindings: every row of docs/robustness.md's table raises its
typed exception with a clear message (never a crash); clouds near 1e7 register like the same
clouds at the origin; the transform is bitwise the same in two separate processes.

`pytest -s` prints the rows (input, exception type, message)."""

import os
import struct
import subprocess
import sys

import numpy as np
import pytest

import pcam
from conftest import NUM_POINTS, SEED, SOURCE, TARGET

XYZ = "property float x\nproperty float y\nproperty float z\n"


def binary_ply(count, body, ty="float"):
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {count}\n"
        f"property {ty} x\nproperty {ty} y\nproperty {ty} z\nend_header\n"
    )
    return header.encode() + body


def blob(n):
    i = np.arange(n, dtype=np.float64)
    return np.stack([np.cos(0.37 * i) * (1 + 0.05 * (i % 7)), np.sin(0.37 * i) * 0.8, (i % 17) * 0.05], axis=1)


def write_xyz(path, points):
    path.write_text("".join(f"{p[0]!r} {p[1]!r} {p[2]!r}\n" for p in points))
    return path


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    floats = np.sin(np.arange(300, dtype=np.float32) * 0.713).astype("<f4").tobytes()
    (d / "folder.ply").mkdir()
    (d / "empty.ply").write_bytes(b"")
    (d / "truncated.ply").write_bytes(binary_ply(100, floats[:1000]))
    (d / "count_lies.ply").write_bytes(binary_ply(80, floats[:1200]))
    (d / "type_lies.ply").write_bytes(binary_ply(100, floats[:1200], ty="double"))
    (d / "ascii_count_lies.ply").write_text(
        f"ply\nformat ascii 1.0\nelement vertex 50\n{XYZ}end_header\n0 0 0\n1 0 0\n0 1 0\n"
    )
    lorem = "Lorem ipsum dolor sit amet,\nconsectetur adipiscing elit,\nsed do eiusmod tempor\n"
    for ext in ("ply", "xyz", "pcd"):
        (d / f"garbage.{ext}").write_text(lorem)
    (d / "nan.xyz").write_text("0 0 0\n1 0 0\nnan 1 0\n0 0 1\n")
    inf = bytearray(floats[:1200])
    inf[40:44] = struct.pack("<f", float("inf"))
    (d / "inf.ply").write_bytes(binary_ply(100, bytes(inf)))
    (d / "ten_million.ply").write_bytes(binary_ply(10_000_000, floats[:12]))
    return d


# (label, file name, exception type, message fragment) for pcam.read_point_cloud.
READ_ROWS = [
    ("missing file", "missing.ply", pcam.FileReadError, "missing.ply"),
    ("directory", "folder.ply", pcam.FileReadError, "is a directory"),
    ("empty file", "empty.ply", pcam.MalformedFileError, "does not start with the 'ply' magic"),
    ("truncated binary PLY", "truncated.ply", pcam.MalformedFileError, "truncated data"),
    ("PLY header: count too small", "count_lies.ply", pcam.MalformedFileError, "the vertex count or the property types are wrong"),
    ("PLY header: double declared, float stored", "type_lies.ply", pcam.MalformedFileError, "truncated data"),
    ("ASCII PLY header: count too large", "ascii_count_lies.ply", pcam.MalformedFileError, "expected 50, got 3"),
    ("ASCII garbage .ply", "garbage.ply", pcam.MalformedFileError, "'ply' magic"),
    ("ASCII garbage .xyz", "garbage.xyz", pcam.MalformedFileError, "cannot parse 'consectetur'"),
    ("ASCII garbage .pcd", "garbage.pcd", pcam.MalformedFileError, "unknown entry"),
    ("NaN coordinate (.xyz)", "nan.xyz", pcam.MalformedFileError, "non-finite coordinate"),
    ("infinite coordinate (binary .ply)", "inf.ply", pcam.MalformedFileError, "non-finite coordinate"),
    ("header declares 10^7 points, file holds 1", "ten_million.ply", pcam.MalformedFileError, "declares 10000000 vertices"),
]


@pytest.mark.parametrize("label,name,exc,fragment", READ_ROWS, ids=[r[0] for r in READ_ROWS])
def test_bad_files_raise_typed_errors(bad_files, label, name, exc, fragment):
    with pytest.raises(exc) as e:
        pcam.read_point_cloud(bad_files / name)
    message = str(e.value)
    print(f"| {label} | read_point_cloud | {type(e.value).__name__} | {message} |")
    assert fragment in message
    assert "\n" not in message
    assert isinstance(e.value, pcam.PcamError)
    # The same file given to register() by path raises the same error.
    with pytest.raises(exc):
        pcam.register(bad_files / name, TARGET, num_points=NUM_POINTS, model=pcam.Model.from_bytes(pcam._pcam._synthetic_model_bytes(SEED)))


def test_bad_clouds_raise_typed_errors(model, source, target):
    rows = [
        ("all points identical", np.tile([0.5, 0.25, -1.0], (500, 1)), pcam.DegenerateGeometryError, "identical"),
        ("fewer than 32 points", blob(31), pcam.TooFewPointsError, "fewer than the 32 neighbours"),
        ("collinear points", np.outer(np.arange(500) * 1e-3, [1.0, 2.0, 0.0]), pcam.DegenerateGeometryError, "collinear"),
        ("NaN coordinate", np.vstack([blob(100), [[np.nan, 0, 0]]]), pcam.NonFiniteCoordinateError, "non-finite"),
        ("infinite coordinate", np.vstack([[[0, np.inf, 0]], blob(100)]), pcam.NonFiniteCoordinateError, "point 0"),
        ("coordinates near 1e300", blob(300) * 1e300, pcam.DegenerateGeometryError, "float32 network"),
        ("extent near 1e-50", blob(300) * 1e-50, pcam.DegenerateGeometryError, "identical at float32 precision"),
        ("empty cloud", np.zeros((0, 3)), pcam.EmptyCloudError, "empty"),
    ]
    for label, cloud, exc, fragment in rows:
        with pytest.raises(exc) as e:
            pcam.register(cloud, target, num_points=256, model=model)
        print(f"| {label} | register | {type(e.value).__name__} | {e.value} |")
        assert fragment in str(e.value), label
    # Identical points in both clouds under the bundled model's scale-free convention, which
    # derives the ICP distance from the clouds' extent (0 here): the clouds are reported, not the
    # derived option.
    same = np.tile([0.5, 0.25, -1.0], (500, 1))
    with pytest.raises(pcam.DegenerateGeometryError) as e:
        pcam.register(same, same)
    assert "identical" in str(e.value)
    with pytest.raises(pcam.TooManyPointsError) as e:
        pcam.register(source, target, num_points=256, model=model, max_points=40_000)
    print(f"| bunny (40 256 points), max_points=40000 | register | {type(e.value).__name__} | {e.value} |")
    assert (e.value.num_points, e.value.limit) == (40256, 40000)


def test_the_memory_guard_reads_only_the_header_of_a_path(tmp_path, model, target):
    # A header declaring 10^7 vertices over a 24-byte body: refused as too large from the header
    # (a reader that parsed first would report the truncation instead).
    huge = tmp_path / "huge.ply"
    huge.write_bytes(binary_ply(10_000_000, struct.pack("<6f", 0, 0, 0, 1, 1, 1)))
    with pytest.raises(pcam.TooManyPointsError) as e:
        pcam.register(str(huge), target, num_points=256, model=model, max_points=1_000_000)
    assert (e.value.num_points, e.value.limit) == (10_000_000, 1_000_000)
    print(f"| header declaring 10^7 vertices, max_points=10^6 | register(path) | {type(e.value).__name__} | {e.value} |")


def test_bad_weight_files_raise_typed_errors(tmp_path, model_bytes):
    header = b'{"encoder.weight":{"dtype":"F32","shape":[4,4],"data_offsets":[0,64]}}'
    other = struct.pack("<Q", len(header)) + header + bytes(64)
    rows = [
        ("weights of another network", other, pcam.InvalidWeightsError, "741 missing tensor(s)"),
        ("truncated weight file", model_bytes[: len(model_bytes) // 2], pcam.SafetensorsError, "cannot parse safetensors"),
        ("weight file of 7 bytes", model_bytes[:7], pcam.SafetensorsError, "cannot parse safetensors"),
    ]
    for label, data, exc, fragment in rows:
        path = tmp_path / "w.safetensors"
        path.write_bytes(data)
        with pytest.raises(exc) as e:
            pcam.Model.load(path)
        print(f"| {label} | Model.load | {type(e.value).__name__} | {str(e.value)[:160]} |")
        assert fragment in str(e.value)
        with pytest.raises(exc):
            pcam.Model.from_bytes(data, "w")


def test_clouds_in_two_units_raise_or_warn(model, target):
    # The bundled model's one voxel for both clouds leaves the one in metres a few points.
    metres, millimetres = blob(2000), blob(2000) * 1000.0
    with pytest.raises(pcam.TooFewPointsError) as e:
        pcam.register(metres, millimetres)
    print(f"| a cloud in metres against one in millimetres | register | {type(e.value).__name__} | {e.value} |")
    assert (e.value.which, e.value.before_voxel) == ("source", 2000)
    assert e.value.num_points < 32 and "same units" in str(e.value)
    # The exact path (no voxel) gives a pose, and a warning that says why it means nothing.
    with pytest.warns(UserWarning, match="the target cloud is 1000x the size of the source"):
        pcam.register(metres, millimetres, num_points=256, model=model)


def test_a_planar_scan_registers_with_the_warning(model, source):
    plane = source.copy()
    plane[:, 2] = 0.25
    r = pcam.register(plane, plane, num_points=NUM_POINTS, model=model)
    assert r.planar_warning
    assert np.isfinite(r.target_from_source).all()


def test_clouds_near_1e7_register_like_the_clouds_at_the_origin(model, source, target):
    shift = np.array([8_388_608.0, -8_388_608.0, 8_388_608.0])
    near = pcam.register(source, target, num_points=NUM_POINTS, model=model).target_from_source
    far = pcam.register(source + shift, target + shift, num_points=NUM_POINTS, model=model).target_from_source
    rot = far[:3, :3]
    assert np.abs(rot - near[:3, :3]).max() < 1e-6
    assert np.abs(far[:3, 3] + rot @ shift - shift - near[:3, 3]).max() < 1e-5


def test_the_transform_is_bitwise_identical_in_two_processes():
    script = (
        "import pcam, sys\n"
        f"m = pcam.Model.from_bytes(pcam._pcam._synthetic_model_bytes({SEED}))\n"
        f"r = pcam.register({str(SOURCE)!r}, {str(TARGET)!r}, num_points={NUM_POINTS}, seed=3, model=m)\n"
        "sys.stdout.write(r.target_from_source.tobytes().hex())\n"
    )
    runs = [
        subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True, env=env).stdout
        for env in ({**os.environ, "RAYON_NUM_THREADS": n} for n in ("1", "2", "2"))
    ]
    assert len(runs[0]) == 16 * 8 * 2
    assert runs[0] == runs[1] == runs[2]


def test_register_many_finishes_every_good_pair(model, source, target):
    bad = np.vstack([blob(100), [[np.nan, 0, 0]]])
    pairs = [(source, target), (bad, target), (target, source), (blob(10), target)]
    out = pcam.register_many(pairs, num_points=256, model=model, return_exceptions=True)
    assert isinstance(out[0], pcam.Registration) and isinstance(out[2], pcam.Registration)
    assert isinstance(out[1], pcam.NonFiniteCoordinateError)
    assert isinstance(out[3], pcam.TooFewPointsError)
