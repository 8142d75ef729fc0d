"""`pcam models fetch` against a stand-in for the authors' release, served over HTTP.

A local HTTP server on 127.0.0.1 serves ``trained_models.zip`` in the released folder structure,
its checkpoints written by torch in the released dict layout (``{epoch, net, optimizer, scheduler,
best_recall, best_rre}``) with synthetic weights: one in torch's zip format, one in the legacy
format, one in float16 and one whose storages say ``cuda:0``
(:mod:`pcam_train.release_fixture`). ``pcam models fetch`` downloads, converts and caches them;
the cached tensors must equal torch's exactly, the recorded convention must be the released one,
and ``pcam register`` with a fetched model must give the pose, bit for bit, that it gives with the
same weights exported by ``pcam_train.convert.save_weights`` (what ``pcam_train.export`` writes).

The pcam binary: env ``PCAM_BIN`` (the test fails if it is set and missing), else
``target/release/pcam`` (the test skips if that is missing or predates ``pcam models``).
"""

import hashlib
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
import torch
from safetensors import safe_open

from conftest import absent
from pcam_train import convert, release_fixture as rf

TRAINING = Path(__file__).resolve().parents[1]
REPO = TRAINING.parent
DEMO = REPO / "data" / "demo"
SOURCE, TARGET = DEMO / "bun000.ply", DEMO / "bun045.ply"
RELEASED_NAMES = [
    "3dmatch-soft", "3dmatch-sparse", "kitti-soft", "kitti-sparse", "modelnet-soft",
    "modelnet-sparse", "modelnet-unseen-soft", "modelnet-unseen-sparse", "modelnet-noise-soft",
    "modelnet-noise-sparse",
]
MODELS = rf.DEFAULT_MODELS

# The same options for both runs of a pair. The demo bunny is ~15 cm across: the 3DMatch (5 cm)
# and KITTI (30 cm) voxels would leave too few points, so a 4 mm voxel and 1024 points; one
# network pass (no rotation search). The rest of each released convention (threshold, refinement,
# safeguard, centring) applies as the model records it.
REGISTER_FLAGS = ["--threads", "2", "--voxel", "0.004", "--num-points", "1024",
                  "--rotation-search", "none", "--seed", "0"]
# The soft 3DMatch threshold (0.6) leaves the synthetic weights' matches collinear on the bunny.
EXTRA_FLAGS = {"3dmatch-soft": ["--threshold", "none"]}
# Parts of the register record that name the model file or time the run.
RECORD_VOLATILE = ("model", "timings_s")

torch.set_num_threads(1)


def sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# --------------------------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def pcam_bin():
    env = os.environ.get("PCAM_BIN")
    if env:
        if not os.path.isfile(env):
            pytest.fail(f"PCAM_BIN={env} does not exist")
        return env
    default = REPO / "target" / "release" / "pcam"
    if not default.is_file():
        absent("pcam-bin", f"no pcam binary at {default} (cargo build --release, or set PCAM_BIN)")
    probe = subprocess.run([str(default), "models", "--help"], capture_output=True, text=True)
    if probe.returncode != 0:
        absent("pcam-bin", f"{default} predates `pcam models` (rebuild it, or set PCAM_BIN)")
    return str(default)


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    """The archive, built once, and the checkpoints in it (under ``work``)."""
    root = tmp_path_factory.mktemp("release")
    www = root / "www"
    archive = www / "trained_models.zip"
    try:
        paths = rf.build_archive(str(root / "work"), str(archive), MODELS)
        yield {"archive": archive, "www": www, "checkpoints": paths}
    finally:
        shutil.rmtree(root, ignore_errors=True)   # ~400 MB


@pytest.fixture(scope="module")
def server(release):
    with rf.serve_directory(str(release["www"])) as base:
        yield base + "/trained_models.zip"


def pcam_env(home) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("PCAM_MODEL", "PCAM_RELEASE_URL", "PCAM_HOME")}
    env["PCAM_HOME"] = str(home)
    return env


def run(cmd, home, **env_extra):
    env = pcam_env(home)
    env.update(env_extra)
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=env,
                          timeout=300)


