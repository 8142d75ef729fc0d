"""Pairs for checking the pipeline and its reliability flag away from the sets it was tuned on:
fresh simulated scenes (a seed and scene indices the training cache never used) and a subset of
`shared/data/train_real` (every 20th BALM LiDAR pair, the NYU depth-frame pairs, the car pair).

    python scripts/check_pairs.py --out /tmp/check [--seed 777] [--rooms 6] [--streets 4]
    target/release/examples/real_pairs tsv:/tmp/check/pairs.tsv [model.safetensors]

Writes one PLY per cloud and `pairs.tsv` (set, name, source path, target path, 16 row-major values
of target_from_source).  Needs open3d (as `pcam_train.simulate` does; CI does not install it).
The train_real pairs were in the training mix of the scan model, so they check the flag, not the
model; the simulated scenes were never seen.
"""
import argparse
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "training"))

from pcam_train import simulate as S  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=777)
    ap.add_argument("--first", type=int, default=500, help="first scene index (the cache uses 0..)")
    ap.add_argument("--rooms", type=int, default=6)
    ap.add_argument("--streets", type=int, default=4)
    ap.add_argument("--per-scene", type=int, default=4)
    ap.add_argument("--data", default=os.path.join(ROOT, "..", "shared", "data"))
    a = ap.parse_args()
    import open3d as o3d

    def write(path, pts):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(pts, np.float64)))
        o3d.io.write_point_cloud(path, pc, write_ascii=False)

    rng = np.random.default_rng(a.seed)
    rows = []
    paths = S.generate(os.path.join(a.out, "scenes"), a.rooms, a.streets, seed=a.seed,
                       first=a.first, skip_existing=True)
    for p in paths:
        sc = S.load_scene(p)
        n = len(sc["clouds"])
        cand = [(i, j, sc["overlap"][i, j]) for i in range(n) for j in range(n)
                if i != j and 0.1 <= sc["overlap"][i, j] <= 0.8
                and min(len(sc["clouds"][i]), len(sc["clouds"][j])) >= 2000]
        if not cand:
            continue
        for k in rng.choice(len(cand), size=min(a.per_scene, len(cand)), replace=False):
            i, j, ov = cand[k]
            name = f"{sc['name']}_{i}_{j}"
            sp, tp = (os.path.join(a.out, f"{name}_{w}.ply") for w in ("s", "t"))
            write(sp, sc["clouds"][i])
            write(tp, sc["clouds"][j])
            rows.append((f"sim_{sc['kind']}", f"{name}(ov{ov:.2f})", sp, tp,
                         S.relative_pose(sc["poses"], i, j)))
    tr = os.path.join(a.data, "train_real")
    lines = open(os.path.join(tr, "pairs.tsv")).read().splitlines()
    head = lines[0].split("\t")
    for k, r in enumerate(dict(zip(head, l.split("\t"))) for l in lines[1:] if l.strip()):
        ds = r["dataset"]
        if (ds.startswith("balm") and k % 20 != 0) or r["gt_kind"] == "icp_ours":
            continue
        T = np.array([float(x) for x in r["T_src_to_tgt_rowmajor_16"].split()]).reshape(4, 4)
        rows.append((f"train_real_{ds.split('_')[0]}", f"{r['src']}->{r['tgt']}",
                     os.path.join(tr, r["src"]), os.path.join(tr, r["tgt"]), T))
    with open(os.path.join(a.out, "pairs.tsv"), "w") as f:
        for s, n, sp, tp, T in rows:
            f.write("\t".join([s, n, sp, tp, " ".join(f"{v:.9g}" for v in T.ravel())]) + "\n")
    print(f"{len(rows)} pairs in {os.path.join(a.out, 'pairs.tsv')}")


if __name__ == "__main__":
    main()
