"""The batch rules pcam.distributed takes from the core (pcam_core::batch): the settings record and
the batch plan (_pcam.BatchPlan): the rule that keeps an earlier result on a rerun, how a finished
pair is recorded, and the summary's layout and counts."""

import json

import pytest

import pcam
from pcam import _pcam

EYE = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


def pairs(*names, gt=None):
    """BatchPlan pairs: (name, source, target, gt)."""
    return [(n, f"/d/{n}.ply", "/d/t.ply", gt if k == 0 else None) for k, n in enumerate(names)]


def write_result(path, source, target, **extra):
    record = {"target_from_source": EYE, "source": source, "target": target}
    record.update(extra)
    path.write_text(json.dumps(record))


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


def test_an_earlier_result_is_kept_unless_forced(tmp_path):
    write_result(tmp_path / "a.json", "/d/a.ply", "/d/t.ply", timings_s={"total": 1.5})
    write_result(tmp_path / "b.json", "/d/b.ply", "/d/t.ply",  # no time: 0
                 reliable=False, reliability_codes=["loose_fit"])
    write_result(tmp_path / "c.json", "/d/c.ply", "/d/other.ply")  # other clouds
    (tmp_path / "d.json").write_text("{")
    rows = pairs("a", "b", "c", "d", "e")
    plan = _pcam.BatchPlan(rows, tmp_path)
    assert len(plan) == 5 and plan.todo == ["c", "d", "e"]
    a = plan.entry("a")
    assert (a["status"], a["skipped"], a["time_s"], a["json"]) == ("ok", True, 1.5, "a.json")
    assert plan.entry("b")["time_s"] == 0.0
    # A kept pair keeps its verdict (none in a's record).
    assert (a["reliable"], a["reliability_codes"]) == (None, None)
    assert (plan.entry("b")["reliable"], plan.entry("b")["reliability_codes"]) == (False, ["loose_fit"])
    assert plan.entry("c")["status"] == "pending"
    assert plan.counts() == {"num_pairs": 5, "num_ok": 2, "num_failed": 0, "num_pending": 3,
                             "num_skipped": 2, "num_unreliable": 1}
    assert plan.valid_result("a") == 1.5 and plan.valid_result("c") is None
    forced = _pcam.BatchPlan(rows, str(tmp_path), force=True)
    assert forced.todo == ["a", "b", "c", "d", "e"] and forced.counts()["num_skipped"] == 0
    assert (tmp_path / "a.json").is_file()  # planning writes nothing


def test_recording_ok_and_failed_pairs(tmp_path):
    write_result(tmp_path / "k.json", "/d/k.ply", "/d/t.ply")
    (tmp_path / "b.json").write_text("{}")  # a leftover of an earlier run
    plan = _pcam.BatchPlan(pairs("k", "a", "b", "c"), tmp_path, fields={"attempts": 0, "node": None})
    plan.set_fields("a", attempts=1)
    plan.set_fields("a", node="n1", pid=7)
    plan.record_ok("a", time_s=0.25, reliable=False, reliability_codes=["low_fitness", "ambiguous"])
    a = plan.entry("a")
    assert (a["status"], a["json"], a["time_s"], a["reliable"], a["error"]) == ("ok", "a.json", 0.25, False, None)
    assert a["reliability_codes"] == ["low_fitness", "ambiguous"]
    assert list(a)[-3:] == ["attempts", "node", "pid"] and (a["attempts"], a["node"]) == (1, "n1")
    assert plan.record_failed("b", error="cannot read\n  /d/b.ply", time_s=None) == "cannot read /d/b.ply"
    b = plan.entry("b")
    assert (b["status"], b["error"], b["json"], b["time_s"]) == ("failed", "cannot read /d/b.ply", None, None)
    assert not (tmp_path / "b.json").exists()  # the leftover is removed
    assert plan.counts() == {"num_pairs": 4, "num_ok": 2, "num_failed": 1, "num_pending": 1,
                             "num_skipped": 1, "num_unreliable": 1}
    # A kept pair is not run, so not recorded (its file stays); unknown names and common fields.
    with pytest.raises(ValueError, match="keeps its earlier result"):
        plan.record_failed("k", error="x", time_s=None)
    assert (tmp_path / "k.json").is_file()
    with pytest.raises(KeyError, match="nope"):
        plan.record_ok("nope", time_s=0.0, reliable=None)
    with pytest.raises(KeyError):
        plan.entry("nope")
    with pytest.raises(ValueError, match='"status" is a field of every entry'):
        plan.set_fields("a", status="ok")
    with pytest.raises(TypeError):
        plan.set_fields("a", node=object())
    (tmp_path / ".c.json.1-1.tmp").write_text("x")
    plan.remove_stale_temporaries()
    assert not (tmp_path / ".c.json.1-1.tmp").exists()


