"""Time full PCAM training steps on CPU (forward both directions, the §10 losses, backward, AdamW).

    python -m pcam_train.bench_step [--points 768] [--steps 7] [--threads 1] [--literal]

Uses the full six-encoder PoseEstimator on a ModelNet-style pair (N = M = --points) from
:mod:`pcam_train.data`, exactly as :mod:`pcam_train.train` runs it, and prints every step's time,
the median and steps/s.  ``--literal`` times the literal (eval-path) layer code instead of the
fast training path.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from . import data as D
from . import model as M
from .losses import pcam_losses


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=768)
    ap.add_argument("--steps", type=int, default=7)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--literal", action="store_true", help="time the literal layer code")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bf16", action="store_true", help="bf16 autocast of the forward (AMX/AVX-512 bf16)")
    ap.add_argument("--profile", action="store_true", help="print torch.profiler's top operators")
    ap.add_argument("--compile", action="store_true",
                    help="torch.compile the kernel-weight MLP (model.compile_kernel_weights)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    M.set_fast_training(not args.literal)
    M.compile_kernel_weights(args.compile)
    rng = np.random.default_rng(args.seed)
    v, t = D.procedural_mesh("union", rng)
    pts = D.normalize_unit_sphere(D.sample_surface(v, t, max(1024, args.points), rng))
    pair = D.prepare(D.modelnet_pair(pts, rng, num_crop=args.points if args.points < len(pts) else len(pts)))
    P = torch.from_numpy(pair["P"]).t().unsqueeze(0).contiguous()
    Q = torch.from_numpy(pair["Q"]).t().unsqueeze(0).contiguous()
    nP = torch.from_numpy(pair["nbr_P"]).unsqueeze(0)
    nQ = torch.from_numpy(pair["nbr_Q"]).unsqueeze(0)
    R, tt = torch.from_numpy(pair["R"]), torch.from_numpy(pair["t"])
    gi, gj = torch.from_numpy(pair["gt_i"]), torch.from_numpy(pair["gt_j"])
    model = M.PoseEstimator().train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-3)
    times, fwd = [], []
    for s in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
            out = model(P, Q, nP, nQ, both_directions=True)
            L = pcam_losses(out, P[0].t(), Q[0].t(), R, tt, gi, gj, 0.06)
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        L["total"].backward()
        opt.step()
        t2 = time.perf_counter()
        if s >= args.warmup:
            times.append(t2 - t0)
            fwd.append(t1 - t0)
        print(f"step {s}{' (warm-up)' if s < args.warmup else ''}: {t2 - t0:.3f} s "
              f"(forward+loss {t1 - t0:.3f} s) loss {float(L['total']):.3f}", flush=True)
    if args.profile:
        from torch.profiler import ProfilerActivity, profile
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
                out = model(P, Q, nP, nQ, both_directions=True)
                L = pcam_losses(out, P[0].t(), Q[0].t(), R, tt, gi, gj, 0.06)
            opt.zero_grad(set_to_none=True)
            L["total"].backward()
            opt.step()
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))
    med = statistics.median(times)
    print(f"N = M = {args.points}, threads {args.threads}, {'literal' if args.literal else 'fast'} path: "
          f"median step {med:.3f} s (forward+loss {statistics.median(fwd):.3f} s), "
          f"{1.0 / med:.3f} steps/s, min {min(times):.3f} s")


if __name__ == "__main__":
    main()
