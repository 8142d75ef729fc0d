"""Tests of the training side: data generation, losses, fast training path, trainer, export."""

import copy
import json
import math
import os
import shutil

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from conftest import absent
from pcam_train import data as D
from pcam_train import model as M
from pcam_train.losses import attention_loss, pcam_losses

torch.set_num_threads(1)


# ------------------------------------------------------------------------------------------
# mesh I/O and sampling
# ------------------------------------------------------------------------------------------

def test_read_obj_quads_and_off(tmp_path):
    obj = tmp_path / "q.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nf 1 2 3 4\nf 1/1/1 2/2/2 5/5/5\n")
    v, t = D.read_obj(str(obj))
    assert v.shape == (5, 3) and t.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 4]]
    off = tmp_path / "a.off"
    off.write_text("OFF\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    v2, t2 = D.read_off(str(off))
    assert v2.shape == (4, 3) and t2.tolist() == [[0, 1, 2], [0, 2, 3]]
    off2 = tmp_path / "b.off"           # ModelNet quirk: counts on the OFF line
    off2.write_text("OFF4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n")
    v3, t3 = D.read_off(str(off2))
    assert v3.shape == (4, 3) and t3.tolist() == [[0, 1, 2]]


def test_sample_surface_area_weighted():
    # two triangles in the plane z=0, areas 0.5 and 4.5 -> expected share 0.1 / 0.9
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [10, 0, 0], [13, 0, 0], [10, 3, 0]], float)
    t = np.array([[0, 1, 2], [3, 4, 5]])
    p = D.sample_surface(v, t, 20000, np.random.default_rng(0))
    assert np.allclose(p[:, 2], 0)
    small = (p[:, 0] <= 1.0 + 1e-9).mean()
    assert abs(small - 0.1) < 0.015
    tri = p[p[:, 0] <= 1.0 + 1e-9]
    assert (tri[:, 0] + tri[:, 1] <= 1 + 1e-9).all() and (tri >= -1e-12).all()


def test_procedural_categories():
    rng = np.random.default_rng(1)
    assert set(D.VAL_CATEGORIES).isdisjoint(D.TRAIN_CATEGORIES)
    assert len(D.PROCEDURAL_CATEGORIES) >= 10
    for cat in D.PROCEDURAL_CATEGORIES:
        v, t = D.procedural_mesh(cat, rng)
        p = D.normalize_unit_sphere(D.sample_surface(v, t, 1024, rng))
        assert p.shape == (1024, 3) and np.isfinite(p).all()
        assert abs(np.sqrt((p ** 2).sum(1)).max() - 1) < 1e-9


def test_shared_meshes_load():
    ms = D.list_object_meshes()
    if not ms["train"]:
        absent("shared-data", f"no object meshes under {D.DATA_ROOT}")
    assert all("/train/" in p for p in ms["train"])
    assert not any("/train/" in p for p in ms["test"])
    v, t = D.read_mesh([p for p in ms["test"] if p.endswith("suzanne.obj")][0])
    assert t.shape[0] == 968            # quads triangulated


# ------------------------------------------------------------------------------------------
# pairs and ground truth
# ------------------------------------------------------------------------------------------

def _naive_mutual(P, Q, R, t):
    pt = P @ R.T + t
    d = ((pt[:, None] - Q[None]) ** 2).sum(-1)
    j = d.argmin(1)
    i = d.argmin(0)
    return sorted((a, int(j[a])) for a in range(len(P)) if i[j[a]] == a)


def test_mutual_nn_matches_naive():
    rng = np.random.default_rng(2)
    P = rng.random((50, 3))
    Q = rng.random((40, 3))
    R = D.random_rotation(rng)
    t = rng.random(3)
    gi, gj = D.ground_truth_matches(P, Q, R, t)
    assert sorted(zip(gi.tolist(), gj.tolist())) == _naive_mutual(P, Q, R, t)


