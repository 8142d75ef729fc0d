"""scripts/train_gpu.sh end to end on the CPU (PCAM_TRAIN_DEVICE=cpu): the run writes the log,
the metrics and the checkpoint in pieces; `join` reassembles it (checksum checked) into a
checkpoint that the trainer resumes from.  The CUDA run itself needs a GPU machine."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from conftest import absent


REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "train_gpu.sh"


def _tiny_config(path: Path) -> None:
    cfg = json.loads((REPO / "training" / "configs" / "gpu-short.json").read_text())
    cfg.update({"compile": False, "threads": 1, "crop_schedule": [[0, 64]], "num_points": 96,
                "scan_prob": 0.0, "mesh_prob": 0.0, "val_every": 0, "steps": 3, "log_every": 1})
    path.write_text(json.dumps(cfg))


def test_run_split_join_resume(tmp_path):
    if shutil.which("split") is None or shutil.which("sha256sum") is None:
        pytest.fail("coreutils split / sha256sum missing")
    config = tmp_path / "tiny.json"
    _tiny_config(config)
    out = tmp_path / "out"
    env = dict(os.environ, OUT=str(out), PCAM_TRAIN_DEVICE="cpu", PCAM_TRAIN_WALL_S="600",
               PCAM_TRAIN_CONFIG=str(config), PYTHON=sys.executable, PCAM_CHUNK="4M")
    r = subprocess.run(["bash", str(SCRIPT)], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    names = sorted(p.name for p in out.iterdir())
    parts = [n for n in names if n.startswith("last.pt.part-")]
    assert len(parts) >= 2, names                      # ~58 MB in 4 MB pieces
    assert {"train-log.txt", "metrics.jsonl", "last.pt.sha256"} <= set(names)
    assert all((out / p).stat().st_size <= 4 * 2**20 for p in parts)
    log = (out / "train-log.txt").read_text()
    assert "torch " in log.splitlines()[0] and "done at step 3" in log

    dest = tmp_path / "ckpt" / "last.pt"
    r = subprocess.run(["bash", str(SCRIPT), "join", str(out), str(dest)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    st = torch.load(dest, map_location="cpu", weights_only=False)
    assert st["step"] == 3 and "optimizer" in st and len(st["net"]) == 741

    # a damaged piece is refused
    first = out / parts[0]
    first.write_bytes(b"x" + first.read_bytes()[1:])
    bad = tmp_path / "bad" / "last.pt"
    r = subprocess.run(["bash", str(SCRIPT), "join", str(out), str(bad)], capture_output=True, text=True)
    assert r.returncode != 0 and "checksum mismatch" in r.stderr
    assert not bad.exists()


def test_cuda_device_without_gpu_is_a_clear_error(tmp_path):
    if torch.cuda.is_available():
        absent("cpu-only", "this machine has a GPU: the no-CUDA error path does not apply")
    from pcam_train.train import Trainer, load_config
    cfg = load_config(str(REPO / "training" / "configs" / "gpu-short.json"))
    cfg.update({"run_dir": str(tmp_path / "run"), "compile": False, "init": None})
    with pytest.raises(RuntimeError, match="no CUDA device"):
        Trainer(cfg)
