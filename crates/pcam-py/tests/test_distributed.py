"""Tests of pcam.distributed: ``python -m pcam batch`` in this process and on a Ray cluster.

The Ray tests start one Ray instance on 127.0.0.1 (2 CPUs, no dashboard) for the module and run
``python -m pcam batch ... --ray ADDRESS`` against it in subprocesses, on real bunny range scans
(the demo pair of the repository, plus scans of ../shared/data when it is there) at 1024 points
with synthetic weights. They are skipped only when ray is not importable (and never under
PCAM_RAY_REQUIRED=1, which scripts/test_python.sh sets).
"""

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import pcam
from pcam import distributed
from conftest import DEMO, REPO, absent, cli_binary, present_or_absent

# Before ray is imported anywhere in this process: a loopback-only instance, no usage reports.
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
try:
    import ray
except ImportError:
    # scripts/test_python.sh installs ray and sets PCAM_RAY_REQUIRED=1: there, a missing ray
    # fails the run instead of skipping the Ray tests.
    if os.environ.get("PCAM_RAY_REQUIRED") == "1":
        raise
    ray = None

needs_ray = pytest.mark.skipif(ray is None, reason="[absent: ray] ray is not installed (pip install 'pcam[ray]')")

NUM_POINTS = "1024"
KILLED = "killed-pair"  # the pair whose first attempt kills its Ray worker
SHARED = REPO.parent / "shared" / "data" / "stanford_bunny" / "range_scans"


def scans():
    """(name, source, target) of the real pairs the batches run."""
    rows = [("bun000-bun045", DEMO / "bun000.ply", DEMO / "bun045.ply"),
            ("bun045-bun000", DEMO / "bun045.ply", DEMO / "bun000.ply")]
    if present_or_absent("shared-data", SHARED.is_dir(), f"no {SHARED}: the demo pair only"):
        rows += [("bun045-bun090", SHARED / "bun045.ply", SHARED / "bun090.ply"),
                 ("bun180-top2", SHARED / "bun180.ply", SHARED / "top2.ply")]
    return rows


def write_tsv(path, rows, gt_of_first=True):
    gt = " ".join((DEMO / "bun000_to_bun045_gt.txt").read_text().split())
    lines = ["name\tsource\ttarget\tgt"]
    for k, (name, s, t) in enumerate(rows):
        lines.append(f"{name}\t{s}\t{t}\t{gt if (k == 0 and gt_of_first) else ''}")
    path.write_text("\n".join(lines) + "\n")
    return path


def pcam_py(*args, env=None, timeout=300):
    full_env = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "pcam", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, env=full_env)


def read_json(path):
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def ok(p):
    assert p.returncode == 0, f"rc {p.returncode}\nstdout:\n{p.stdout}\nstderr:\n{p.stderr}"
    return p


def finished_lines(stderr, name):
    return [l for l in stderr.splitlines() if l.startswith("[") and f"] {name}:" in l]


# --------------------------------------------------------------------------------------------
# Without Ray: the pair list parser and the in-process batch
# --------------------------------------------------------------------------------------------