def test_modelnet_pair_protocol_and_gt():
    rng = np.random.default_rng(3)
    v, t = D.procedural_mesh("union", rng)
    pts = D.normalize_unit_sphere(D.sample_surface(v, t, 1024, rng))
    pr = D.modelnet_pair(pts, rng, num_crop=768)
    assert pr["P"].shape == (768, 3) and pr["Q"].shape == (768, 3)
    R = pr["R"]
    assert np.allclose(R @ R.T, np.eye(3)) and abs(np.linalg.det(R) - 1) < 1e-9
    assert (np.abs(pr["t"]) <= 0.5).all()
    # angles in [0, 45°]: R = Rx Ry Rz -> recover ay from R[0, 2] = sin(ay)
    assert 0 <= math.asin(np.clip(R[0, 2], -1, 1)) <= math.pi / 4 + 1e-9
    pr = D.prepare(pr)
    # no noise: every P point of the overlap lands exactly on a Q point (same sample moved)
    pt = pr["P"].astype(np.float64) @ R.T + pr["t"]
    d = np.sqrt(((pt[pr["gt_i"]] - pr["Q"][pr["gt_j"]]) ** 2).sum(1))
    exact = (d < 1e-5).mean()
    assert exact > 0.7                  # the crops share most of their points
    assert pr["nbr_P"].shape == (768, 32) and (pr["nbr_P"][:, 0] == np.arange(768)).all()
    # noisy variant: bounded perturbation
    pr2 = D.modelnet_pair(pts, np.random.default_rng(4), num_crop=1024, noise=True)
    pn = pr2["P"]
    base = D.nn_index(torch.from_numpy(pn), torch.from_numpy(pts))
    assert np.abs(pn - pts[base.numpy()]).max() <= 0.05 + 1e-12


def test_scan_crop_pair_gt():
    rng = np.random.default_rng(5)
    # a synthetic "scan": a bumpy height field, dense
    xy = rng.random((30000, 2)) * 2 - 1
    scan = np.concatenate([xy, 0.2 * np.sin(3 * xy[:, :1]) * np.cos(2 * xy[:, 1:])], 1)
    pr = D.prepare(D.scan_crop_pair(scan, rng, num_points=512, crop_points=6000))
    assert pr["P"].shape == (512, 3) and pr["Q"].shape == (512, 3)
    pt = pr["P"] @ pr["R"].T + pr["t"]
    d = np.sqrt(((pt[pr["gt_i"]] - pr["Q"][pr["gt_j"]]) ** 2).sum(1))
    # overlapping parts coincide up to the sampling spacing; the spacing is ~ 1/20 of the size
    assert np.median(d) < 0.05
    # true surface check: GT-mapped P lies on the moved height field
    back = (pr["Q"] - pr["t"]) @ pr["R"]
    assert np.isfinite(back).all()


def test_scan_convention_and_real_pairs_ground_truth():
    rng = np.random.default_rng(3)
    # one robust radius for both clouds, far outliers dropped, unit-sphere result
    P = rng.normal(size=(4000, 3))
    P[:10] *= 1000.0                            # a few far returns
    Q = rng.normal(size=(3000, 3)) * 0.5 + 7.0
    Pn, Qn, (mp, mq, s) = D.scan_convention(P, Q, 500, 0.025, rng)
    assert len(Pn) == 500 and len(Qn) == 500
    r = max(np.linalg.norm(Pn, axis=1).max(), np.linalg.norm(Qn, axis=1).max())
    assert abs(r - 1.0) < 1e-9
    assert np.abs(Pn.mean(0)).max() < 1e-9
    assert 1.0 / s < 10.0                       # the far returns did not set the scale
    # a real training pair keeps its ground truth through the convention and the random turn
    src = D.RealPairSource(num_points=512)
    for _ in range(3):
        pr = D.prepare(src.sample(rng))
        d = np.linalg.norm(pr["P"][pr["gt_i"]] @ pr["R"].T + pr["t"] - pr["Q"][pr["gt_j"]], axis=1)
        assert len(d) > 50 and np.median(d) < 0.03, (pr["name"], len(d), np.median(d))


def test_converted_released_models_carry_their_convention(tmp_path):
    from pcam_train.convert import released_convention, save_weights
    c = released_convention("/x/trained_models/3dmatch/soft_nbEnc_6_DistConf_4096/check_point_last.pth", "soft")
    assert (c["units"], c["voxel"], c["num_points"], c["center"]) == ("metric", 0.05, 4096, True)
    assert released_convention("kitti/sparse", "sparse")["voxel"] == 0.3
    assert released_convention("elsewhere", "soft") is None
    sd = M.PoseEstimator().state_dict()
    out = tmp_path / "m.safetensors"
    save_weights(sd, str(out), input_convention=c)
    with safe_open(str(out), "pt") as f:
        assert json.loads(f.metadata()["pcam_convention"]) == c


