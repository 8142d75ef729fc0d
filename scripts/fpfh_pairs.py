"""Open3D FPFH + RANSAC + ICP on pair lists and on the real sets of `examples/real_pairs.rs`, one
TSV row per pair, so that a pipeline change can be judged beside it (`scripts/compare_runs.py`).

    python scripts/fpfh_pairs.py [all|3dmatch|3dlomatch|bunny|lidar|PAIRS.tsv ...] [--out results.tsv]
                                 [--threads 2] [--write-tsv DIR/pairs.tsv [--write-only]]
                                 [--recipe SET=bunny|indoor|lidar ...] [--data ../shared/data]

Inputs, any number, in order:
* a named real set, built exactly as `real_pairs`'s `fn pairs` builds it (same pairs, same names,
  same order): ``3dmatch`` / ``3dlomatch`` (shared/data/3dmatch/pairs.tsv by its benchmark column),
  ``bunny`` (shared/data/stanford_bunny/pairs.tsv with frac_src_within_2mm ≥ 0.3, raw range scans),
  ``lidar`` (the koide pair with the target turned 0°, 90° and 180° about z, names ``yaw 0`` /
  ``yaw 90`` / ``yaw 180``), or ``all`` (those four in `real_pairs all`'s order); ``bunny_turned``:
  the ``bunny`` pairs with both clouds turned by seeded random rotations of any size (pair k's
  from numpy's generator seeded k; the ground truth follows; names ``SRC->TGT turned``; not in
  ``all``: write it with ``--write-tsv`` for `real_pairs tsv:FILE`);
* a pairs TSV as `scripts/check_pairs.py` writes it and `real_pairs tsv:FILE` reads it: set, name,
  source path, target path, 16 row-major values of target_from_source; no header.

The recipe is `scripts/accuracy_report.py`'s "FPFH + RANSAC + ICP" (the functions live here and that
script imports them): voxel downsampling at v, normals at 2v, FPFH at 5v, RANSAC on feature matches
(distance 1.5v, edge-length and distance checkers, 100k iterations, confidence 0.999, seeded with the
pair's index in its set), then point-to-point ICP on the full clouds. v and the ICP distance per set
are accuracy_report's: ``bunny`` 3 mm / 3 mm, ``indoor`` (3dmatch, 3dlomatch) 5 cm / 5 cm, ``lidar``
30 cm / 60 cm. The check sets get the recipe of their kind (sim_indoor and the NYU / PCL room frames:
indoor; sim_outdoor, BALM LiDAR and the car pair: lidar); an unknown set gets one from its clouds'
extent, or ``--recipe SET=NAME``.

Each pair is timed in-process from the clouds in memory to the ICP result (downsampling, normals,
features, RANSAC, ICP). Success as in `real_pairs`: RE < 15° and TE < 0.3 m, bunny RE < 5° and
TE < 1 cm. Output columns: list (``real`` or the pairs file's absolute path: the check lists share
set and pair names), set, name, re_deg, te, seconds, success (1/0), T_est_rowmajor_16.

``--write-tsv DIR/pairs.tsv`` also writes the named sets of the command line as a pairs TSV (the
clouds as PLY files in DIR: copies of the shared files, the turned LiDAR targets as float64), so that
`target/release/examples/real_pairs tsv:DIR/pairs.tsv` runs the very same pairs; ``--write-only``
stops there.

Needs open3d and numpy only. ``--threads`` sets OMP_NUM_THREADS before Open3D is loaded.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import time
from typing import Dict, List, NamedTuple, Optional

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_DATA = os.path.join(ROOT, "..", "shared", "data")


def _threads_from_argv(argv: List[str]) -> Optional[str]:
    for k, a in enumerate(argv):
        if a == "--threads" and k + 1 < len(argv):
            return argv[k + 1]
        if a.startswith("--threads="):
            return a.split("=", 1)[1]
    return None


if __name__ == "__main__":
    # OpenMP reads its thread count once, when Open3D is loaded.
    os.environ["OMP_NUM_THREADS"] = _threads_from_argv(sys.argv[1:]) or os.environ.get("OMP_NUM_THREADS", "2")

import open3d as o3d  # noqa: E402

REG = o3d.pipelines.registration


# ----------------------------------------------------------------------------------------------
# the recipe (shared with scripts/accuracy_report.py)
# ----------------------------------------------------------------------------------------------


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    c = (np.trace(R_est.T @ R_gt) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def to_o3d(points: np.ndarray) -> "o3d.geometry.PointCloud":
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64))
    return pc


def fpfh(pc, voxel: float):
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel, max_nn=30))
    return REG.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100))


def fpfh_ransac(P, Q, prm, seed: int) -> np.ndarray:
    """Open3D's global registration recipe: FPFH (normal radius 2v, feature radius 5v), RANSAC on
    feature matches (distance 1.5v, edge-length 0.9 and distance checkers, 100k iterations,
    confidence 0.999)."""
    v = prm["feature_voxel"]
    src, tgt = to_o3d(P), to_o3d(Q)
    if prm.get("downsample"):
        src, tgt = src.voxel_down_sample(v), tgt.voxel_down_sample(v)
    fs, ft = fpfh(src, v), fpfh(tgt, v)
    dist = 1.5 * v
    o3d.utility.random.seed(seed)
    result = REG.registration_ransac_based_on_feature_matching(
        src, tgt, fs, ft, True, dist,
        REG.TransformationEstimationPointToPoint(False), 3,
        [REG.CorrespondenceCheckerBasedOnEdgeLength(0.9), REG.CorrespondenceCheckerBasedOnDistance(dist)],
        REG.RANSACConvergenceCriteria(100000, 0.999))
    return np.asarray(result.transformation)


def o3d_icp(P, Q, init: np.ndarray, distance: float) -> np.ndarray:
    result = REG.registration_icp(to_o3d(P), to_o3d(Q), distance, init,
                                  REG.TransformationEstimationPointToPoint(),
                                  REG.ICPConvergenceCriteria(max_iteration=100))
    return np.asarray(result.transformation)


def fpfh_ransac_icp(P, Q, prm, seed: int) -> np.ndarray:
    """accuracy_report's "FPFH + RANSAC + ICP"."""
    return o3d_icp(P, Q, fpfh_ransac(P, Q, prm, seed), prm["icp_distance"])