def test_read_pairs_is_the_command_parser(tmp_path):
    (tmp_path / "sub").mkdir()
    gt = " ".join((DEMO / "bun000_to_bun045_gt.txt").read_text().split())
    tsv = tmp_path / "sub" / "pairs.tsv"
    tsv.write_text(f"# comment\nsrc\ttgt\tgt\na.ply\t/abs/b.ply\t{gt}\nx/a.ply\tb.ply\t\n")
    pairs = distributed.read_pairs(tsv)
    assert [p.name for p in pairs] == ["a__b", "a__b-2"]
    assert pairs[0].source == str(tmp_path / "sub" / "a.ply")
    assert pairs[0].target == "/abs/b.ply"
    assert np.allclose(pairs[0].gt, np.loadtxt(DEMO / "bun000_to_bun045_gt.txt"))
    assert pairs[1].source == str(tmp_path / "sub" / "x" / "a.ply") and pairs[1].gt is None
    log = tmp_path / "gt.log"
    log.write_text("0 1 3\n1 0 0 0.5\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    (p,) = distributed.read_pairs(log, fragments="/frags")
    assert (p.name, p.source, p.target) == ("cloud_bin_1__cloud_bin_0", "/frags/cloud_bin_1.ply",
                                            "/frags/cloud_bin_0.ply")
    bad = tmp_path / "bad.tsv"
    bad.write_text("source\ttarget\tgt\nx\ty\t1 2 3\n")
    with pytest.raises(pcam.PcamError, match="16 numbers"):
        distributed.read_pairs(bad)
    with pytest.raises(pcam.PcamError, match="cannot read"):
        distributed.read_pairs(tmp_path / "nope.tsv")


def test_batch_errors_are_one_line(tmp_path, model_file):
    p = pcam_py("batch", tmp_path / "nope.tsv", "--out-dir", tmp_path / "out")
    assert p.returncode == 1 and p.stderr.startswith("error: cannot read"), p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    tsv = write_tsv(tmp_path / "pairs.tsv", scans()[:1])
    p = pcam_py("batch", tsv, "--out-dir", tmp_path / "out", "--model", model_file, "--voxel", "-1")
    assert p.returncode == 1 and p.stderr.startswith("error: ") and "voxel" in p.stderr, p.stderr
    assert not (tmp_path / "out" / "summary.json").exists()


def rust_command():
    """The Rust command for a parity test. A configured one ($PCAM_BIN, as scripts/test.sh sets
    for the training tests, or $PCAM_CLI, see conftest.cli_binary) must exist: the test fails
    otherwise. With neither set, the default build (target/release/pcam, under
    $CARGO_TARGET_DIR if set) is used, and the test is skipped when it was not built."""
    for var in ("PCAM_BIN", "PCAM_CLI"):
        value = os.environ.get(var)
        if value:
            if not Path(value).is_file():
                pytest.fail(f"{var}={value} is set but there is no such file")
            return Path(value)
    default = cli_binary()
    if not default.is_file():
        absent("pcam-bin", f"the Rust command is not built ({default}; cargo build --release, or set PCAM_BIN)")
    return default


def test_in_process_batch_matches_the_rust_batch_and_reruns(tmp_path, model_file):
    binary = rust_command()
    rows = scans()[:2] + [("missing", tmp_path / "does-not-exist.ply", DEMO / "bun045.ply")]
    names = [name for name, _, _ in rows]
    tsv = write_tsv(tmp_path / "pairs.tsv", rows)
    common = ["--model", model_file, "--num-points", NUM_POINTS]
    ok(pcam_py("batch", tsv, "--out-dir", tmp_path / "py", *common))
    ok(subprocess.run([binary, "batch", tsv, "--out-dir", tmp_path / "rs", *common],
                      capture_output=True, text=True, timeout=300))
    py, rs = read_json(tmp_path / "py" / "summary.json"), read_json(tmp_path / "rs" / "summary.json")
    assert py["executor"]["kind"] == "local" and py["complete"]
    # Both batches report every pair of the list, in its order (zip below would stop at the
    # shorter list and hide a dropped or extra pair).
    assert len(py["pairs"]) == len(rs["pairs"]) == len(rows), (len(py["pairs"]), len(rs["pairs"]))
    assert [p["name"] for p in py["pairs"]] == names
    assert [p["name"] for p in rs["pairs"]] == names
    assert py["num_pairs"] == rs["num_pairs"] == len(rows)
    assert [p["status"] for p in py["pairs"]] == ["ok", "ok", "failed"]
    for a, b in zip(py["pairs"], rs["pairs"]):
        assert (a["name"], a["status"], a["json"], a["gt"]) == (b["name"], b["status"], b["json"], b["gt"])
        if a["status"] == "ok":
            ra, rb = read_json(tmp_path / "py" / a["json"]), read_json(tmp_path / "rs" / b["json"])
            assert ra["target_from_source"] == rb["target_from_source"]
            assert set(ra) == set(rb) and ra["options"] == rb["options"]
        else:
            assert "does-not-exist.ply" in a["error"] and "does-not-exist.ply" in b["error"]
    # The Rust batch keeps the Python results on a rerun (same validity rule), and back.
    p = subprocess.run([binary, "batch", tsv, "--out-dir", tmp_path / "py", *common],
                       capture_output=True, text=True, timeout=300)
    assert read_json(tmp_path / "py" / "summary.json")["num_skipped"] == 2, p.stderr
    ok(pcam_py("batch", tsv, "--out-dir", tmp_path / "rs", *common))
    assert read_json(tmp_path / "rs" / "summary.json")["num_skipped"] == 2
    ok(pcam_py("batch", tsv, "--out-dir", tmp_path / "rs", "--force", *common))
    assert read_json(tmp_path / "rs" / "summary.json")["num_skipped"] == 0


def test_the_driver_rejects_results_it_cannot_trust(tmp_path, model_file, monkeypatch):
    """A node that wrote its result elsewhere, or ran another model: failed, after a retry."""
    tsv = write_tsv(tmp_path / "pairs.tsv", scans()[:2])
    sha = pcam.Model.load(model_file).sha256
    calls = []

    def fake_chunk(pairs, options, config, model_path, threads, out_dir):
        calls.append([p.name for p in pairs])
        unshared, other_model = pairs[0].name == scans()[0][0], pairs[0].name == scans()[1][0]
        return [{"name": p.name, "status": "ok", "error": None, "json": p.name + ".json",
                 "time_s": 0.1, "node": "elsewhere", "model_sha256": "0" * 64 if other_model else sha}
                for p in pairs if unshared or other_model]

    monkeypatch.setattr(distributed, "register_chunk", fake_chunk)
    lines = []
    summary = distributed.run_batch(tsv, tmp_path / "out", model=str(model_file),
                                    options={"num_points": 64}, progress=lines.append)
    assert calls == [[scans()[0][0]], [scans()[1][0]], [scans()[0][0]], [scans()[1][0]]]
    unshared, other = summary["pairs"]
    assert unshared["status"] == "failed" and unshared["attempts"] == 2
    assert "must be on storage that every node shares" in unshared["error"]
    assert other["status"] == "failed" and "0" * 64 in other["error"]
    assert summary["complete"] and summary["num_failed"] == 2
    assert sum("retrying" in l for l in lines) == 2, lines


# --------------------------------------------------------------------------------------------
# On Ray
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cluster():
    """A Ray instance on 127.0.0.1 for the module: its address."""
    if ray is None:
        absent("ray", "ray is not installed")
    os.environ[distributed.KILL_HOOK_ENV] = KILLED  # inherited by the workers
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=80 * 1024 * 1024,
             logging_level=logging.WARNING)
    try:
        address = ray.get_runtime_context().gcs_address
        assert address.startswith("127.0.0.1:"), address
        yield address
    finally:
        ray.shutdown()
        os.environ.pop(distributed.KILL_HOOK_ENV, None)