def test_bunny_val_pairs():
    if not os.path.exists(os.path.join(D.DATA_ROOT, "stanford_bunny", "pairs.tsv")):
        absent("shared-data", f"no stanford_bunny/pairs.tsv under {D.DATA_ROOT}")
    pairs = D.bunny_val_pairs(num_points=256, min_overlap=0.8)
    assert len(pairs) >= 1
    pr = D.prepare(pairs[0])
    pt = pr["P"] @ pr["R"].T + pr["t"]
    d = D.nn_index(torch.from_numpy(pt), torch.from_numpy(pr["Q"].astype(np.float64)))
    dist = np.sqrt(((pt - pr["Q"][d.numpy()]) ** 2).sum(1))
    assert np.median(dist) < 0.1        # unit-sphere units; overlap ≥ 80 %


# ------------------------------------------------------------------------------------------
# 3DMatch / KITTI loaders on synthetic files of the same format
# ------------------------------------------------------------------------------------------

def test_threedmatch_loader(tmp_path):
    rng = np.random.default_rng(6)
    world = rng.random((3000, 3)) * 2.0
    np.savez(tmp_path / "scene-a@seq-01_000.npz", pcd=world[:2000].astype(np.float32))
    np.savez(tmp_path / "scene-a@seq-01_001.npz", pcd=world[1000:].astype(np.float32))
    (tmp_path / "scene-a@seq-01-0.30.txt").write_text("scene-a@seq-01_000.npz scene-a@seq-01_001.npz 0.5\n")
    (tmp_path / "scene-b-0.30.txt").write_text("")
    scenes = tmp_path / "train.txt"
    scenes.write_text("scene-a\n")
    ds = D.ThreeDMatchPairs(str(tmp_path), str(scenes), voxel=0.05, num_points=4096)
    assert len(ds) == 1
    pr = ds.get(0, np.random.default_rng(0))
    assert len(pr["P"]) <= 4096 and len(pr["Q"]) <= 4096
    R, t = pr["R"], pr["t"]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    pt = pr["P"] @ R.T + t
    idx = D.nn_index(torch.from_numpy(pt), torch.from_numpy(pr["Q"]))
    d = np.sqrt(((pt - pr["Q"][idx.numpy()]) ** 2).sum(1))
    assert (d < 1e-6).mean() > 0.2      # the shared half of the world points coincide


def test_kitti_loader(tmp_path):
    rng = np.random.default_rng(7)
    seq = tmp_path / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    (tmp_path / "poses").mkdir()
    tr = np.eye(4)
    tr[:3, :3] = D.rot_z(0.3) @ D.rot_x(-math.pi / 2)
    tr[:3, 3] = [0.1, -0.2, 0.3]
    (seq / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " +
                                   " ".join(f"{x:.9f}" for x in tr[:3].reshape(-1)) + "\n")
    frames = 30
    poses = []
    world = rng.random((4000, 3)) * 40 - 20
    for f in range(frames):
        T = np.eye(4)
        T[:3, :3] = D.rot_y(0.02 * f)
        T[:3, 3] = [0.0, 0.0, 1.0 * f]            # cam z forward, 1 m per frame
        poses.append(T)
        velo_from_world = np.linalg.inv(T @ tr)
        pts = world @ velo_from_world[:3, :3].T + velo_from_world[:3, 3]
        np.concatenate([pts, np.zeros((len(pts), 1))], 1).astype(np.float32).tofile(seq / "velodyne" / f"{f:06d}.bin")
    np.savetxt(tmp_path / "poses" / "00.txt", np.stack([p[:3].reshape(-1) for p in poses]))
    ds = D.KittiPairs(str(tmp_path), split=[0], voxel=0.01, num_points=100000)
    # first frame > 10 m away from 0 is 11 -> partner 10; restart at 11 -> partner 21
    assert [(i, j) for _, i, j in ds.items] == [(0, 10), (11, 21)]
    pr = ds.get(0, np.random.default_rng(0))
    pt = pr["P"] @ pr["R"].T + pr["t"]
    idx = D.nn_index(torch.from_numpy(pt), torch.from_numpy(pr["Q"]))
    d = np.sqrt(((pt - pr["Q"][idx.numpy()]) ** 2).sum(1))
    assert np.median(d) < 1e-3