# accuracy_report.py's parameters of the scan sets (feature_voxel, downsample, icp_distance).
RECIPES: Dict[str, Dict] = {
    "bunny": dict(feature_voxel=0.003, downsample=True, icp_distance=0.003),
    "indoor": dict(feature_voxel=0.05, downsample=True, icp_distance=0.05),
    "lidar": dict(feature_voxel=0.3, downsample=True, icp_distance=0.6),
}
SET_RECIPE = {
    "bunny": "bunny", "bunny_rotated": "bunny",
    "3dmatch": "indoor", "3dlomatch": "indoor",
    "lidar": "lidar", "lidar_yaw90": "lidar", "lidar_yaw180": "lidar",
    # scripts/check_pairs.py's sets
    "sim_indoor": "indoor", "sim_outdoor": "lidar",
    "train_real_balm": "lidar", "train_real_libpointmatcher": "lidar",
    "train_real_nyu": "indoor", "train_real_pcl": "indoor",
}


def recipe_for(set_name: str, P: np.ndarray, Q: np.ndarray, overrides: Dict[str, str]) -> str:
    if set_name in overrides:
        return overrides[set_name]
    if set_name in SET_RECIPE:
        return SET_RECIPE[set_name]
    # Unknown set: by the clouds' extent (the 90 % range of the larger one).
    ext = max(float(np.max(np.percentile(X, 95, axis=0) - np.percentile(X, 5, axis=0))) for X in (P, Q))
    return "bunny" if ext < 1.0 else "indoor" if ext < 15.0 else "lidar"


def thresholds(set_name: str):
    """real_pairs.rs: bunny 5° / 1 cm, every other set 15° / 0.3 m."""
    return (5.0, 0.01) if set_name == "bunny" else (15.0, 0.3)


# ----------------------------------------------------------------------------------------------
# pairs
# ----------------------------------------------------------------------------------------------


class Pair(NamedTuple):
    list: str
    set: str
    name: str
    source: np.ndarray
    target: np.ndarray
    gt: np.ndarray  # 4x4 target_from_source
    source_path: str  # the file it came from ("" if made here)
    target_path: str


def read_cloud(path: str) -> np.ndarray:
    pc = o3d.io.read_point_cloud(path)
    pts = np.asarray(pc.points, dtype=np.float64)
    if len(pts) == 0:
        raise ValueError(f"{path}: no points read")
    return pts


def matrix16(text: str) -> np.ndarray:
    v = [float(x) for x in text.split()]
    if len(v) != 16:
        raise ValueError(f"expected 16 numbers, got {len(v)}")
    return np.array(v).reshape(4, 4)


def read_tsv(path: str) -> List[Dict[str, str]]:
    lines = open(path).read().splitlines()
    head = lines[0].split("\t")
    return [dict(zip(head, l.split("\t"))) for l in lines[1:] if l.strip()]