def test_bad_pairs_are_refused_with_a_message(tmp_path):
    with pytest.raises(pcam.InvalidBatchError, match="two pairs are named"):
        _pcam.BatchPlan(pairs("a", "a"), tmp_path)
    for bad in ["../a", "", "summary", ".hidden", "a/b"]:
        with pytest.raises(ValueError, match="not a pair name"):
            _pcam.BatchPlan(pairs("ok", bad), tmp_path)
    with pytest.raises(TypeError, match=r"pairs\[1\]"):
        _pcam.BatchPlan(pairs("a") + [("b", "/s")], tmp_path)
    with pytest.raises(TypeError, match=r"pairs\[0\]"):
        _pcam.BatchPlan([("a", "/s", "/t", [[1.0]])], tmp_path)
    with pytest.raises(TypeError):
        _pcam.BatchPlan(None, tmp_path)
    with pytest.raises(ValueError, match='"name" is a field of every entry'):
        _pcam.BatchPlan(pairs("a"), tmp_path, fields={"name": "x"})
    assert len(_pcam.BatchPlan([], tmp_path)) == 0


def test_summary_layout_and_counts(model, tmp_path):
    settings = _pcam._batch_settings_record(None, num_points=64)
    write_result(tmp_path / "a.json", "/d/a.ply", "/d/t.ply", timings_s={"total": 0.5})
    plan = _pcam.BatchPlan(pairs("a", "b", "c", "d", gt=EYE), tmp_path,
                           fields={"attempts": 0, "node": None})
    plan.set_fields("b", attempts=2, node="n1")
    plan.record_ok("b", time_s=1.25, reliable=False)
    plan.set_fields("c", attempts=2)
    plan.record_failed("c", error="boom", time_s=float("nan"))
    executor = {"kind": "ray", "address": "local", "num_cpus": 2, "chunk_size": 1}
    s = plan.summary(pairs_file="p.tsv", out_dir="out", complete=False, jobs=2,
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
    # Each entry in the command's key order, then the runner's fields; NaN as null.
    keys = ["name", "source", "target", "status", "skipped", "error", "time_s", "json", "gt",
            "reliable", "reliability_codes", "attempts", "node"]
    assert [list(e) for e in s["pairs"]] == [keys] * 4
    assert s["pairs"][0] == {"name": "a", "source": "/d/a.ply", "target": "/d/t.ply", "status": "ok",
                             "skipped": True, "error": None, "time_s": 0.5, "json": "a.json",
                             "gt": EYE, "reliable": None, "reliability_codes": None, "attempts": 0,
                             "node": None}
    assert (s["pairs"][1]["node"], s["pairs"][1]["attempts"], s["pairs"][1]["json"]) == ("n1", 2, "b.json")
    assert (s["pairs"][2]["status"], s["pairs"][2]["error"], s["pairs"][2]["time_s"]) == ("failed", "boom", None)
    assert s["pairs"][3]["status"] == "pending"
    plain = _pcam.BatchPlan(pairs("a"), tmp_path)
    without = plain.summary(pairs_file="p.tsv", out_dir="out", complete=True, jobs=1,
                            threads_per_job=1, elapsed_s=0.0, model=model, settings=settings)
    assert "executor" not in without and without["complete"] is True
    assert list(without["pairs"][0]) == keys[:-2]
    with pytest.raises(ValueError, match="settings"):
        plain.summary(pairs_file="p", out_dir="o", complete=True, jobs=1, threads_per_job=1,
                      elapsed_s=0.0, model=model, settings={"seed": 0})
    with pytest.raises(TypeError):
        plain.summary(pairs_file="p", out_dir="o", complete=True, jobs=1, threads_per_job=1,
                      elapsed_s=0.0, model=model, settings=settings, executor={"x": object()})