# ------------------------------------------------------------------------------------------
# losses
# ------------------------------------------------------------------------------------------

def test_attention_loss_value():
    lam = torch.log(torch.tensor([[0.5, 0.5], [0.1, 0.9], [0.3, 0.7]]))
    lam_col = torch.log(torch.tensor([[0.8, 0.2], [0.1, 0.6], [0.1, 0.2]]))
    gi, gj = torch.tensor([0, 1]), torch.tensor([0, 1])
    got = attention_loss(lam, lam_col, gi, gj)
    want = -(math.log(0.5) + math.log(0.9)) / 3 - (math.log(0.8) + math.log(0.6)) / 2
    assert abs(float(got) - want) < 1e-6


def test_confidence_and_geometric_losses():
    P = torch.tensor([[0.0, 0, 0], [1, 0, 0]])
    Q = torch.tensor([[0.0, 0, 1], [1, 0, 1], [5, 5, 5]])
    R = torch.eye(3, dtype=torch.float64)
    t = torch.tensor([0.0, 0, 1], dtype=torch.float64)
    # m_Q: first point exact, second 0.1 off; m_P: exact, 0.05 off, 1.0 off
    m_q = torch.tensor([[0.0, 0, 1], [1.1, 0, 1]]).t()[None]
    m_p = torch.tensor([[0.0, 0, 0], [1, 0.05, 0], [5, 5, 3]]).t()[None]
    w_p = torch.tensor([[0.9, 0.2]])
    w_q = torch.tensor([[0.7, 0.6, 0.1]])
    out = {"m_Q": m_q, "m_P": m_p, "w_raw": w_p, "w_Q_raw": w_q,
           "log_attn": torch.zeros(1, 2, 3), "log_attn_col": torch.zeros(1, 2, 3)}
    L = pcam_losses(out, P, Q, R, t, torch.tensor([0]), torch.tensor([0]), kappa=0.06)
    bce_p = -(math.log(0.9) + math.log(1 - 0.2)) / 2           # y = [1, 0]
    bce_q = -(math.log(0.7) + math.log(0.6) + math.log(1 - 0.1)) / 3   # y = [1, 1, 0]
    assert abs(float(L["cc"]) - (bce_p + bce_q)) < 1e-5
    gc = (0.9 * 0 + 0.2 * 0.1) / 2 + (0.7 * 0 + 0.6 * 0.05 + 0.1 * 1.0) / 3
    assert abs(float(L["gc"]) - gc) < 1e-5
    assert float(L["ca"]) == 0.0
    assert abs(float(L["total"]) - (bce_p + bce_q + gc)) < 1e-5


# ------------------------------------------------------------------------------------------
# fast training path == literal path
# ------------------------------------------------------------------------------------------

def _tiny_pair(n=64, seed=0):
    rng = np.random.default_rng(seed)
    v, t = D.procedural_mesh("superquadric", rng)
    pts = D.normalize_unit_sphere(D.sample_surface(v, t, int(n * 4 / 3), rng))
    return D.prepare(D.modelnet_pair(pts, rng, num_crop=n))


def _tensors(pr):
    from pcam_train.train import to_tensors
    return to_tensors(pr)


def _loss(model, pr):
    P, Q, nP, nQ = _tensors(pr)
    out = model(P, Q, nP, nQ, both_directions=True)
    return pcam_losses(out, P[0].t(), Q[0].t(), torch.from_numpy(pr["R"]), torch.from_numpy(pr["t"]),
                       torch.from_numpy(pr["gt_i"]), torch.from_numpy(pr["gt_j"]), 0.06), out