@pytest.fixture(scope="module")
def fetched(pcam_bin, server, tmp_path_factory):
    """PCAM_HOME after `pcam models fetch` of every model of the archive."""
    home = tmp_path_factory.mktemp("pcam_home")
    try:
        proc = run([pcam_bin, "models", "fetch", *rf.names(MODELS), "--url", server], home)
        assert proc.returncode == 0, f"fetch failed (rc {proc.returncode}):\n{proc.stderr}"
        yield home
    finally:
        shutil.rmtree(home, ignore_errors=True)   # the downloaded archive, ~190 MB


def pose(record: dict):
    m = record["target_from_source"]
    assert len(m) == 4 and all(len(row) == 4 for row in m)
    assert m[3] == [0.0, 0.0, 0.0, 1.0]
    return m


def register(pcam_bin, home, model, out, extra=()):
    proc = run([pcam_bin, "register", SOURCE, TARGET, "--model", model, "-o", out, "-q",
                *REGISTER_FLAGS, *extra], home)
    assert proc.returncode == 0, f"register --model {model} failed:\n{proc.stderr}"
    with open(out) as f:
        return json.load(f)


def check_converted(path, model: rf.ReleasedModel, with_convention: bool = True) -> dict:
    """The tensors equal the checkpoint's exactly (float32; float16 ones widened); the map and the
    released convention are recorded. Returns the metadata."""
    net = rf.net_state_dict(model)
    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
        assert sorted(f.keys()) == sorted(net)
        for k, v in net.items():
            t = f.get_tensor(k)
            assert t.dtype == torch.float32, k
            assert t.shape == v.shape, k
            assert torch.equal(t, v.to(torch.float32)), k
    assert meta["pcam_map"] == model.map
    assert meta["pcam_nb_encoders"] == "6"
    if with_convention:
        assert json.loads(meta["pcam_convention"]) == convert.released_convention(model.dataset,
                                                                                  model.map)
    else:
        assert "pcam_convention" not in meta
    return meta


# --------------------------------------------------------------------------------------------
# the archive itself (no pcam needed)
# --------------------------------------------------------------------------------------------

def test_archive_holds_released_checkpoints(release):
    import collections
    import zipfile

    import numpy as np

    with zipfile.ZipFile(release["archive"]) as zf:
        assert sorted(zf.namelist()) == sorted(m.entry for m in MODELS)
        assert all(e.startswith("trained_models/") and e.endswith("/check_point_last.pth")
                   for e in zf.namelist())
    for m in MODELS:
        path = release["checkpoints"][m.name]
        assert zipfile.is_zipfile(path) == (m.fmt != "legacy"), m.fmt
        if m.fmt == "cuda" and not torch.cuda.is_available():
            with pytest.raises(RuntimeError, match="CUDA"):
                torch.load(path, weights_only=False)
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        assert list(ckpt) == ["epoch", "net", "optimizer", "scheduler", "best_recall", "best_rre"]
        assert type(ckpt["best_recall"]) is np.float64 and type(ckpt["best_rre"]) is float
        assert type(ckpt["scheduler"]["milestones"]) is collections.Counter
        state = ckpt["optimizer"]["state"]
        assert len(state) > 600 and {"step", "exp_avg", "exp_avg_sq"} <= set(state[0])
        net = rf.net_state_dict(m)
        assert list(ckpt["net"]) == list(net) and len(net) == 741
        want = torch.float16 if m.fmt == "f16" else torch.float32
        for k, v in net.items():
            assert ckpt["net"][k].dtype == want and torch.equal(ckpt["net"][k], v), k


# --------------------------------------------------------------------------------------------
# fetch, convert, register
# --------------------------------------------------------------------------------------------

def test_fetch_stores_the_converted_models(fetched, release):
    stored = sorted(p.name for p in (fetched / "models").iterdir())
    assert stored == sorted(f"{m.name}.safetensors" for m in MODELS)
    archive_sha = sha256(release["archive"])
    for m in MODELS:
        meta = check_converted(fetched / "models" / f"{m.name}.safetensors", m)
        assert meta["pcam_name"] == m.name
        assert meta.get("pcam_source_sha256") == sha256(release["checkpoints"][m.name])
        assert meta.get("pcam_archive_sha256") == archive_sha


