"""Accuracy report: the bundled PCAM model (Rust engine, through the `pcam` Python package) against
Open3D FPFH + RANSAC (+ ICP) and ICP alone from identity, on the same pairs.

    python scripts/accuracy_report.py [--count 40] [--model models/pcam-default.safetensors]
                                      [--json results.json] [--markdown table.md] [--sets ...]

Needs, in one environment: the `pcam` package (`pip install .` or the maturin wheel), `open3d`
(Debian also needs `libusb-1.0-0` for it), and the training requirements (torch, numpy: the
pairs are drawn by `training/pcam_train/data.py`, seeded, so every run sees the same pairs).

Sets (nothing in them was used for training, see models/pcam-default.md):
* ``procedural`` / ``procedural_noise``: PRNet-protocol partial pairs (768 of 1024 points, angles
  U[0°,45°] per axis, t in ±0.5, unit sphere) of the held-out procedural categories torus, gear,
  tube; ``_noise`` adds clip(0.01·N(0,1), ±0.05).
* ``meshes`` / ``meshes_noise``: the same protocol on the held-out ModelNet test meshes and the
  classic test models of shared/data/objects.
* ``bunny``: the true Stanford bunny scan pairs with overlap ≥ 30 % (shared/data/stanford_bunny).
* ``3dmatch``, ``3dlomatch``: the redkitchen pairs of shared/data/3dmatch/pairs.tsv.
* ``bunny_rotated``: the ``bunny`` pairs with both clouds turned by seeded random rotations of any
  size (the ground truth follows).
* ``lidar``, ``lidar_yaw90``, ``lidar_yaw180``: the rotating-LiDAR pair of shared/data/lidar_pair_koide,
  as given and with the target turned 90° / 180° about z.

Methods: ``PCAM defaults`` is ``pcam.register(P, Q)`` with no option at all (what ``pcam register
a.ply b.ply`` runs: the model file's input convention, the rotation search, RANSAC on the confident
matches, point-to-plane ICP at a distance from the sampling density); its records carry the
reliability verdict, so the report also says how well that flag separates right from wrong poses.
``PCAM defaults without search or ICP`` is the same with ``rotation_search="none", refine="none"``:
one network pass and its weighted Procrustes. The other PCAM rows apply the convention by hand, as
before (``PCAM``: the rotation search without ICP).

Metrics: PRNet's RMSE and MAE of the Euler angles (zyx, degrees) and of the translation vector
components; relative rotation error RE (geodesic, degrees) and translation error TE; recall at
(1°, 0.03) for the ModelNet-style sets and at (15°, 0.3 m) for the scan sets.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Callable, Dict, List

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "training"))

sys.path.insert(0, os.path.join(ROOT, "scripts"))

import open3d as o3d  # noqa: E402,F401
import pcam  # noqa: E402
from fpfh_pairs import REG, fpfh, fpfh_ransac, o3d_icp, rotation_error_deg, to_o3d  # noqa: E402,F401
from pcam_train import data as D  # noqa: E402

SEED = 777


# ----------------------------------------------------------------------------------------------
# metrics
# ----------------------------------------------------------------------------------------------


def euler_zyx_deg(R: np.ndarray) -> np.ndarray:
    """(z, y, x) angles of R = Rx(x)·Ry(y)·Rz(z) in degrees (scipy's 'zyx', PRNet's convention)."""
    y = math.asin(max(-1.0, min(1.0, R[0, 2])))
    z = math.atan2(-R[0, 1], R[0, 0])
    x = math.atan2(-R[1, 2], R[2, 2])
    return np.degrees([z, y, x])


def summarise(records: List[Dict], thresholds) -> Dict[str, float]:
    re = np.array([r["re"] for r in records])
    te = np.array([r["te"] for r in records])
    de = np.array([r["euler_err"] for r in records])
    dt = np.array([r["t_err"] for r in records])
    out = {
        "n": len(records),
        "rmse_r": float(np.sqrt((de ** 2).mean())),
        "mae_r": float(np.abs(de).mean()),
        "rmse_t": float(np.sqrt((dt ** 2).mean())),
        "mae_t": float(np.abs(dt).mean()),
        "re_median": float(np.median(re)),
        "te_median": float(np.median(te)),
        "seconds_per_pair": float(np.mean([r["seconds"] for r in records])),
    }
    for (tr, tt) in thresholds:
        out[f"recall@{tr:g}/{tt:g}"] = float(np.mean((re < tr) & (te < tt)))
    out["seconds_median"] = float(np.median([r["seconds"] for r in records]))
    if records and all("reliable" in r for r in records):
        # the flag against the set's first success criterion
        tr, tt = thresholds[0]
        ok = (re < tr) & (te < tt)
        flag = np.array([bool(r["reliable"]) for r in records])
        out["wrong_passed"] = int((~ok & flag).sum())
        out["wrong_total"] = int((~ok).sum())
        out["right_flagged"] = int((ok & ~flag).sum())
        out["right_total"] = int(ok.sum())
    return out


# ----------------------------------------------------------------------------------------------
# methods: each maps (P, Q, params) -> 4x4 target_from_source
# ----------------------------------------------------------------------------------------------


# to_o3d, fpfh, fpfh_ransac (Open3D's global registration recipe) and o3d_icp live in
# scripts/fpfh_pairs.py (imported above), which runs the same recipe on pair lists.


def run_defaults(model: "pcam.Model", P, Q, seed, **settings):
    """The command's defaults: nothing set but the seed (and ``settings``)."""
    reg = model.register(np.ascontiguousarray(P), np.ascontiguousarray(Q), seed=seed, **settings)
    return np.asarray(reg.target_from_source), {"reliable": reg.reliable, "fitness": reg.fitness,
                                                "reasons": reg.reliability_reasons}


