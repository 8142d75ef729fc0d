"""Tests of the scan simulator (pcam_train.simulate): tiny scenes, pose bookkeeping, the pair source."""

import os

import numpy as np
import pytest
import torch

from conftest import import_or_absent  # noqa: E402

import_or_absent("open3d", "open3d")

from pcam_train import simulate as S  # noqa: E402

SEED = 7
TINY_ROOM = S.IndoorConfig(width=80, height=60, frames_per_fragment=8, fragments_per_trajectory=(2, 2),
                           trajectories=2, sweep_deg_per_fragment=(10.0, 20.0), tsdf_voxel=0.03,
                           tsdf_block_count=20000, out_voxel=0.04, room_x=(3.0, 4.0), room_y=(3.0, 3.5))
TINY_STREET = S.OutdoorConfig(beams=16, azimuth_step_deg=1.5, sweeps=(3, 3), spacing=(2.0, 5.0),
                              out_voxel=0.3, margin=40.0)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """One tiny room and one tiny street (with their meshes), saved as a cache."""
    d = tmp_path_factory.mktemp("sim")
    room = S.simulate_room(SEED, 0, TINY_ROOM, keep_mesh=True)
    street = S.simulate_street(SEED, 0, TINY_STREET, keep_mesh=True)
    S.save_scene(str(d / "indoor_0000.npz"), room, SEED, 0)
    S.save_scene(str(d / "outdoor_0000.npz"), street, SEED, 0)
    return {"dir": str(d), "room": room, "street": street}


def _nn_dist(A, B):
    return torch.cdist(torch.from_numpy(np.asarray(A, np.float64)),
                       torch.from_numpy(np.asarray(B, np.float64))).min(1).values.numpy()


def _spacing(X):
    d = torch.cdist(torch.from_numpy(np.asarray(X, np.float64)), torch.from_numpy(np.asarray(X, np.float64)))
    d.fill_diagonal_(float("inf"))
    return float(d.min(1).values.median())


def _world_distance_to_mesh(scene):
    import open3d as o3d
    V, F = scene["mesh"]
    rc = S._raycasting_scene(V, F)
    out = []
    for c, T in zip(scene["clouds"], scene["poses"]):
        w = c.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        out.append(rc.compute_distance(o3d.core.Tensor(w.astype(np.float32))).numpy())
    return out


def _assert_rigid(poses):
    for T in poses:
        R = T[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
        assert np.allclose(T[3], [0, 0, 0, 1])


def test_indoor_fragments_metric_and_posed(tiny):
    room = tiny["room"]
    assert len(room["clouds"]) == 4
    _assert_rigid(room["poses"])
    for c in room["clouds"]:
        assert c.dtype == np.float32 and len(c) > 300
        ext = (np.percentile(c, 98, axis=0) - np.percentile(c, 2, axis=0)).max()
        assert 1.0 <= ext <= 6.0, ext
        # the fragment frame is its first camera (OpenCV: +z forward): the points lie in front
        assert np.median(c[:, 2]) > 0.5
    # world = pose · fragment lands on the room's surfaces; a wrong pose would not
    d = _world_distance_to_mesh(room)
    for di in d:
        assert np.median(di) < 0.02 and np.quantile(di, 0.9) < 0.05
    # the camera is 1-2 m above the floor (z = 0) and the poses are not the identity
    assert np.all((room["poses"][:, 2, 3] >= 1.0) & (room["poses"][:, 2, 3] <= 2.0))
    assert not np.allclose(room["poses"][0], np.eye(4))


def test_outdoor_sweeps_metric_and_posed(tiny):
    st = tiny["street"]
    assert len(st["clouds"]) == 3
    _assert_rigid(st["poses"])
    steps = np.linalg.norm(np.diff(st["poses"][:, :3, 3], axis=0), axis=1)
    assert np.all((steps > 1.5) & (steps < 5.5))
    for c in st["clouds"]:
        r = np.linalg.norm(c, axis=1)
        assert len(c) > 300 and r.min() >= 0.4 and r.max() <= 80.5
        assert np.ptp(c[:, 0]) > 30.0                          # a street, tens of metres
        # the ground is ~1.73 m below the sensor
        assert np.median(c[r < 15, 2]) < -1.0
    for di in _world_distance_to_mesh(st):
        assert np.median(di) < 0.03


def test_pairs_keep_ground_truth(tiny):
    # num_points above the voxel count: P and Q are the whole voxelised clouds, so that the
    # nearest-neighbour distances under the GT reflect the alignment rather than the sampling
    src = S.SimPairSource(tiny["dir"], num_points=5000, min_overlap=0.6, max_overlap=1.0)
    assert src.pairs["indoor"] and src.pairs["outdoor"]
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(12):
        pr = src.sample(rng)
        assert set(pr) == {"P", "Q", "R", "t", "name"}
        P, Q, R, t = pr["P"], pr["Q"], pr["R"], pr["t"]
        assert P.shape[1] == 3 and len(P) > 300 and len(Q) > 300
        # scale-free convention: centred, the larger cloud inside the unit sphere
        assert np.allclose(P.mean(0), 0, atol=1e-9) and np.allclose(Q.mean(0), 0, atol=1e-9)
        assert max(np.linalg.norm(P, axis=1).max(), np.linalg.norm(Q, axis=1).max()) == pytest.approx(1.0)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9)
        sp = _spacing(Q)
        d_gt = _nn_dist(P @ R.T + t, Q)
        assert np.median(d_gt) < 1.25 * sp and np.quantile(d_gt, 0.3) < 0.8 * sp, (pr["name"], sp)
        ang = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
        if ang > 20:
            d_id = np.median(_nn_dist(P, Q))
            assert d_id > 3 * sp, (pr["name"], d_id, sp)
        seen.add(pr["name"].split(":")[0])
    assert seen == {"sim_indoor", "sim_outdoor"}