@pytest.fixture(scope="module")
def batches(cluster, tmp_path_factory, model_file):
    """The same pair list through Ray and through the single-machine batch."""
    root = tmp_path_factory.mktemp("batches")
    rows = scans() + [("missing", root / "does-not-exist.ply", DEMO / "bun045.ply")]
    tsv = write_tsv(root / "pairs.tsv", rows)
    common = ["--model", model_file, "--num-points", NUM_POINTS]
    ray_run = ok(pcam_py("batch", tsv, "--out-dir", root / "ray", "--ray", cluster, *common))
    binary = cli_binary()
    if binary.is_file():
        reference = subprocess.run([binary, "batch", tsv, "--out-dir", root / "single", *common],
                                   capture_output=True, text=True, timeout=300)
        kind = "rust"
    else:  # the Python batch without Ray
        reference = pcam_py("batch", tsv, "--out-dir", root / "single", *common)
        kind = "python"
    ok(reference)
    return {"rows": rows, "tsv": tsv, "ray": root / "ray", "single": root / "single",
            "ray_run": ray_run, "kind": kind, "binary": binary}


@needs_ray
def test_ray_batch_equals_the_single_machine_batch(batches):
    ray_dir, single_dir = batches["ray"], batches["single"]
    ray_summary = read_json(ray_dir / "summary.json")
    single_summary = read_json(single_dir / "summary.json")
    n = len(batches["rows"])
    assert ray_summary["complete"] and ray_summary["num_pairs"] == n
    assert ray_summary["num_ok"] == n - 1 and ray_summary["num_failed"] == 1
    assert ray_summary["executor"]["kind"] == "ray"
    assert ray_summary["executor"]["num_cpus"] == 2 and ray_summary["jobs"] == 2
    assert ray_summary["settings"] == single_summary["settings"]
    assert ray_summary["model"]["sha256"] == single_summary["model"]["sha256"]
    for key in ("num_pairs", "num_ok", "num_failed", "num_pending", "num_skipped", "complete"):
        assert ray_summary[key] == single_summary[key], key
    assert sorted(os.listdir(ray_dir)) == sorted(os.listdir(single_dir))
    for a, b in zip(ray_summary["pairs"], single_summary["pairs"]):
        for key in ("name", "source", "target", "status", "skipped", "json", "gt", "reliable",
                    "reliability_codes"):
            assert a[key] == b[key], (key, a, b)
        if a["status"] != "ok":
            continue
        ra, rb = read_json(ray_dir / a["json"]), read_json(single_dir / b["json"])
        assert set(ra) == set(rb)
        for key in ("target_from_source", "network_target_from_source"):
            assert np.array_equal(np.array(ra[key]), np.array(rb[key])), (a["name"], key)
        assert ra["fitness"] == rb["fitness"]
        assert ra["confidence"] == rb["confidence"]
        assert ra["points"] == rb["points"]
        assert ra["name"] == a["name"] and ra.get("gt") == a["gt"]
        assert ra["options"]["threads"] == 1  # one CPU per Ray task by default
    # The failed pair: retried once, then reported with its error, and no JSON.
    failed = ray_summary["pairs"][-1]
    assert failed["name"] == "missing" and failed["status"] == "failed"
    assert failed["attempts"] == 2 and "does-not-exist.ply" in failed["error"]
    stderr = batches["ray_run"].stderr
    assert "pair missing failed (attempt 1 of 2), retrying" in stderr, stderr
    assert len(finished_lines(stderr, "missing")) == 1
    for name, _, _ in batches["rows"]:
        assert len(finished_lines(stderr, name)) == 1, (name, stderr)