def make_methods(model: "pcam.Model", prm: Dict) -> Dict[str, Callable]:
    def run_pcam(P, Q, seed, refine="none"):
        Pn, Qn = prm["pcam_input"](P, Q, seed)
        reg = model.register(Pn["points"], Qn["points"], num_points=0, refine=refine,
                             icp_distance=prm["pcam_icp_distance"] * Pn["scale"] if refine != "none" else None,
                             seed=seed)
        return prm["pcam_output"](reg.target_from_source, Pn, Qn)

    return {
        "PCAM defaults": lambda P, Q, s: run_defaults(model, P, Q, s),
        "PCAM defaults without search or ICP": lambda P, Q, s: run_defaults(
            model, P, Q, s, rotation_search="none", refine="none"),
        "PCAM": lambda P, Q, s: run_pcam(P, Q, s),
        "PCAM + ICP": lambda P, Q, s: run_pcam(P, Q, s, refine="icp"),
        "FPFH + RANSAC": lambda P, Q, s: fpfh_ransac(P, Q, prm, s),
        "FPFH + RANSAC + ICP": lambda P, Q, s: o3d_icp(P, Q, fpfh_ransac(P, Q, prm, s), prm["icp_distance"]),
        "ICP from identity": lambda P, Q, s: o3d_icp(P, Q, np.eye(4), prm["icp_identity_distance"]),
    }


# ----------------------------------------------------------------------------------------------
# sets
# ----------------------------------------------------------------------------------------------


def same_input(P, Q, seed):
    return {"points": P, "scale": 1.0}, {"points": Q, "scale": 1.0}


def same_output(T, Pn, Qn):
    return np.asarray(T)


def normalised_input(num_points: int, voxel: float):
    """PCAM's input convention (models/pcam-default.md): voxelise, sample ``num_points``, centre
    each cloud on its mean and scale both by one factor to the unit sphere."""

    def prepare(P, Q, seed):
        rng = np.random.default_rng(seed)
        Ps = D.sample_points(D.voxel_downsample(P, voxel), num_points, rng)
        Qs = D.sample_points(D.voxel_downsample(Q, voxel), num_points, rng)
        mp, mq = Ps.mean(0), Qs.mean(0)
        r = max(np.linalg.norm(Ps - mp, axis=1).max(), np.linalg.norm(Qs - mq, axis=1).max())
        s = 1.0 / r
        return ({"points": (Ps - mp) * s, "scale": s, "mean": mp},
                {"points": (Qs - mq) * s, "scale": s, "mean": mq})

    return prepare


