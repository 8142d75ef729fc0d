"""Time the torch twin of the network against the Rust engine on the same pair, the same N and
the same thread count, in one run on one machine (issue #3).

    python scripts/compare_torch.py --n 4096 --threads 2 --repeats 3

The torch side is `training/pcam_train/model.py` (eval mode, no grad, the bundled model's weights);
it is the released network's computation, so its time and memory are those of the original code
up to the kNN backend. The Rust side is `target/release/examples/scaling` (built with
`cargo build --release --example scaling`). Both do kNN, the network, the confidence and the
Procrustes on the demo pair sampled to N points; the printed ratio is torch / Rust (medians).
"""
import argparse
import os
import re
import resource
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "training"))


def read_ply_xyz(path):
    import numpy as np
    with open(path, "rb") as f:
        header = b""
        while not header.endswith(b"end_header\n"):
            header += f.readline()
        n = int(re.search(rb"element vertex (\d+)", header).group(1))
        return np.frombuffer(f.read(12 * n), dtype="<f4").reshape(n, 3).copy()


def time_torch(n, threads, repeats):
    import numpy as np
    import torch
    from pcam_train.model import PoseEstimator, knn
    from pcam_train.convert import load_checkpoint

    torch.set_num_threads(threads)
    demo = os.path.join(ROOT, "data", "demo")
    rng = np.random.default_rng(0)
    p = read_ply_xyz(os.path.join(demo, "bun000.ply"))
    q = read_ply_xyz(os.path.join(demo, "bun045.ply"))
    p = p[rng.permutation(len(p))[:n]]
    q = q[rng.permutation(len(q))[:n]]
    model = PoseEstimator(nb_encoders=6, sparse=False)
    model.load_state_dict(load_checkpoint(os.path.join(ROOT, "models", "pcam-default.safetensors")), strict=True)
    model.eval()
    times = []
    with torch.no_grad():
        for _ in range(repeats):
            t0 = time.perf_counter()
            pt, qt = torch.from_numpy(p), torch.from_numpy(q)
            nbr_p, nbr_q = knn(pt), knn(qt)
            model(pt.T.unsqueeze(0), qt.T.unsqueeze(0), nbr_p.unsqueeze(0), nbr_q.unsqueeze(0),
                  both_directions=False)
            times.append(time.perf_counter() - t0)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return statistics.median(times), peak_mb


def time_rust(n, threads, repeats):
    exe = os.path.join(ROOT, "target", "release", "examples", "scaling")
    if not os.path.exists(exe):
        subprocess.run(["cargo", "build", "--release", "--example", "scaling"], cwd=ROOT, check=True)
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
    out = subprocess.run(["/usr/bin/time", "-f", "PEAK_KB %M", exe, str(n), str(repeats)],
                         cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    text = out.stdout + out.stderr
    median = float(re.search(r"median ([0-9.]+) s", text).group(1))
    peak_mb = int(re.search(r"PEAK_KB (\d+)", text).group(1)) / 1024
    return median, peak_mb


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=4096)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    rust, rust_mb = time_rust(args.n, args.threads, args.repeats)
    print(f"rust  N=M={args.n} threads={args.threads}: median {rust:.3f} s, peak RSS {rust_mb:.0f} MB", flush=True)
    torch_s, torch_mb = time_torch(args.n, args.threads, args.repeats)
    print(f"torch N=M={args.n} threads={args.threads}: median {torch_s:.3f} s, peak RSS {torch_mb:.0f} MB")
    print(f"ratio torch / rust: {torch_s / rust:.1f}x time, {torch_mb / rust_mb:.1f}x memory")


if __name__ == "__main__":
    main()