def test_overlap_filter_and_histogram(tiny):
    full = S.SimPairSource(tiny["dir"], min_overlap=0.0, max_overlap=1.0)
    n_all = full.candidates["indoor"] + full.candidates["outdoor"]
    assert len(full) == n_all == 4 * 3 + 3 * 2
    ovs = sorted(p[3] for k in ("indoor", "outdoor") for p in full.pairs[k])
    lo, hi = ovs[len(ovs) // 4], ovs[3 * len(ovs) // 4]
    part = S.SimPairSource(tiny["dir"], min_overlap=lo, max_overlap=hi)
    kept = [p for k in ("indoor", "outdoor") for p in part.pairs[k]]
    assert kept and all(lo <= p[3] <= hi for p in kept)
    assert len(kept) == sum(lo <= o <= hi for o in ovs)
    hist = part.overlap_histogram()
    assert len(hist) == 10 and sum(hist.values()) == len(kept)
    assert sum(part.overlap_histogram("indoor").values()) == len(part.pairs["indoor"])
    # the stored overlap is the one the definition gives
    sc = part.scenes[kept[0][0]]
    raw = S.load_scene(os.path.join(tiny["dir"], sc["name"] + ".npz"))
    i, j = kept[0][1], kept[0][2]
    again = S.overlap_fraction(raw["clouds"][i], raw["clouds"][j], S.relative_pose(raw["poses"], i, j),
                               S.OVERLAP_VOXELS * raw["voxel"])
    assert again == pytest.approx(kept[0][3])


def test_generation_is_deterministic(tiny, tmp_path):
    paths = S.generate(str(tmp_path), 1, 1, SEED, indoor_cfg=TINY_ROOM, outdoor_cfg=TINY_STREET,
                       log=lambda *a, **k: None)
    assert [os.path.basename(p) for p in paths] == ["indoor_0000.npz", "outdoor_0000.npz"]
    for p in paths:
        a = np.load(p)
        b = np.load(os.path.join(tiny["dir"], os.path.basename(p)))
        for k in ("points", "offsets", "poses", "overlap"):
            assert np.array_equal(a[k], b[k]), (p, k)
    other = S.simulate_street(SEED + 1, 0, TINY_STREET)
    assert not np.allclose(other["poses"][0], tiny["street"]["poses"][0])


def test_empty_cache_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no simulated scenes"):
        S.SimPairSource(str(tmp_path))


def test_trainer_draws_sim_pairs(tiny, tmp_path):
    from pcam_train import model as M
    from pcam_train.train import Trainer, load_config
    cfg = load_config(None)
    assert cfg["sim_prob"] == 0.0 and cfg["sim_cache"] == "cache/sim"
    cfg.update({"run_dir": str(tmp_path / "run"), "num_points": 96, "crop_schedule": [[0, 64]],
                "scan_prob": 0.0, "mesh_prob": 0.0, "val_every": 0, "sim_prob": 1.0,
                "sim_cache": tiny["dir"]})
    tr = Trainer(cfg)
    try:
        pair = tr.next_pair()
        assert pair["name"].startswith("sim_") and len(pair["P"]) <= 64 and len(pair["gt_i"]) >= 8
        assert tr.sim is not None and tr.sim.num_points == 64
        cfg0 = dict(cfg, sim_prob=0.0, run_dir=str(tmp_path / "run0"))
        tr0 = Trainer(cfg0)
        assert not tr0.next_pair()["name"].startswith("sim_") and tr0.sim is None
    finally:
        M.set_fast_training(False)