def normalised_output(T, Pn, Qn):
    """Undo the normalisation: q = (R (p - mp) s + t') / s + mq."""
    T = np.asarray(T)
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = t / Pn["scale"] + Qn["mean"] - R @ Pn["mean"]
    return out


def modelnet_set(kind: str, noise: bool, count: int):
    pairs = D.fixed_modelnet_pairs(kind, count, seed=SEED + (1 if noise else 0), num_crop=768, noise=noise)
    return [(p["name"], p["P"], p["Q"], p["R"], p["t"]) for p in pairs]


def bunny_set(count: int):
    root = os.path.join(D.DATA_ROOT, "stanford_bunny")
    scans = D.bunny_scans(root, world=False)
    out = []
    for r in D._read_tsv(os.path.join(root, "pairs.tsv")):
        if float(r["frac_src_within_2mm"]) < 0.3:
            continue
        T = np.array([float(x) for x in r["T_src_to_tgt_rowmajor_16"].split()]).reshape(4, 4)
        out.append((f"{r['src']}->{r['tgt']}", scans[r["src"]], scans[r["tgt"]], T[:3, :3], T[:3, 3]))
    return out[:count]


def rotated_set(base: Callable, seed: int):
    """``base``'s pairs with both clouds turned by seeded random rotations of any size about
    their centroids: P' = A P, Q' = B Q, so Q' ≈ B R Aᵀ P' + B t (+ the centroid terms)."""

    def build(count: int):
        rng = np.random.default_rng(seed)
        out = []
        for name, P, Q, R, t in base(count):
            A, B = D.random_rotation(rng), D.random_rotation(rng)
            cp, cq = P.mean(0), Q.mean(0)
            P2 = (P - cp) @ A.T + cp
            Q2 = (Q - cq) @ B.T + cq
            # q2 = B (q - cq) + cq, q = R p + t, p = Aᵀ (p2 - cp) + cp
            R2 = B @ R @ A.T
            t2 = B @ (R @ (cp - A.T @ cp) + t - cq) + cq
            out.append((name, P2, Q2, R2, t2))
        return out

    return build


def lidar_set(yaw_deg: float):
    def build(count: int):
        root = os.path.join(D.DATA_ROOT, "lidar_pair_koide")
        P = D.read_ply_xyz(os.path.join(root, "source.ply"))
        Q = D.read_ply_xyz(os.path.join(root, "target.ply"))
        T = np.loadtxt(os.path.join(root, "T_target_source.txt"))
        Y = D.rot_z(np.deg2rad(yaw_deg))
        # the target turned about its sensor origin: q' = Y q = Y R p + Y t
        return [(f"source->target yaw {yaw_deg:g}", P, Q @ Y.T, Y @ T[:3, :3], Y @ T[:3, 3])][:count]

    return build


def threedmatch_set(benchmark: str, count: int):
    root = os.path.join(D.DATA_ROOT, "3dmatch")
    frag = os.path.join(root, "fragments", "7-scenes-redkitchen")
    out = []
    for r in D._read_tsv(os.path.join(root, "pairs.tsv")):
        if r["benchmark"] != benchmark:
            continue
        T = np.array([float(x) for x in r["T_src_to_tgt_rowmajor_16"].split()]).reshape(4, 4)
        P = D.read_ply_xyz(os.path.join(frag, r["src"] + ".ply"))
        Q = D.read_ply_xyz(os.path.join(frag, r["tgt"] + ".ply"))
        out.append((f"{r['src']}->{r['tgt']}", P, Q, T[:3, :3], T[:3, 3]))
    return out[:count]


