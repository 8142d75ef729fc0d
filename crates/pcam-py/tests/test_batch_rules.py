"""The batch rules pcam.distributed takes from the core (pcam_core::batch): the settings record, the
rule that keeps an earlier result on a rerun, and the summary's layout and counts."""

import json

import pytest

import pcam
from pcam import _pcam

EYE = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


def entry(name, status, **kw):
    e = {"name": name, "source": f"/d/{name}.ply", "target": "/d/t.ply", "status": status,
         "skipped": False, "error": None, "time_s": None, "json": None, "gt": None,
         "reliable": None, "attempts": 0, "node": None}
    e.update(kw)
    return e


def test_settings_record_is_the_commands():
    record = _pcam._batch_settings_record("3dmatch-soft", num_points=1024, map=" Sparse ",
                                          refine="icp_plane", threshold=None)
    assert list(record) == sorted(record)  # the command's key order
    assert record["config"] == "3dmatch-soft"
    assert (record["num_points"], record["map"], record["refine"]) == (1024, "sparse", "icp-plane")
    assert record["threshold"] is None and record["seed"] == 0
    assert record["max_points"] == _pcam._OPTION_DEFAULTS["max_points"]
    assert _pcam._batch_settings_record()["config"] is None
    with pytest.raises(pcam.InvalidOptionError):
        _pcam._batch_settings_record(None, voxel=-1.0)
    with pytest.raises(TypeError, match="unexpected keyword argument 'jobs'"):
        _pcam._batch_settings_record(None, jobs=2)


def test_existing_result_rule(tmp_path):
    path = tmp_path / "a.json"
    assert _pcam._existing_result(path, "s", "t") is None
    record = {"target_from_source": EYE, "source": "s", "target": "t", "timings_s": {"total": 1.5}}
    path.write_text(json.dumps(record))
    assert _pcam._existing_result(path, "s", "t") == 1.5
    assert _pcam._existing_result(str(path), "s", "other") is None
    del record["timings_s"]
    path.write_text(json.dumps(record))
    assert _pcam._existing_result(path, "s", "t") == 0.0
    record["target_from_source"] = EYE[:3]
    path.write_text(json.dumps(record))
    assert _pcam._existing_result(path, "s", "t") is None
    path.write_text("{")
    assert _pcam._existing_result(path, "s", "t") is None


def test_summary_layout_and_counts(model):
    settings = _pcam._batch_settings_record(None, num_points=64)
    entries = [
        entry("a", "ok", skipped=True, time_s=0.5, json="a.json", gt=EYE, reliable=True),
        entry("b", "ok", time_s=1.25, json="b.json", reliable=False, attempts=2, node="n1"),
        entry("c", "failed", error="boom", time_s=float("nan"), attempts=2),
        entry("d", "pending"),
    ]
    executor = {"kind": "ray", "address": "local", "num_cpus": 2, "chunk_size": 1}
    s = _pcam._batch_summary(entries, pairs_file="p.tsv", out_dir="out", complete=False, jobs=2,
                             threads_per_job=1, elapsed_s=3.5, model=model, settings=settings,
                             executor=executor)
    assert list(s) == ["version", "pairs_file", "out_dir", "complete", "num_pairs", "num_ok",
                       "num_failed", "num_pending", "num_skipped", "num_unreliable", "jobs",
                       "threads_per_job", "elapsed_s", "model", "settings", "executor", "pairs"]
    assert s["version"] == pcam.__version__
    assert (s["num_pairs"], s["num_ok"], s["num_failed"], s["num_pending"]) == (4, 2, 1, 1)
    assert (s["num_skipped"], s["num_unreliable"]) == (1, 1)
    assert s["model"] == {"name": model.name, "sha256": model.sha256, "origin": model.origin}
    assert list(s["model"]) == ["name", "sha256", "origin"]
    assert s["settings"] == settings and list(s["executor"]) == list(executor)
    # Each entry as given, in its key order; NaN as null.
    expected = [dict(e) for e in entries]
    expected[2]["time_s"] = None
    assert s["pairs"] == expected
    assert [list(e) for e in s["pairs"]] == [list(e) for e in entries]
    without = _pcam._batch_summary(entries[:1], pairs_file="p.tsv", out_dir="out", complete=True,
                                   jobs=1, threads_per_job=1, elapsed_s=0.0, model=model,
                                   settings=settings)
    assert "executor" not in without and without["complete"] is True
    with pytest.raises(ValueError, match=r"entries\[0\]"):
        _pcam._batch_summary([{"name": "x"}], pairs_file="p", out_dir="o", complete=True, jobs=1,
                             threads_per_job=1, elapsed_s=0.0, model=model, settings=settings)
    with pytest.raises(TypeError):
        _pcam._batch_summary([entry("x", "ok", node=object())], pairs_file="p", out_dir="o",
                             complete=True, jobs=1, threads_per_job=1, elapsed_s=0.0, model=model,
                             settings=settings)