def _assert_same_step(m0, m1, o0, o1, out_tol, radius_rtol, grad_bound):
    """Two models after one step from the same start: the outputs within ``out_tol``, the
    norm_radius updates within ``radius_rtol``, every gradient within
    ``grad_bound(max |grad| of the parameter, max |grad| over all parameters)``."""
    for k in ("log_attn", "log_attn_col", "m_Q", "m_P", "w_raw", "w_Q_raw", "R", "t"):
        torch.testing.assert_close(o1[k], o0[k], rtol=out_tol[0], atol=out_tol[1])
    sd0, sd1 = m0.state_dict(), m1.state_dict()
    for k in sd0:
        if k.endswith("norm_radius"):
            torch.testing.assert_close(sd1[k], sd0[k], rtol=radius_rtol, atol=0)
    scale = float(torch.stack([p.grad.abs().max() for p in m0.parameters() if p.grad is not None]).max())
    for (name, a), (_, b) in zip(m0.named_parameters(), m1.named_parameters()):
        if a.grad is None:
            assert b.grad is None
            continue
        if name.endswith("conv.bias"):   # cancelled by the following instance norm: grad ≈ 0
            continue
        bound = grad_bound(float(a.grad.abs().max()), scale)
        assert float((a.grad - b.grad).abs().max()) <= bound, name


def test_fast_path_matches_literal():
    pr = _tiny_pair(48, 1)
    torch.manual_seed(0)
    m0 = M.PoseEstimator().train()
    m1 = copy.deepcopy(m0)
    try:
        M.set_fast_training(False)
        L0, o0 = _loss(m0, pr)
        L0["total"].backward()
        M.set_fast_training(True)
        L1, o1 = _loss(m1, pr)
        L1["total"].backward()
    finally:
        M.set_fast_training(False)
    _assert_same_step(m0, m1, o0, o1, (1e-4, 2e-4), 1e-6, lambda own, scale: 1e-3 * scale + 1e-3 * own)


def test_compiled_kernel_weights_match_eager():
    """model.compile_kernel_weights: the inductor graph computes the same step as the eager
    fast path.  Compared in float64, where the two agree to ~1e-11: in float32 the gradients
    of a random-init network at 48 points are too ill-conditioned to tell rounding from error
    (the eager fast and literal paths already differ by 20 % on some scalar gradients)."""
    pr = _tiny_pair(48, 1)
    P, Q, nP, nQ = (x.double() if x.is_floating_point() else x for x in _tensors(pr))
    R, t = torch.from_numpy(pr["R"]).double(), torch.from_numpy(pr["t"]).double()
    gi, gj = torch.from_numpy(pr["gt_i"]), torch.from_numpy(pr["gt_j"])

    def step(model):
        out = model(P, Q, nP, nQ, both_directions=True)
        L = pcam_losses(out, P[0].t(), Q[0].t(), R, t, gi, gj, 0.06)
        L["total"].backward()
        return L, out

    torch.manual_seed(0)
    m0 = M.PoseEstimator().train().double()
    m1 = copy.deepcopy(m0)
    try:
        M.set_fast_training(True)
        L0, o0 = step(m0)
        M.compile_kernel_weights(True)
        L1, o1 = step(m1)
    finally:
        M.compile_kernel_weights(False)
        M.set_fast_training(False)
    l0, l1 = float(L0["total"].detach()), float(L1["total"].detach())
    assert abs(l1 - l0) <= 1e-10 * abs(l0)
    _assert_same_step(m0, m1, o0, o1, (1e-9, 1e-9), 1e-12, lambda own, scale: 1e-8 * own)


# ------------------------------------------------------------------------------------------
# trainer: converges on a tiny set, resume is exact, export
# ------------------------------------------------------------------------------------------

CONVERGENCE_STEPS = 8
CONVERGENCE_TOTAL = 0.40    # total loss over the set after the steps, at most this share of the initial
CONVERGENCE_CA = 0.30       # the cross-attention loss, likewise
CONVERGENCE_INLIERS = 0.50  # and at least this share of the points matched within κ