MODELNET = dict(pcam_input=same_input, pcam_output=same_output, pcam_icp_distance=0.05,
                feature_voxel=0.05, downsample=False, icp_distance=0.05, icp_identity_distance=0.2,
                thresholds=((1.0, 0.03), (5.0, 0.1)), t_unit="unit sphere")
SETS = {
    "procedural": (lambda n: modelnet_set("procedural", False, n), MODELNET,
                   "held-out procedural categories (torus, gear, tube), clean"),
    "procedural_noise": (lambda n: modelnet_set("procedural", True, n), MODELNET,
                         "held-out procedural categories, noisy"),
    "meshes": (lambda n: modelnet_set("meshes", False, n), MODELNET,
               "held-out meshes (ModelNet test + classic models), clean"),
    "meshes_noise": (lambda n: modelnet_set("meshes", True, n), MODELNET, "held-out meshes, noisy"),
    # Scans in metres. PCAM gets its own input convention (768 points at unit-sphere scale, the
    # result mapped back to metres); the baselines get Open3D's usual voxelised full clouds.
    "bunny": (bunny_set, dict(pcam_input=normalised_input(768, 0.003), pcam_output=normalised_output,
                              pcam_icp_distance=0.003, feature_voxel=0.003, downsample=True,
                              icp_distance=0.003, icp_identity_distance=0.01,
                              thresholds=((15.0, 0.3), (5.0, 0.01)), t_unit="m"),
              "Stanford bunny scan pairs, overlap ≥ 30 %"),
    "3dmatch": (lambda n: threedmatch_set("3DMatch", n),
                dict(pcam_input=normalised_input(768, 0.05), pcam_output=normalised_output,
                     pcam_icp_distance=0.05, feature_voxel=0.05, downsample=True, icp_distance=0.05,
                     icp_identity_distance=0.1, thresholds=((15.0, 0.3),), t_unit="m"),
                "3DMatch redkitchen pairs"),
    "3dlomatch": (lambda n: threedmatch_set("3DLoMatch", n),
                  dict(pcam_input=normalised_input(768, 0.05), pcam_output=normalised_output,
                       pcam_icp_distance=0.05, feature_voxel=0.05, downsample=True, icp_distance=0.05,
                       icp_identity_distance=0.1, thresholds=((15.0, 0.3),), t_unit="m"),
                  "3DLoMatch redkitchen pairs"),
}
SETS["bunny_rotated"] = (rotated_set(bunny_set, SEED + 5), SETS["bunny"][1],
                         "Stanford bunny scan pairs, overlap ≥ 30 %, both clouds turned at random")
LIDAR = dict(pcam_input=normalised_input(768, 0.3), pcam_output=normalised_output, pcam_icp_distance=0.6,
             feature_voxel=0.3, downsample=True, icp_distance=0.6, icp_identity_distance=1.0,
             thresholds=((15.0, 0.3), (5.0, 2.0)), t_unit="m")
for _yaw in (0, 90, 180):
    SETS["lidar" + ("" if _yaw == 0 else f"_yaw{_yaw}")] = (
        lidar_set(_yaw), LIDAR, f"rotating-LiDAR pair (koide), target turned {_yaw}° in yaw")
SCAN_SETS = ("bunny", "bunny_rotated", "3dmatch", "3dlomatch", "lidar", "lidar_yaw90", "lidar_yaw180")