@needs_ray
def test_pcam_eval_gives_the_same_figures(batches, tmp_path):
    binary = batches["binary"]
    if batches["kind"] != "rust":
        absent("pcam-bin", f"the Rust command is not built ({binary})")
    reports = []
    for d in ("ray", "single"):
        p = subprocess.run([binary, "eval", batches[d], "--rot", "45", "--trans", "0.05"],
                           capture_output=True, text=True, timeout=120)
        ok(p)
        reports.append(read_json(batches[d] / "eval.json"))
    a, b = reports
    for key in ("num_pairs", "num_success", "num_failed", "num_estimated", "recall", "re_all",
                "te_all", "re", "te"):
        assert a[key] == b[key], key
    assert a["num_pairs"] == 2  # the pair with GT, and the failed pair


@needs_ray
def test_a_killed_worker_and_the_batch_still_completes_once(cluster, batches, tmp_path, model_file):
    rows = [(KILLED if k == 0 else name, s, t) for k, (name, s, t) in enumerate(scans()[:3])]
    tsv = write_tsv(tmp_path / "pairs.tsv", rows)
    out = tmp_path / "out"
    p = ok(pcam_py("batch", tsv, "--out-dir", out, "--ray", cluster, "--model", model_file,
                   "--num-points", NUM_POINTS))
    marker = out / f".{KILLED}.killed"
    assert marker.is_file(), "the first attempt did not kill its worker"
    killed_pid = int(marker.read_text())
    summary = read_json(out / "summary.json")
    assert summary["complete"] and summary["num_ok"] == len(rows) and summary["num_failed"] == 0
    names = [e["name"] for e in summary["pairs"]]
    assert names == [r[0] for r in rows]
    for e in summary["pairs"]:
        assert e["status"] == "ok" and e["attempts"] == 1, e
        assert len(finished_lines(p.stderr, e["name"])) == 1, p.stderr
    # The retry ran in another process, and its result is the one the uninterrupted batch had.
    redone = read_json(out / f"{KILLED}.json")
    first = read_json(batches["ray"] / f"{scans()[0][0]}.json")
    assert redone["name"] == KILLED
    assert np.array_equal(redone["target_from_source"], first["target_from_source"])
    # No temporary file of the killed attempt is left; one JSON per pair.
    assert sorted(f for f in os.listdir(out) if not f.startswith(".")) == sorted(
        [f"{n}.json" for n in names] + ["summary.json"])
    assert [f for f in os.listdir(out) if f.endswith(".tmp")] == []
    assert killed_pid > 0

    # A rerun does no work: nothing is submitted, no file is rewritten.
    stamps = {f: os.stat(out / f).st_mtime_ns for f in os.listdir(out) if f.endswith(".json")}
    p = ok(pcam_py("batch", tsv, "--out-dir", out, "--ray", cluster, "--model", model_file,
                   "--num-points", NUM_POINTS))
    assert "nothing to run" in p.stderr, p.stderr
    summary = read_json(out / "summary.json")
    assert summary["complete"] and summary["num_skipped"] == len(rows)
    assert all(e["skipped"] and e["status"] == "ok" for e in summary["pairs"])
    for f, stamp in stamps.items():
        if f != "summary.json":
            assert os.stat(out / f).st_mtime_ns == stamp, f