def pairs_file(path: str) -> List[Pair]:
    """`real_pairs tsv:FILE`: set, name, source, target, 16 values; paths as given (from the cwd)."""
    out = []
    tag = os.path.abspath(path)
    for line in open(path).read().splitlines():
        if not line.strip():
            continue
        f = line.split("\t")
        if len(f) < 5:
            raise ValueError(f"{path}: a line with {len(f)} fields, 5 needed: {line[:80]!r}")
        out.append(Pair(tag, f[0], f[1], read_cloud(f[2]), read_cloud(f[3]), matrix16(f[4]), f[2], f[3]))
    return out


def rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform over the rotations: a normalised Gaussian quaternion."""
    w, x, y, z = rng.standard_normal(4)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def turned_pairs(pairs: List[Pair]) -> List[Pair]:
    """Both clouds of each pair turned (pair k's rotations from a generator seeded k): with
    P' = A P and Q' = B Q, target_from_source becomes B T A⁻¹."""
    out = []
    for k, p in enumerate(pairs):
        rng = np.random.default_rng(k)
        A, B = np.eye(4), np.eye(4)
        A[:3, :3], B[:3, :3] = random_rotation(rng), random_rotation(rng)
        out.append(Pair(p.list, p.set, f"{p.name} turned", p.source @ A[:3, :3].T, p.target @ B[:3, :3].T,
                        B @ p.gt @ A.T, "", ""))
    return out


def named_pairs(data: str, which: str) -> List[Pair]:
    """`real_pairs.rs`'s `fn pairs` for a named set (3dmatch, 3dlomatch, bunny, lidar or all), or
    ``bunny_turned``."""
    if which == "bunny_turned":
        return turned_pairs(named_pairs(data, "bunny"))
    out: List[Pair] = []
    if which in ("3dmatch", "3dlomatch", "all"):
        root = os.path.join(data, "3dmatch")
        for r in read_tsv(os.path.join(root, "pairs.tsv")):
            s = "3dmatch" if r["benchmark"] == "3DMatch" else "3dlomatch"
            if which not in ("all", s):
                continue
            frag = os.path.join(root, "fragments", r["scene"])
            sp, tp = (os.path.join(frag, n + ".ply") for n in (r["src"], r["tgt"]))
            out.append(Pair("real", s, f"{r['src']}->{r['tgt']}", read_cloud(sp), read_cloud(tp),
                            matrix16(r["T_src_to_tgt_rowmajor_16"]), sp, tp))
    if which in ("bunny", "all"):
        root = os.path.join(data, "stanford_bunny")
        for r in read_tsv(os.path.join(root, "pairs.tsv")):
            try:
                overlap = float(r["frac_src_within_2mm"])
            except ValueError:
                overlap = 0.0
            if overlap < 0.3:
                continue
            sp, tp = (os.path.join(root, "range_scans", n + ".ply") for n in (r["src"], r["tgt"]))
            out.append(Pair("real", "bunny", f"{r['src']}->{r['tgt']}", read_cloud(sp), read_cloud(tp),
                            matrix16(r["T_src_to_tgt_rowmajor_16"]), sp, tp))
    if which in ("lidar", "all"):
        root = os.path.join(data, "lidar_pair_koide")
        gt = matrix16(open(os.path.join(root, "T_target_source.txt")).read())
        sp, tp = os.path.join(root, "source.ply"), os.path.join(root, "target.ply")
        P, Q = read_cloud(sp), read_cloud(tp)
        for yaw in (0, 90, 180):
            # the target turned about z; the ground truth follows
            Y = rot_z(float(yaw))
            M = np.eye(4)
            M[:3, :3] = Y
            out.append(Pair("real", "lidar", f"yaw {yaw}", P, Q @ Y.T, M @ gt, sp, tp if yaw == 0 else ""))
    if which not in ("3dmatch", "3dlomatch", "bunny", "lidar", "all"):
        raise ValueError(f"unknown set {which!r} (3dmatch, 3dlomatch, bunny, lidar, all, bunny_turned or a .tsv file)")
    return out


def write_ply(path: str, pts: np.ndarray) -> None:
    """Binary little-endian PLY, float64 x y z (what real_pairs computes in for the turned cloud)."""
    pts = np.ascontiguousarray(pts, dtype="<f8")
    with open(path, "wb") as f:
        f.write((f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\n"
                 "property double x\nproperty double y\nproperty double z\nend_header\n").encode())
        f.write(pts.tobytes())


def write_pairs_tsv(path: str, pairs: List[Pair]) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)

    def place(src_path: str, pts: np.ndarray, stem: str) -> str:
        safe = "".join(c if c.isalnum() or c in "._-" else "_" for c in stem)
        dst = os.path.join(folder, safe + ".ply")
        if src_path:
            if not os.path.exists(dst) or os.path.getsize(dst) != os.path.getsize(src_path):
                shutil.copyfile(src_path, dst)
        else:
            write_ply(dst, pts)
        return dst

    with open(path, "w") as f:
        for p in pairs:
            sstem = (f"{p.set}_{os.path.splitext(os.path.basename(p.source_path))[0]}" if p.source_path
                     else f"{p.set}_{p.name}_source")
            tstem = (f"{p.set}_{os.path.splitext(os.path.basename(p.target_path))[0]}" if p.target_path
                     else f"{p.set}_{p.name}_target")
            sp = place(p.source_path, p.source, sstem)
            tp = place(p.target_path, p.target, tstem)
            f.write("\t".join([p.set, p.name, sp, tp, " ".join(f"{v:.17g}" for v in p.gt.ravel())]) + "\n")
    print(f"{len(pairs)} pairs in {path}", file=sys.stderr)


# ----------------------------------------------------------------------------------------------
# run
# ----------------------------------------------------------------------------------------------

HEADER = ["list", "set", "name", "re_deg", "te", "seconds", "success", "T_est_rowmajor_16"]


def run_pair(p: Pair, seed: int, overrides: Dict[str, str]) -> Dict:
    recipe = recipe_for(p.set, p.source, p.target, overrides)
    t0 = time.perf_counter()
    T = fpfh_ransac_icp(p.source, p.target, RECIPES[recipe], seed)
    secs = time.perf_counter() - t0
    re = rotation_error_deg(T[:3, :3], p.gt[:3, :3])
    te = float(np.linalg.norm(T[:3, 3] - p.gt[:3, 3]))
    max_re, max_te = thresholds(p.set)
    return dict(list=p.list, set=p.set, name=p.name, re_deg=re, te=te, seconds=secs,
                success=int(re < max_re and te < max_te), T=T, recipe=recipe)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("inputs", nargs="+",
                    help="all, 3dmatch, 3dlomatch, bunny, lidar, bunny_turned, or a pairs .tsv")
    ap.add_argument("--out", default=None, help="results TSV (default: standard output)")
    ap.add_argument("--threads", type=int, default=2, help="OpenMP threads (set before Open3D loads)")
    ap.add_argument("--data", default=DEFAULT_DATA, help="shared/data (default: ../shared/data)")
    ap.add_argument("--recipe", action="append", default=[], metavar="SET=NAME",
                    help=f"the recipe of a set ({', '.join(RECIPES)})")
    ap.add_argument("--write-tsv", default=None, metavar="PATH",
                    help="also write the named sets as a pairs TSV (PLYs beside it) for real_pairs tsv:PATH")
    ap.add_argument("--write-only", action="store_true", help="with --write-tsv: run nothing")
    args = ap.parse_args(argv)
    overrides = {}
    for r in args.recipe:
        s, _, name = r.partition("=")
        if name not in RECIPES:
            ap.error(f"--recipe {r}: the recipe is one of {', '.join(RECIPES)}")
        overrides[s] = name

    groups = []
    for inp in args.inputs:
        if inp.endswith(".tsv") or os.path.isfile(inp):
            groups.append(pairs_file(inp))
        else:
            groups.append(named_pairs(args.data, inp))
    if args.write_tsv:
        named = [p for g in groups for p in g if p.list == "real"]
        write_pairs_tsv(args.write_tsv, named)
        if args.write_only:
            return

    print(f"open3d {o3d.__version__}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}", file=sys.stderr)
    out = open(args.out, "w") if args.out else sys.stdout
    out.write("\t".join(HEADER) + "\n")
    tally: Dict[tuple, List] = {}
    for group in groups:
        index: Dict[str, int] = {}
        for p in group:
            k = index.get(p.set, 0)  # the RANSAC seed: the pair's index in its set, as accuracy_report
            index[p.set] = k + 1
            r = run_pair(p, k, overrides)
            out.write("\t".join([r["list"], r["set"], r["name"], f"{r['re_deg']:.4f}", f"{r['te']:.5f}",
                                 f"{r['seconds']:.4f}", str(r["success"]),
                                 " ".join(f"{v:.9g}" for v in r["T"].ravel())]) + "\n")
            out.flush()
            print(f"{r['set']:12s} {r['name'][:48]:48s} {'ok  ' if r['success'] else 'FAIL'} RE {r['re_deg']:7.2f} "
                  f"TE {r['te']:7.3f} {r['seconds']:6.2f} s ({r['recipe']})", file=sys.stderr, flush=True)
            t = tally.setdefault((r["list"], r["set"]), [0, 0, []])
            t[0] += r["success"]
            t[1] += 1
            t[2].append(r["seconds"])
    if args.out:
        out.close()
    for (lst, s), (ok, n, secs) in tally.items():
        print(f"{os.path.basename(os.path.dirname(lst)) or lst}/{s}: {ok}/{n} ok, median {np.median(secs):.2f} s/pair",
              file=sys.stderr)


if __name__ == "__main__":
    main()