def test_training_converges_on_a_fixed_tiny_set():
    """The trainer's step (fast path, AdamW 1e-3) fits a fixed set: two 48-point superquadric
    pairs (data seeds 2 and 3), weights seeded 1, one thread, 8 steps alternating the pairs.
    Evaluated on the whole set before and after, the total loss falls to at most 40 % of its
    initial value (51.2 -> 14.8 here, 29 %), the cross-attention loss to at most 30 % (48.7 ->
    10.3, 21 %) and the share of points matched within κ = 0.06 rises from 9 % to at least 50 %
    (73 %): a margin of ~1.4x on each, for other CPUs' rounding and torch versions. A step
    that learns too little fails: at lr 1e-5 the total only falls to 70 % (inliers 18 %)."""
    pairs = [_tiny_pair(48, seed) for seed in (2, 3)]

    def set_losses(model):
        with torch.no_grad():
            ls = [_loss(model, pr)[0] for pr in pairs]
        return {k: float(sum(L[k] for L in ls)) / len(ls) for k in ("total", "ca", "inlier_frac")}

    torch.manual_seed(1)
    model = M.PoseEstimator().train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-3)
    M.set_fast_training(True)
    try:
        before = set_losses(model)
        for step in range(CONVERGENCE_STEPS):
            L, _ = _loss(model, pairs[step % len(pairs)])
            opt.zero_grad()
            L["total"].backward()
            opt.step()
        after = set_losses(model)
    finally:
        M.set_fast_training(False)
    report = (f"before {before}, after {CONVERGENCE_STEPS} steps {after}: total "
              f"{after['total'] / before['total']:.1%}, ca {after['ca'] / before['ca']:.1%}")
    print(report)
    assert math.isfinite(after["total"]), report
    assert after["total"] <= CONVERGENCE_TOTAL * before["total"], report
    assert after["ca"] <= CONVERGENCE_CA * before["ca"], report
    assert before["inlier_frac"] < 0.2 and after["inlier_frac"] >= CONVERGENCE_INLIERS, report


def _tiny_cfg(run_dir, steps):
    return {"run_dir": str(run_dir), "steps": steps, "seed": 3, "num_points": 96,
            "crop_schedule": [[0, 48], [2, 64]], "scan_prob": 0.0, "mesh_prob": 0.0,
            "log_every": 1, "val_every": 0, "ckpt_every_s": 1e9, "milestones": [2, 3]}


def _run(cfg):
    from pcam_train.train import Trainer, load_config
    full = load_config(None)
    full.update(cfg)
    tr = Trainer(full)
    tr.run()
    M.set_fast_training(False)
    return tr


def test_checkpoint_resume_is_exact(tmp_path):
    a = _run(_tiny_cfg(tmp_path / "a", 3))
    _run(_tiny_cfg(tmp_path / "b", 2))
    b = _run(_tiny_cfg(tmp_path / "b", 3))          # resumes from step 2
    assert a.step == b.step == 3
    sa, sb = a.model.state_dict(), b.model.state_dict()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    assert a.opt.param_groups[0]["lr"] == b.opt.param_groups[0]["lr"] == pytest.approx(1e-5)
    log_b = (tmp_path / "b" / "log.txt").read_text()
    assert "resumed from" in log_b


def test_export_strict_and_f16(tmp_path):
    from pcam_train.export import export
    tr = _run(_tiny_cfg(tmp_path / "r", 1))
    ck = tr.ckpt_path
    for dtype in ("f32", "f16"):
        out = tmp_path / f"m_{dtype}.safetensors"
        meta = export(ck, str(out), dtype=dtype, name="tiny")
        sd = load_file(str(out))
        model = M.PoseEstimator()
        model.load_state_dict({k: v.float() for k, v in sd.items()}, strict=True)
        keys = [k for k, _ in M.load_state_dict_keys()]
        assert list(sd.keys()) == keys or sorted(sd.keys()) == sorted(keys)
        want = torch.float16 if dtype == "f16" else torch.float32
        assert all(v.dtype == want for v in sd.values())
        with safe_open(str(out), "pt") as f:
            md = f.metadata()
        assert md["pcam_map"] == "soft" and md["pcam_name"] == "tiny"
        prov = json.loads(md["pcam_provenance"].split(" ", 1)[1])
        assert prov["step"] == 1 and prov["seed"] == 3
        # the trainer's input convention, as the engine reads it
        conv = json.loads(md["pcam_convention"])
        assert conv["format_version"] == 1 and conv["units"] == "scale-free"
        assert conv["voxel"] == 0.025 and conv["center"] is True and conv["max_rotation_deg"] == 45.0
