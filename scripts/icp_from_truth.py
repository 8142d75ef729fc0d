"""How precise each ICP flavour is when it starts next to the truth: the ground truth turned by 0.5°
about a random axis and shifted by one input spacing (5 cm on LiDAR), then refined by Open3D.
It separates the fine stage's own precision from the search's, and from the pairs a method
happens to get right (BENCHMARKS.md, "BALM's rotation").

    python scripts/icp_from_truth.py PAIRS.tsv [--sets train_real_balm,...] [--points 8000]

PAIRS.tsv as `scripts/check_pairs.py` writes it (set, name, source, target, 16 row-major values of
target_from_source). The spacing is the larger of the clouds' 90 % nearest-neighbour distances,
as pcam's fine stage measures it. Flavours:
* ``p2p 0.6 m``: FPFH + RANSAC + ICP's final step on LiDAR (`scripts/fpfh_pairs.py`), point to
  point on the full clouds at 0.6 m (on LiDAR sets only);
* ``p2l``: pcam's fine stage in Open3D terms: point to plane with a Geman–McClure kernel (scale
  half the distance), target normals from 30 neighbours, a seeded sample of the source, the
  distance halving from 8 spacings to 1;
* ``p2l to 2``: the same, stopping at 2 spacings;
* ``gicp``: Open3D's generalized ICP at the same distances.
Prints per pair and the medians per set. Needs open3d (CI does not install it).
"""
import argparse

import numpy as np


def errors(T, G):
    from fpfh_pairs import rotation_error_deg

    return rotation_error_deg(T[:3, :3], G[:3, :3]), np.linalg.norm(T[:3, 3] - G[:3, 3])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pairs")
    ap.add_argument("--sets", default="", help="comma-separated sets (default: all)")
    ap.add_argument("--points", type=int, default=8000, help="source sample (pcam's FINE_SOURCE_POINTS)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    import open3d as o3d

    R = o3d.pipelines.registration
    rng = np.random.default_rng(a.seed)
    wanted = set(filter(None, a.sets.split(",")))
    rows = [line.rstrip("\n").split("\t") for line in open(a.pairs)]
    rows = [r for r in rows if not wanted or r[0] in wanted]
    results = {}
    for r in rows:
        s, t = o3d.io.read_point_cloud(r[2]), o3d.io.read_point_cloud(r[3])
        if len(s.points) == 0 or len(t.points) == 0:
            continue
        G = np.array([float(x) for x in r[4].split()]).reshape(4, 4)
        spacing = max(np.quantile(np.asarray(c.compute_nearest_neighbor_distance()), 0.9) for c in (s, t))
        lidar = "lidar" in r[0] or "balm" in r[0]
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        P = np.eye(4)
        P[:3, :3] = o3d.geometry.get_rotation_matrix_from_axis_angle(axis * np.radians(0.5))
        P[:3, 3] = rng.normal(size=3) * (0.05 if lidar else spacing)
        start = P @ G
        t.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
        s.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
        pick = rng.choice(len(s.points), min(a.points, len(s.points)), replace=False)
        sample = s.select_by_index(pick)
        stop = R.ICPConvergenceCriteria(max_iteration=15)

        def levels(estimation, end_spacings, robust=True):
            T = start
            for k in (8, 4, 2, 1):
                d = max(k, end_spacings) * spacing
                est = estimation(R.GMLoss(d / 2)) if robust else estimation()
                T = R.registration_icp(sample, t, d, T, est, stop).transformation
                if k <= end_spacings:
                    break
            return T

        def gicp():
            T = start
            for k in (8, 4, 2, 1):
                T = R.registration_generalized_icp(sample, t, k * spacing, T,
                                                   R.TransformationEstimationForGeneralizedICP(), stop).transformation
            return T

        out = {
            "p2l": levels(R.TransformationEstimationPointToPlane, 1),
            "p2l to 2": levels(R.TransformationEstimationPointToPlane, 2),
            "gicp": gicp(),
        }
        if lidar:
            out["p2p 0.6 m"] = R.registration_icp(s, t, 0.6, start, R.TransformationEstimationPointToPoint()).transformation
        line = []
        for name, T in out.items():
            re, te = errors(T, G)
            results.setdefault((r[0], name), []).append((re, te))
            line.append(f"{name} {re:.3f}° {te:.4f}")
        print(f"{r[0]:16} {r[1][-44:]:44} " + " | ".join(line), flush=True)
    print()
    for (set_name, name), v in sorted(results.items()):
        v = np.array(v)
        print(f"{set_name:16} {name:10} n {len(v):3}  median RE {np.median(v[:, 0]):.3f}°  TE {np.median(v[:, 1]):.4f}")


if __name__ == "__main__":
    main()