@needs_ray
def test_too_many_threads_per_task_is_a_clear_error(cluster, batches, tmp_path, model_file):
    p = pcam_py("batch", batches["tsv"], "--out-dir", tmp_path / "out", "--ray", cluster,
                "--model", model_file, "--threads", "3")
    assert p.returncode == 1, p.stderr
    assert p.stderr.strip().splitlines()[-1].startswith("error: --threads 3"), p.stderr


@needs_ray
def test_ray_local_starts_its_own_instance(tmp_path, model_file):
    tsv = write_tsv(tmp_path / "pairs.tsv", scans()[:2])
    out = tmp_path / "out"
    p = ok(pcam_py("batch", tsv, "--out-dir", out, "--ray", "local", "--ray-cpus", "2",
                   "--threads", "2", "--chunk-size", "2", "--model", model_file,
                   "--num-points", NUM_POINTS))
    summary = read_json(out / "summary.json")
    assert summary["executor"]["kind"] == "ray" and summary["executor"]["address"] == "local"
    assert summary["num_ok"] == 2 and summary["jobs"] == 1 and summary["threads_per_job"] == 2
    reg = pcam.register(str(scans()[0][1]), str(scans()[0][2]), num_points=int(NUM_POINTS),
                        model=str(model_file))
    record = read_json(out / f"{scans()[0][0]}.json")
    assert np.array_equal(record["target_from_source"], reg.target_from_source)
    assert record["options"]["threads"] == 2
    assert "[2/2]" in p.stderr
