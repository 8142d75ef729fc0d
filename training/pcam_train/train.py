"""Train PCAM on CPU (spec §10, §13): ``python -m pcam_train.train --config FILE``.

The config is JSON (or YAML if PyYAML is installed); every key is optional, see
:data:`DEFAULTS`.  The run folder gets ``log.txt`` (human-readable), ``metrics.jsonl`` (one JSON
record per logged step / validation), ``config.json`` and ``checkpoints/last.pt`` (model,
optimizer, scheduler, step, all RNG states, written atomically every ``ckpt_every_s`` seconds and
after each validation).  Re-running the same command resumes from ``last.pt``.

The network is :class:`pcam_train.model.PoseEstimator` unchanged (same state_dict as the Rust
engine), in train mode (norm_radius running update), batch size 1, AdamW(lr 1e-3, wd 1e-3),
MultiStepLR(gamma 0.1) at the configured step milestones.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import random
import sys
import time
from typing import Dict, List, Optional

import numpy as np
import torch

from . import data as D
from .losses import pcam_losses
from .model import PoseEstimator, compile_kernel_weights, set_fast_training

DEFAULTS: Dict[str, object] = {
    "run_dir": "runs/default",
    "seed": 0,
    "threads": 1,
    "steps": 100000,
    "max_wall_s": None,            # stop (after a checkpoint) once this much wall time was used
    "lr": 1e-3,
    "weight_decay": 1e-3,
    "milestones": [0.6, 0.8],      # fractions of `steps` (or absolute steps if > 1)
    "gamma": 0.1,
    "nb_encoders": 6,
    "sparse": False,
    "kappa": 0.06,
    "losses": {"ca": True, "cc": True, "gc": True, "ga": False},
    # data
    "num_points": 1024,            # surface samples per shape
    "crop_schedule": [[0, 768]],   # [[from_step, crop size], ...]
    "scan_prob": 0.2,              # share of pairs cut from real scans
    "mesh_prob": 0.15,             # share of synthetic pairs from ModelNet train meshes
    "noise_prob": 0.5,
    "random_crop_prob": 0.5,
    "max_angle_deg": 45.0,
    "real_prob": 0.0,              # share of pairs from shared/data/train_real (scan convention)
    "sim_prob": 0.0,               # share of pairs from the simulated scans (pcam_train.simulate cache)
    "sim_cache": "cache/sim",      # that cache, relative to the training/ folder unless absolute
    "voxel_fraction": 0.025,       # scan convention: voxel in units of the robust radius
    "scan_bunny": True,            # the bunny range scans among the scan crops (they are also a test set)
    # bookkeeping
    "log_every": 10,
    "ckpt_every_s": 300,
    "val_every": 500,
    "val_procedural": 16,
    "val_bunny": 12,
    "val_3dmatch": 0,              # redkitchen 3DMatch pairs in the scan convention
    "val_seed": 1234,
    "val_points": 768,
    "init": None,                  # optional state dict / checkpoint to start from
    "fast": True,                  # fast training path of model.py (same function, faster)
    "device": "cpu",               # torch device of the model and the step ("cuda", "cuda:1", ...)
    "compile": False,              # torch.compile the fast path's kernel-weight MLP (needs a C++ compiler)
}


def load_config(path: Optional[str]) -> Dict[str, object]:
    cfg = json.loads(json.dumps(DEFAULTS))
    if path:
        with open(path) as f:
            text = f.read()
        if path.endswith((".yaml", ".yml")):
            import yaml  # optional dependency
            user = yaml.safe_load(text)
        else:
            user = json.loads(text)
        for k, v in user.items():
            if k not in DEFAULTS:
                raise KeyError(f"unknown config key {k!r}")
            if isinstance(v, dict) and isinstance(cfg.get(k), dict):
                cfg[k].update(v)
            else:
                cfg[k] = v
    return cfg


def milestones_in_steps(cfg) -> List[int]:
    st = int(cfg["steps"])
    return [int(m * st) if m <= 1 else int(m) for m in cfg["milestones"]]


def crop_at(cfg, step: int) -> int:
    size = None
    for s, n in cfg["crop_schedule"]:
        if step >= s:
            size = n
    return int(size)


# ---------------------------------------------------------------------------------------------
# metrics
# ---------------------------------------------------------------------------------------------

def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    c = (np.trace(R_est.T @ R_gt) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1 + 1e-16, 1 - 1e-16))))


def to_tensors(pair, device="cpu"):
    P = torch.from_numpy(pair["P"]).t().unsqueeze(0).contiguous().to(device)
    Q = torch.from_numpy(pair["Q"]).t().unsqueeze(0).contiguous().to(device)
    nP = torch.from_numpy(pair["nbr_P"]).unsqueeze(0).to(device)
    nQ = torch.from_numpy(pair["nbr_Q"]).unsqueeze(0).to(device)
    return P, Q, nP, nQ


@torch.no_grad()
def evaluate(model: PoseEstimator, pairs, thresholds=((1.0, 0.03), (5.0, 0.1), (15.0, 0.3))) -> Dict[str, float]:
    """Eval-mode RE (deg) / TE, recall at (RE < θ_R and TE < θ_t) for each threshold."""
    was = model.training
    model.eval()
    device = next(model.parameters()).device
    re, te = [], []
    for pr in pairs:
        P, Q, nP, nQ = to_tensors(pr, device)
        out = model(P, Q, nP, nQ)
        R = out["R"][0].double().cpu().numpy()
        t = out["t"][0].double().cpu().numpy()
        re.append(rotation_error_deg(R, pr["R"]))
        te.append(float(np.linalg.norm(t - pr["t"])))
    model.train(was)
    re_a, te_a = np.array(re), np.array(te)
    res = {"n": len(pairs), "RE_mean": float(re_a.mean()), "RE_median": float(np.median(re_a)),
           "TE_mean": float(te_a.mean()), "TE_median": float(np.median(te_a))}
    for tr, tt in thresholds:
        res[f"recall_{tr:g}deg_{tt:g}"] = float(((re_a < tr) & (te_a < tt)).mean())
    return res


# ---------------------------------------------------------------------------------------------
# checkpointing
# ---------------------------------------------------------------------------------------------

def save_checkpoint(path: str, model, opt, sched, step: int, rng: np.random.Generator, extra: Dict):
    state = {
        "net": model.state_dict(),
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "step": step,
        "np_rng": rng.bit_generator.state,
        "torch_rng": torch.get_rng_state(),
        "py_rng": random.getstate(),
        "extra": extra,
    }
    tmp = path + ".tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str, model, opt, sched, rng: np.random.Generator):
    st = torch.load(path, map_location="cpu", weights_only=False)
    model.load_state_dict(st["net"], strict=True)
    opt.load_state_dict(st["optimizer"])
    sched.load_state_dict(st["scheduler"])
    rng.bit_generator.state = st["np_rng"]
    torch.set_rng_state(st["torch_rng"])
    random.setstate(st["py_rng"])
    return int(st["step"]), st.get("extra", {})


# ---------------------------------------------------------------------------------------------
# the trainer
# ---------------------------------------------------------------------------------------------

# keys that a running job picks up from its config file at every checkpoint (no restart needed)
RELOADABLE = ("steps", "milestones", "crop_schedule", "val_every", "max_wall_s", "log_every",
              "ckpt_every_s")


class Trainer:
    def __init__(self, cfg: Dict[str, object], base_dir: str = ".", config_path: Optional[str] = None,
                 overrides: Optional[Dict[str, object]] = None):
        self.cfg = cfg
        self.config_path = config_path
        self.overrides = dict(overrides or {})
        torch.set_num_threads(int(cfg["threads"]))
        set_fast_training(bool(cfg.get("fast", True)))
        compile_kernel_weights(bool(cfg.get("fast", True)) and bool(cfg.get("compile", False)))
        seed = int(cfg["seed"])
        torch.manual_seed(seed)
        random.seed(seed)
        self.rng = np.random.default_rng(seed)
        self.run_dir = cfg["run_dir"] if os.path.isabs(cfg["run_dir"]) else os.path.join(base_dir, cfg["run_dir"])
        os.makedirs(os.path.join(self.run_dir, "checkpoints"), exist_ok=True)
        self.ckpt_path = os.path.join(self.run_dir, "checkpoints", "last.pt")
        self.model = PoseEstimator(nb_encoders=int(cfg["nb_encoders"]), sparse=bool(cfg["sparse"])).train()
        if cfg.get("init"):
            from .convert import load_checkpoint as load_sd
            self.model.load_state_dict(load_sd(cfg["init"]), strict=True)
        self.device = torch.device(str(cfg["device"]))
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise RuntimeError(f"config asks for device {cfg['device']!r} but torch sees no CUDA device")
        self.model.to(self.device)
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=float(cfg["lr"]),
                                     weight_decay=float(cfg["weight_decay"]))
        self.sched = torch.optim.lr_scheduler.MultiStepLR(self.opt, milestones_in_steps(cfg),
                                                          gamma=float(cfg["gamma"]))
        self.step = 0
        self.wall_used = 0.0
        self.synth = None
        self.scans = None
        self.real = None
        self.sim = None
        self.val_sets = None
        self.losses_cfg = cfg["losses"]

    # -- data --------------------------------------------------------------------------------
    def _sources(self, crop: int):
        cfg = self.cfg
        if self.synth is None or self.synth.num_crop != crop:
            self.synth = D.SyntheticPairSource(
                categories=D.TRAIN_CATEGORIES, mesh_paths=D.list_object_meshes()["train"],
                mesh_prob=float(cfg["mesh_prob"]), num_points=int(cfg["num_points"]), num_crop=crop,
                noise_prob=float(cfg["noise_prob"]), random_crop_prob=float(cfg["random_crop_prob"]),
                max_angle_deg=float(cfg["max_angle_deg"]))
        if float(cfg["scan_prob"]) > 0 and (self.scans is None or self.scans.num_points != crop):
            self.scans = D.ScanCropSource(num_points=crop, use_bunny=bool(cfg["scan_bunny"]))
        if float(cfg["real_prob"]) > 0 and (self.real is None or self.real.num_points != crop):
            self.real = D.RealPairSource(num_points=crop, voxel_fraction=float(cfg["voxel_fraction"]),
                                         max_angle_deg=float(cfg["max_angle_deg"]))
        if float(cfg.get("sim_prob", 0.0)) > 0 and (self.sim is None or self.sim.num_points != crop):
            from .simulate import SimPairSource
            cache = str(cfg.get("sim_cache", DEFAULTS["sim_cache"]))
            if not os.path.isabs(cache):
                cache = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), cache)
            self.sim = SimPairSource(cache, num_points=crop, voxel_fraction=float(cfg["voxel_fraction"]),
                                     max_angle_deg=float(cfg["max_angle_deg"]))
        return self.synth, self.scans

    def next_pair(self):
        crop = crop_at(self.cfg, self.step)
        synth, scans = self._sources(crop)
        for _ in range(20):
            try:
                u = self.rng.random()
                sim_p = float(self.cfg.get("sim_prob", 0.0))
                if self.sim is not None and u < sim_p:
                    pair = self.sim.sample(self.rng)
                elif self.real is not None and u < sim_p + float(self.cfg["real_prob"]):
                    pair = self.real.sample(self.rng)
                elif scans is not None and u < sim_p + float(self.cfg["real_prob"]) + float(self.cfg["scan_prob"]):
                    pair = scans.sample(self.rng)
                else:
                    pair = synth.sample(self.rng)
                pair = D.prepare(pair)
                if len(pair["gt_i"]) >= 8 and len(pair["P"]) >= 40 and len(pair["Q"]) >= 40:
                    return pair
            except ValueError:
                continue
        raise RuntimeError("could not draw a usable pair")

    def build_val(self):
        cfg = self.cfg
        n = int(cfg["val_points"])
        sets = {}
        if int(cfg["val_procedural"]) > 0:
            sets["val_unseen_procedural"] = [D.prepare(p) for p in D.fixed_modelnet_pairs(
                "procedural", int(cfg["val_procedural"]), seed=int(cfg["val_seed"]), num_crop=n)]
        if int(cfg["val_bunny"]) > 0:
            bp = D.bunny_val_pairs(num_points=n, seed=int(cfg["val_seed"]))
            sets["val_bunny_pairs"] = [D.prepare(p) for p in bp[: int(cfg["val_bunny"])]]
        if int(cfg["val_3dmatch"]) > 0:
            tp = D.threedmatch_val_pairs(num_points=n, voxel_fraction=float(cfg["voxel_fraction"]),
                                         seed=int(cfg["val_seed"]))
            sets["val_3dmatch"] = [D.prepare(p) for p in tp[: int(cfg["val_3dmatch"])]]
        self.val_sets = sets

    # -- one step ----------------------------------------------------------------------------
    def train_step(self, pair) -> Dict[str, float]:
        dev = self.device
        P, Q, nP, nQ = to_tensors(pair, dev)
        out = self.model(P, Q, nP, nQ, both_directions=True)
        L = pcam_losses(out, P[0].t(), Q[0].t(), torch.from_numpy(pair["R"]).to(dev),
                        torch.from_numpy(pair["t"]).to(dev), torch.from_numpy(pair["gt_i"]).to(dev),
                        torch.from_numpy(pair["gt_j"]).to(dev),
                        float(self.cfg["kappa"]), use_ca=self.losses_cfg["ca"],
                        use_cc=self.losses_cfg["cc"], use_gc=self.losses_cfg["gc"],
                        use_ga=self.losses_cfg["ga"])
        self.opt.zero_grad(set_to_none=True)
        ok = bool(torch.isfinite(L["total"]))
        if ok:
            L["total"].backward()
            ok = all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in self.model.parameters())
            if ok:
                self.opt.step()
        self.sched.step()
        self.step += 1
        rec = {k: float(v.detach()) for k, v in L.items()}
        rec["skipped"] = 0.0 if ok else 1.0
        with torch.no_grad():
            R = out["R"][0].double().cpu().numpy()
            rec["RE_train"] = rotation_error_deg(R, pair["R"])
            rec["TE_train"] = float(np.linalg.norm(out["t"][0].double().cpu().numpy() - pair["t"]))
        return rec

    # -- logging -----------------------------------------------------------------------------
    def log(self, msg: str, record: Optional[Dict] = None):
        line = f"{time.strftime('%Y-%m-%d %H:%M:%S', time.gmtime())} {msg}"
        print(line, flush=True)
        with open(os.path.join(self.run_dir, "log.txt"), "a") as f:
            f.write(line + "\n")
        if record is not None:
            with open(os.path.join(self.run_dir, "metrics.jsonl"), "a") as f:
                f.write(json.dumps(record) + "\n")

    def reload_config(self):
        """Pick up RELOADABLE keys edited in the config file since the start."""
        if not self.config_path:
            return
        try:
            new = load_config(self.config_path)
            new.update(self.overrides)      # command-line overrides keep winning
        except Exception as e:          # a half-written file: try again next time
            self.log(f"config reload failed: {e}")
            return
        changed = {k: new[k] for k in RELOADABLE if new[k] != self.cfg[k]}
        if changed:
            self.cfg.update(changed)
            from collections import Counter
            self.sched.milestones = Counter(milestones_in_steps(self.cfg))
            self.log(f"config reloaded: {json.dumps(changed)}")

    def save(self):
        save_checkpoint(self.ckpt_path, self.model, self.opt, self.sched, self.step, self.rng,
                        {"wall_used": self.wall_used, "config": self.cfg})
        self.log(f"checkpoint saved at step {self.step}")

    def validate(self):
        if self.val_sets is None:
            self.build_val()
        t0 = time.time()
        rec = {"type": "val", "step": self.step, "wall_used": self.wall_used}
        parts = []
        for name, pairs in self.val_sets.items():
            r = evaluate(self.model, pairs)
            rec[name] = r
            parts.append(f"{name}: RE med {r['RE_median']:.2f} mean {r['RE_mean']:.2f} "
                         f"TE med {r['TE_median']:.3f} R@1/.03 {r['recall_1deg_0.03']:.2f} "
                         f"R@5/.1 {r['recall_5deg_0.1']:.2f} R@15/.3 {r['recall_15deg_0.3']:.2f}")
        rec["val_time_s"] = time.time() - t0
        self.log(f"VAL step {self.step} ({rec['val_time_s']:.0f}s) " + " | ".join(parts), rec)

    def run(self):
        cfg = self.cfg
        if os.path.exists(self.ckpt_path):
            self.step, extra = load_checkpoint(self.ckpt_path, self.model, self.opt, self.sched, self.rng)
            self.wall_used = float(extra.get("wall_used", 0.0))
            # the config may change the schedule between segments: its milestones win
            from collections import Counter
            self.sched.milestones = Counter(milestones_in_steps(cfg))
            self.log(f"resumed from {self.ckpt_path} at step {self.step} (wall used {self.wall_used:.0f}s)")
        else:
            with open(os.path.join(self.run_dir, "config.json"), "w") as f:
                json.dump(cfg, f, indent=2)
            self.log(f"start: config {json.dumps(cfg)}")
        last_ckpt = time.time()
        acc: Dict[str, List[float]] = {}
        t_seg = time.time()
        while self.step < int(cfg["steps"]):
            if os.path.exists(os.path.join(self.run_dir, "STOP")):
                self.log("STOP file found; stopping")
                break
            max_wall = cfg.get("max_wall_s")
            if max_wall is not None and self.wall_used >= float(max_wall):
                self.log(f"wall budget {max_wall}s used; stopping")
                break
            t0 = time.time()
            pair = self.next_pair()
            t1 = time.time()
            rec = self.train_step(pair)
            t2 = time.time()
            self.wall_used += t2 - t0
            rec["data_s"] = t1 - t0
            rec["step_s"] = t2 - t1
            for k, v in rec.items():
                acc.setdefault(k, []).append(v)
            if self.step % int(cfg["log_every"]) == 0:
                m = {k: float(np.mean(v)) for k, v in acc.items()}
                m.update({"type": "train", "step": self.step, "lr": self.opt.param_groups[0]["lr"],
                          "wall_used": self.wall_used, "crop": crop_at(cfg, self.step - 1)})
                self.log(f"step {self.step} loss {m['total']:.4f} (ca {m['ca']:.3f} cc {m['cc']:.3f} "
                         f"gc {m['gc']:.4f}) inl {m['inlier_frac']:.2f} RE {m['RE_train']:.2f} "
                         f"TE {m['TE_train']:.3f} lr {m['lr']:.1e} step {m['step_s']:.2f}s "
                         f"data {m['data_s']:.2f}s skipped {int(sum(acc['skipped']))}", m)
                acc = {}
            if int(cfg["val_every"]) > 0 and self.step % int(cfg["val_every"]) == 0:
                self.validate()
                self.save()
                self.reload_config()
                last_ckpt = time.time()
            elif time.time() - last_ckpt >= float(cfg["ckpt_every_s"]):
                self.save()
                self.reload_config()
                last_ckpt = time.time()
        self.save()
        self.log(f"done at step {self.step}, wall used {self.wall_used:.0f}s")


def main(argv=None):
    ap = argparse.ArgumentParser(description="train PCAM")
    ap.add_argument("--config", default=None)
    ap.add_argument("--run-dir", default=None, help="override the config's run_dir")
    ap.add_argument("--steps", type=int, default=None, help="override the config's steps")
    ap.add_argument("--device", default=None, help="override the config's device (cpu, cuda, cuda:N)")
    ap.add_argument("--max-wall-s", type=float, default=None, help="override the config's max_wall_s")
    ap.add_argument("--validate-only", action="store_true")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    overrides = {k: v for k, v in (("run_dir", args.run_dir), ("steps", args.steps),
                                   ("device", args.device), ("max_wall_s", args.max_wall_s))
                 if v is not None}
    cfg.update(overrides)
    tr = Trainer(cfg, config_path=args.config, overrides=overrides)
    if args.validate_only:
        if os.path.exists(tr.ckpt_path):
            load_checkpoint(tr.ckpt_path, tr.model, tr.opt, tr.sched, tr.rng)
        tr.validate()
        return
    tr.run()


if __name__ == "__main__":
    main()