def run_set(name: str, count: int, model, only=None, earlier=None) -> Dict[str, Dict]:
    """Runs every method on the set; with ``only``, the others are taken from ``earlier`` (a
    previous run's results for this set, e.g. the baselines when only the model changed)."""
    build, prm, _ = SETS[name]
    pairs = build(count)
    methods = make_methods(model, prm)
    results = {}
    for method, fn in methods.items():
        if only is not None and method not in only:
            if earlier and method in earlier:
                results[method] = earlier[method]
            continue
        records = []
        for k, (pair_name, P, Q, R, t) in enumerate(pairs):
            t0 = time.perf_counter()
            extra = {}
            try:
                T = fn(P, Q, k)
                if isinstance(T, tuple):
                    T, extra = T
            except pcam.PcamError as e:  # a failed registration counts as a miss, at identity
                print(f"  {name} {method} {pair_name}: {type(e).__name__}: {e}", file=sys.stderr)
                T = np.eye(4)
                extra = {"reliable": False, "reasons": [f"{type(e).__name__}: {e}"]}
            dt = time.perf_counter() - t0
            Re, te = T[:3, :3], T[:3, 3]
            records.append({
                **extra,
                "pair": pair_name,
                "re": rotation_error_deg(Re, R),
                "te": float(np.linalg.norm(te - t)),
                # PRNet's Euler-angle difference, wrapped to [-180°, 180°)
                "euler_err": ((euler_zyx_deg(Re) - euler_zyx_deg(R) + 180.0) % 360.0 - 180.0).tolist(),
                "t_err": (te - t).tolist(),
                "seconds": dt,
            })
        results[method] = {"summary": summarise(records, prm["thresholds"]), "pairs": records}
        s = results[method]["summary"]
        print(f"{name:16s} {method:22s} n={s['n']:3d} RMSE(R)={s['rmse_r']:7.3f} MAE(R)={s['mae_r']:7.3f} "
              f"RMSE(t)={s['rmse_t']:.4f} RE med={s['re_median']:.2f} "
              + " ".join(f"{k}={v:.2f}" for k, v in s.items() if k.startswith("recall")), flush=True)
    return results


def markdown(all_results: Dict[str, Dict]) -> str:
    lines = []
    for name, res in all_results.items():
        _, prm, title = SETS[name]
        rec_keys = [k for k in next(iter(res.values()))["summary"] if k.startswith("recall")]
        n = next(iter(res.values()))["summary"]["n"]
        lines.append(f"**{title}** ({n} pairs; t in {prm['t_unit']})\n")
        lines.append("| method | RMSE(R) ° | MAE(R) ° | RMSE(t) | MAE(t) | RE median ° | TE median | "
                     + " | ".join(k.replace("recall@", "recall ") for k in rec_keys)
                     + " | s/pair (median) | flag: wrong passed / right flagged |")
        lines.append("|---" * (9 + len(rec_keys)) + "|")
        for method, r in res.items():
            s = r["summary"]
            flag = (f"{s['wrong_passed']}/{s['wrong_total']} · {s['right_flagged']}/{s['right_total']}"
                    if "wrong_passed" in s else "–")
            lines.append(f"| {method} | {s['rmse_r']:.2f} | {s['mae_r']:.2f} | {s['rmse_t']:.4f} | {s['mae_t']:.4f} | "
                         f"{s['re_median']:.2f} | {s['te_median']:.4f} | "
                         + " | ".join(f"{100 * s[k]:.0f} % ({round(s[k] * s['n'])})" for k in rec_keys)
                         + f" | {s.get('seconds_median', s['seconds_per_pair']):.2f} | {flag} |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=40, help="pairs per ModelNet-style set (scan sets: all)")
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument("--model", default=None, help="safetensors weights (default: the bundled model)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--markdown", default=None)
    ap.add_argument("--methods", default=None,
                    help="comma-separated subset of the methods to run (e.g. 'PCAM,PCAM + ICP')")
    ap.add_argument("--reuse", default=None,
                    help="a previous --json: the methods not run are copied from it")
    args = ap.parse_args(argv)
    only = set(args.methods.split(",")) if args.methods else None
    earlier = {}
    if args.reuse:
        with open(args.reuse) as f:
            earlier = json.load(f)
    model = pcam.Model.load(args.model) if args.model else pcam.Model.default()
    all_results = {}
    for name in args.sets.split(","):
        count = args.count if name in ("procedural", "procedural_noise", "meshes", "meshes_noise") else 1000
        all_results[name] = run_set(name, count, model, only, earlier.get(name))
    md = markdown(all_results)
    print(md)
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(md)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(all_results, f, indent=1)


if __name__ == "__main__":
    main()