def test_models_list_shows_what_was_fetched(pcam_bin, fetched):
    proc = run([pcam_bin, "models", "list"], fetched)
    assert proc.returncode == 0, proc.stderr
    rows = {}
    for line in proc.stdout.splitlines():
        words = line.split()
        if words and words[0] in RELEASED_NAMES:
            rows[words[0]] = words[1] if len(words) > 1 else ""
    assert sorted(rows) == sorted(RELEASED_NAMES), proc.stdout
    have = set(rf.names(MODELS))
    present = {n for n, status in rows.items() if status not in ("-", "")}
    assert present == have, proc.stdout


@pytest.mark.parametrize("name", rf.names(MODELS))
def test_pose_equals_the_exported_weights(pcam_bin, fetched, tmp_path, name):
    m = rf.model_by_name(name)
    exported = tmp_path / f"{name}-export.safetensors"
    convert.save_weights(rf.net_state_dict(m), str(exported), map_kind=m.map,
                         provenance="test_released_fetch", name=name,
                         input_convention=convert.released_convention(m.dataset, m.map))
    extra = EXTRA_FLAGS.get(name, [])
    ours = register(pcam_bin, fetched, exported, tmp_path / "exported.json", extra)
    theirs = register(pcam_bin, fetched, name, tmp_path / "fetched.json", extra)
    assert theirs["model"]["origin"] == str(fetched / "models" / f"{name}.safetensors")
    assert pose(theirs) == pose(ours)
    strip = lambda r: {k: v for k, v in r.items() if k not in RECORD_VOLATILE}  # noqa: E731
    assert strip(theirs) == strip(ours)


def test_release_url_from_the_environment(pcam_bin, server, tmp_path):
    m = MODELS[0]
    try:
        proc = run([pcam_bin, "models", "fetch", m.name], tmp_path, PCAM_RELEASE_URL=server)
        assert proc.returncode == 0, proc.stderr
        assert sorted(p.name for p in (tmp_path / "models").iterdir()) == [f"{m.name}.safetensors"]
        check_converted(tmp_path / "models" / f"{m.name}.safetensors", m)
    finally:
        shutil.rmtree(tmp_path / "downloads", ignore_errors=True)   # the archive, ~190 MB


def test_fetch_keeps_what_is_cached(pcam_bin, fetched):
    """A model already in the cache is not fetched again: no download, even from nowhere."""
    path = fetched / "models" / f"{MODELS[0].name}.safetensors"
    before = (path.stat().st_mtime_ns, sha256(path))
    url = f"http://127.0.0.1:{rf.closed_port()}/trained_models.zip"
    proc = run([pcam_bin, "models", "fetch", MODELS[0].name, "--url", url], fetched)
    assert proc.returncode == 0, proc.stderr
    assert (path.stat().st_mtime_ns, sha256(path)) == before


@pytest.mark.parametrize("name", rf.names(MODELS))
def test_convert_the_extracted_checkpoint(pcam_bin, release, tmp_path, name):
    """`pcam models convert` of each checkpoint: --config auto reads the released folder names;
    --config none records no convention."""
    m = rf.model_by_name(name)
    ckpt = release["checkpoints"][name]
    out = tmp_path / "auto.safetensors"
    proc = run([pcam_bin, "models", "convert", ckpt, "-o", out, "-q"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    check_converted(out, m)
    out = tmp_path / "none.safetensors"
    proc = run([pcam_bin, "models", "convert", ckpt, "-o", out, "--config", "none", "-q"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    check_converted(out, m, with_convention=False)


def test_fetch_from_an_unreachable_url_fails_cleanly(pcam_bin, tmp_path):
    url = f"http://127.0.0.1:{rf.closed_port()}/trained_models.zip"
    proc = run([pcam_bin, "models", "fetch", "3dmatch-soft", "--url", url], tmp_path)
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got:\n{proc.stderr}"
    assert lines[0].startswith("error:"), lines[0]
    assert "by hand" in lines[0], lines[0]
    models = tmp_path / "models"
    assert not models.exists() or not any(models.iterdir())
