"""A stand-in for the authors' release archive (``trained_models.zip``), for tests.

The archive has the released folder structure, ``trained_models/<dataset>/<variant>/
check_point_last.pth``, and each checkpoint is what the released training code saved:
``{epoch, net, optimizer, scheduler, best_recall, best_rre}`` with ``net`` the
:class:`~pcam_train.model.PoseEstimator` state dict, an AdamW state after one step, a
``MultiStepLR`` state (its ``milestones`` a ``collections.Counter``), ``best_recall`` a numpy
float64 scalar and ``best_rre`` a Python float. The weights are
:func:`pcam_train.synthetic.synthetic_state_dict` of a seed per model. The checkpoints vary the
ways torch writes them:

* ``zip``: ``torch.save``'s default (zip) format, float32;
* ``legacy``: the pre-1.6 stream (``_use_new_zipfile_serialization=False``);
* ``f16``: the tensors as float16 (``.half()``), zip format;
* ``cuda``: storages tagged ``cuda:0`` (saved from a GPU, as the release was); ``torch.load``
  without a ``map_location`` fails on a machine without CUDA.

:func:`serve_directory` serves a folder over HTTP on 127.0.0.1 (any free port) from a daemon
thread.
"""

from __future__ import annotations

import contextlib
import functools
import http.server
import os
import socket
import threading
import zipfile
from collections import OrderedDict
from dataclasses import dataclass
from typing import Dict, Iterator, List, Sequence

import numpy as np
import torch

from .model import PoseEstimator
from .synthetic import synthetic_state_dict

CHECKPOINT_FILE = "check_point_last.pth"
ARCHIVE_ROOT = "trained_models"
FORMATS = ("zip", "legacy", "f16", "cuda")


@dataclass(frozen=True)
class ReleasedModel:
    """One checkpoint of the stand-in archive."""
    name: str      # the short name pcam uses: 3dmatch-soft, ...
    folder: str    # data set folder of the archive: 3dmatch, kitti, modelnet, modelnet_noise, ...
    map: str       # soft | sparse
    seed: int      # synthetic weights' seed
    fmt: str       # one of FORMATS

    @property
    def dataset(self) -> str:
        """The protocol the model follows: 3dmatch, kitti or modelnet."""
        return self.folder if self.folder in ("3dmatch", "kitti") else "modelnet"

    @property
    def variant(self) -> str:
        suffix = "_4096" if self.folder == "3dmatch" else ""
        if self.map == "soft":
            return "soft_nbEnc_6_DistConf" + suffix
        return "sparse_nbEnc_6_noBackprop_DistConf" + suffix

    @property
    def entry(self) -> str:
        """The checkpoint's path inside the archive."""
        return f"{ARCHIVE_ROOT}/{self.folder}/{self.variant}/{CHECKPOINT_FILE}"


# Four models, one per way of saving, with distinct seeds.
DEFAULT_MODELS = (
    ReleasedModel("modelnet-soft", "modelnet", "soft", 4101, "zip"),
    ReleasedModel("3dmatch-soft", "3dmatch", "soft", 4102, "legacy"),
    ReleasedModel("kitti-sparse", "kitti", "sparse", 4103, "f16"),
    ReleasedModel("3dmatch-sparse", "3dmatch", "sparse", 4104, "cuda"),
)


def net_state_dict(model: ReleasedModel) -> "OrderedDict[str, torch.Tensor]":
    """The ``net`` entry of the model's checkpoint, exactly as saved (float16 for ``f16``)."""
    sd = synthetic_state_dict(model.seed)
    if model.fmt == "f16":
        sd = OrderedDict((k, v.half()) for k, v in sd.items())
    return sd


def _training_state(seed: int, half: bool):
    """An AdamW and a MultiStepLR state as after a first training step: the optimizer's state
    holds ``step``, ``exp_avg`` and ``exp_avg_sq`` for every parameter."""
    torch.manual_seed(seed)
    net = PoseEstimator(nb_encoders=6)
    params = [p for p in net.parameters() if p.requires_grad]
    gen = torch.Generator().manual_seed(seed)
    for p in params:
        p.grad = torch.randn(p.shape, generator=gen) * 1e-3
    opt = torch.optim.AdamW(params, lr=1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=[60, 80], gamma=0.1)
    opt.step()
    sched.step()
    opt_state = opt.state_dict()
    if half:
        for st in opt_state["state"].values():
            for k in ("exp_avg", "exp_avg_sq"):
                st[k] = st[k].half()
    return opt_state, sched.state_dict()


def checkpoint_dict(model: ReleasedModel) -> dict:
    """The dict the released training code saved for ``model``."""
    opt_state, sched_state = _training_state(model.seed, model.fmt == "f16")
    return {
        "epoch": 99,
        "net": net_state_dict(model),
        "optimizer": opt_state,
        "scheduler": sched_state,
        "best_recall": np.float64(0.92),
        "best_rre": 2.5 + model.seed * 1e-4,
    }


@contextlib.contextmanager
def _storages_tagged(location: str):
    """While active, ``torch.save`` records every storage's location as ``location``."""
    import torch.serialization as ser
    original = ser.location_tag
    ser.location_tag = lambda storage: location
    try:
        yield
    finally:
        ser.location_tag = original


def save_checkpoint(model: ReleasedModel, path: str) -> None:
    """Writes the model's checkpoint to ``path`` the way its ``fmt`` says."""
    ckpt = checkpoint_dict(model)
    if model.fmt == "legacy":
        torch.save(ckpt, path, _use_new_zipfile_serialization=False)
    elif model.fmt == "cuda":
        with _storages_tagged("cuda:0"):
            torch.save(ckpt, path)
    elif model.fmt in ("zip", "f16"):
        torch.save(ckpt, path)
    else:
        raise ValueError(f"unknown format {model.fmt!r}")


def build_archive(workdir: str, archive: str,
                  models: Sequence[ReleasedModel] = DEFAULT_MODELS) -> Dict[str, str]:
    """Writes the checkpoints under ``workdir/trained_models/...`` and zips them into ``archive``
    (deflated, the float16 one stored, as ``zip -r`` might for an incompressible file); returns
    each model's checkpoint path by name."""
    paths = {}
    os.makedirs(os.path.dirname(os.path.abspath(archive)), exist_ok=True)
    with zipfile.ZipFile(archive, "w") as zf:
        for m in models:
            path = os.path.join(workdir, *m.entry.split("/"))
            os.makedirs(os.path.dirname(path), exist_ok=True)
            save_checkpoint(m, path)
            if m.fmt == "f16":
                zf.write(path, m.entry, compress_type=zipfile.ZIP_STORED)
            else:
                zf.write(path, m.entry, compress_type=zipfile.ZIP_DEFLATED, compresslevel=1)
            paths[m.name] = path
    return paths


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # noqa: A002 - the base class's name
        pass


@contextlib.contextmanager
def serve_directory(directory: str) -> Iterator[str]:
    """Serves ``directory`` on http://127.0.0.1:PORT (a free port) from a daemon thread; yields
    the base URL (no trailing slash)."""
    handler = functools.partial(_QuietHandler, directory=directory)
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=10)


def closed_port() -> int:
    """A port on 127.0.0.1 that nothing listens on (bound, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def model_by_name(name: str, models: Sequence[ReleasedModel] = DEFAULT_MODELS) -> ReleasedModel:
    for m in models:
        if m.name == name:
            return m
    raise KeyError(name)


def names(models: Sequence[ReleasedModel] = DEFAULT_MODELS) -> List[str]:
    return [m.name for m in models]
