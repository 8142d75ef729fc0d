"""Cycle consistency: the precision of registration methods without trusting the ground truth.

For a triplet of scans (a, b, c) whose three pairs overlap, each method registers a -> b, b -> c
and c -> a independently; the loop T_ac . T_cb . T_ba is the identity for exact poses, and its
rotation angle and translation are the method's errors around the loop. A trajectory's poses (an
odometry or bundle adjustment, as BALM's) can be off by as much as the methods differ: on BALM,
an ICP started from the ground truth moves it by 0.14 deg / 4.3 cm at the median
(`shared/data/train_real/MANIFEST.md`). The loop is blind to errors that cancel around it; the
median over many loops is not.

    python scripts/cycle_consistency.py make --out DIR [--dataset balm_realworld] [--triplets 16]
    target/release/pcam batch DIR/batch.tsv --out-dir DIR/pcam
    python scripts/fpfh_pairs.py DIR/pairs.tsv --out DIR/fpfh.tsv
    python scripts/cycle_consistency.py score DIR --pcam DIR/pcam --fpfh DIR/fpfh.tsv

`make` writes `pairs.tsv` (the `real_pairs tsv:` / `fpfh_pairs.py` format) and `batch.tsv` (the
`pcam batch` format) for the triplets; `score` prints, per method, the median loop errors over the
triplets every method got right (each pair within 15 deg / 0.3 m of the ground truth), and the
median ground-truth errors of the same pairs.
"""
import argparse
import csv
import json
import os
import sys
from itertools import combinations
from statistics import median

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "scripts"))

from fpfh_pairs import rotation_error_deg  # noqa: E402

MAX_RE_DEG, MAX_TE = 15.0, 0.3


def read_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f, delimiter="\t"))


def matrix16(text):
    return np.array([float(v) for v in text.split()]).reshape(4, 4)


def pair_name(a, b):
    return f"{os.path.splitext(os.path.basename(a))[0]}_to_{os.path.splitext(os.path.basename(b))[0]}"


def make(args):
    tr = os.path.join(args.data, "train_real")
    world = {r["cloud"]: matrix16(r["T_world_from_cloud_rowmajor_16"])
             for r in read_rows(os.path.join(tr, "poses.tsv")) if r["dataset"] == args.dataset}
    overlap = {}
    for r in read_rows(os.path.join(tr, "pairs.tsv")):
        if r["dataset"] == args.dataset and float(r["frac_src_within_X"]) >= args.min_overlap:
            overlap[frozenset((r["src"], r["tgt"]))] = True
    clouds = sorted({c for k in overlap for c in k})
    triangles = [t for t in combinations(clouds, 3)
                 if all(frozenset(e) in overlap for e in combinations(t, 2))]
    rng = np.random.default_rng(args.seed)
    chosen = [triangles[i] for i in sorted(rng.choice(len(triangles), size=min(args.triplets,
                                                                            len(triangles)),
                                                       replace=False))]
    os.makedirs(args.out, exist_ok=True)
    rows = []
    for a, b, c in chosen:
        for s, t in ((a, b), (b, c), (c, a)):
            gt = np.linalg.inv(world[t]) @ world[s]
            rows.append((pair_name(s, t), os.path.join(tr, s), os.path.join(tr, t), gt))
    with open(os.path.join(args.out, "pairs.tsv"), "w") as f:
        for name, s, t, gt in rows:
            f.write("\t".join(["cycle_" + args.dataset, name, s, t,
                               " ".join(f"{v:.9g}" for v in gt.ravel())]) + "\n")
    with open(os.path.join(args.out, "batch.tsv"), "w") as f:
        f.write("name\tsource\ttarget\tgt\n")
        for name, s, t, gt in rows:
            f.write("\t".join([name, s, t, " ".join(f"{v:.9g}" for v in gt.ravel())]) + "\n")
    with open(os.path.join(args.out, "triplets.json"), "w") as f:
        json.dump([[pair_name(a, b), pair_name(b, c), pair_name(c, a)] for a, b, c in chosen], f)
    print(f"{len(chosen)} of {len(triangles)} triplets ({len(rows)} pairs) in {args.out}")


def loop_error(poses):
    """Rotation (deg) and translation of T_ac . T_cb . T_ba, with poses = [T_ba, T_cb, T_ac]."""
    e = poses[2] @ poses[1] @ poses[0]
    return rotation_error_deg(e[:3, :3], np.eye(3)), float(np.linalg.norm(e[:3, 3]))


def score(args):
    triplets = json.load(open(os.path.join(args.dir, "triplets.json")))
    gt = {r[1]: matrix16(r[4]) for r in (line.rstrip("\n").split("\t")
                                         for line in open(os.path.join(args.dir, "pairs.tsv")))}
    methods = {}
    if args.pcam:
        methods["pcam"] = {n: np.array(json.load(open(os.path.join(args.pcam, f"{n}.json")))
                                       ["target_from_source"])
                           for n in gt if os.path.exists(os.path.join(args.pcam, f"{n}.json"))}
    if args.fpfh:
        methods["FPFH + RANSAC + ICP"] = {r["name"]: matrix16(r["T_est_rowmajor_16"])
                                          for r in read_rows(args.fpfh)}

    def right(T, n):
        return (rotation_error_deg(T[:3, :3], gt[n][:3, :3]) < MAX_RE_DEG
                and np.linalg.norm(T[:3, 3] - gt[n][:3, 3]) < MAX_TE)

    both = [t for t in triplets
            if all(n in est and right(est[n], n) for est in methods.values() for n in t)]
    print(f"{len(both)} of {len(triplets)} triplets right for every method")
    print("method | loop RE deg | loop TE m | GT RE deg | GT TE m (medians; the GT's own loop is 0)")
    for name, est in methods.items():
        loops = [loop_error([est[n] for n in t]) for t in both]
        pairs = [n for t in both for n in t]
        re = [rotation_error_deg(est[n][:3, :3], gt[n][:3, :3]) for n in pairs]
        te = [float(np.linalg.norm(est[n][:3, 3] - gt[n][:3, 3])) for n in pairs]
        if loops:
            print(f"{name} | {median(l[0] for l in loops):.4f} | {median(l[1] for l in loops):.4f}"
                  f" | {median(re):.4f} | {median(te):.4f}")
        ok = sum(right(est[n], n) for t in triplets for n in t if n in est)
        print(f"  {name}: {ok} of {3 * len(triplets)} pairs right")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    m = sub.add_parser("make", help="write the triplets' pair lists")
    m.add_argument("--out", required=True)
    m.add_argument("--data", default=os.path.join(ROOT, "..", "shared", "data"))
    m.add_argument("--dataset", default="balm_realworld")
    m.add_argument("--triplets", type=int, default=16)
    m.add_argument("--min-overlap", type=float, default=0.5,
                   help="frac_src_within_X of every pair of a triplet (either direction)")
    m.add_argument("--seed", type=int, default=0)
    s = sub.add_parser("score", help="loop errors of the methods' results")
    s.add_argument("dir")
    s.add_argument("--pcam", help="the `pcam batch` output folder")
    s.add_argument("--fpfh", help="fpfh_pairs.py results TSV")
    a = ap.parse_args()
    make(a) if a.command == "make" else score(a)


if __name__ == "__main__":
    main()
