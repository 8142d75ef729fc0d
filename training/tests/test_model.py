"""Tests of the PCAM PyTorch reference (run: ``cd training && python -m pytest -q``)."""

import json
import math
import os
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.numpy import load_file as load_np
from safetensors.torch import load_file as load_pt

import f32_error
from conftest import absent, present_or_absent
from pcam_train import convert, parity, synthetic
from pcam_train.model import (
    FKAConv, Geometry, InstanceNorm, PoseEstimator, estimate_rot_trans, filter_weights, knn,
    load_state_dict_keys, match_points, soft_map, weighted_procrustes)

torch.set_num_threads(1)

TRAINING = Path(__file__).resolve().parents[1]
REPO = TRAINING.parent
DATA = REPO / "tests" / "data"
KEYS_FILE = TRAINING / "pcam_train" / "state_dict_keys.txt"
SHARED_KEYS = REPO.parent / "shared" / "design" / "pcam-state-dict-keys.txt"


@pytest.fixture(scope="module")
def synth_sd():
    return synthetic.synthetic_state_dict(1234)


def random_rotation(gen):
    a = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    q, r = torch.linalg.qr(a)
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


# --------------------------------------------------------------------------------------------
# state dict
# --------------------------------------------------------------------------------------------

def test_state_dict_keys_and_shapes():
    ref = load_state_dict_keys(str(KEYS_FILE))
    assert len(ref) == 741
    sd = PoseEstimator().state_dict()
    assert [(k, tuple(v.shape)) for k, v in sd.items()] == ref
    assert sum(v.numel() for v in sd.values()) == 4_762_117
    assert all(v.dtype == torch.float32 for v in sd.values())
    model = PoseEstimator(sparse=True)
    assert list(model.state_dict()) == [k for k, _ in ref]
    assert len(list(model.buffers())) == 0
    radii = [(n, p) for n, p in model.named_parameters() if n.endswith("norm_radius")]
    assert len(radii) == 55 and all(not p.requires_grad for _, p in radii)
    # the committed copy must stay identical to the design file
    if present_or_absent("shared-data", SHARED_KEYS.exists(), f"no {SHARED_KEYS}"):
        assert KEYS_FILE.read_text() == SHARED_KEYS.read_text()


def test_strict_load_synthetic(synth_sd):
    model = PoseEstimator()
    res = model.load_state_dict(synth_sd, strict=True)
    assert not res.missing_keys and not res.unexpected_keys
    for k, v in model.state_dict().items():
        assert torch.equal(v, synth_sd[k])
    bad = OrderedDict(synth_sd)
    bad.pop("confid.cv4.network.bn2.bias")
    with pytest.raises(RuntimeError):
        PoseEstimator().load_state_dict(bad, strict=True)


# --------------------------------------------------------------------------------------------
# synthetic weights
# --------------------------------------------------------------------------------------------

def test_synthetic_probe():
    probe = json.loads((DATA / "synthetic_weights_probe.json").read_text())
    arrays = synthetic.synthetic_arrays(probe["seed"])
    assert probe["num_tensors"] == len(arrays) == 741
    import hashlib
    digest = hashlib.sha256()
    for entry, (key, arr) in zip(probe["tensors"], arrays.items()):
        assert entry["key"] == key
        assert entry["shape"] == list(arr.shape)
        flat = arr.reshape(-1)
        n = len(entry["first"])
        assert [repr(float(v)) for v in flat[:n]] == entry["first"]
        assert ["0x%08x" % int(b) for b in flat[:n].view(np.uint32)] == entry["first_bits"]
        assert math.fsum(flat.astype(np.float64).tolist()) == entry["sum"]
        digest.update(arr.astype("<f4").tobytes())
    assert digest.hexdigest() == probe["sha256_f32le"]


def test_synthetic_matches_scalar_definition():
    """The vectorised generator equals the literal Python-int definition."""
    entries = load_state_dict_keys(str(KEYS_FILE))
    shapes = dict(entries)
    arrays = synthetic.synthetic_arrays(77, entries)
    M = (1 << 64) - 1
    for k in (0, 3, 26, 27, 28, 29, 740):
        key, shape = entries[k]
        lo, hi = synthetic.value_range(key, shape, shapes)
        flat = arrays[key].reshape(-1)
        for e in sorted({0, min(1, len(flat) - 1), len(flat) // 2, len(flat) - 1}):
            state = (77 * 0x9E3779B97F4A7C15 + (k + 1) * 0xD1B54A32D192ED03 + e) & M
            u = float(synthetic.splitmix64_scalar(state) >> 11) * 2.0 ** -53
            assert flat[e] == np.float32(lo + (hi - lo) * u)
    # ranges of the special keys
    assert synthetic.value_range("a.conv.bias", (32,), {"a.conv.weight": (32, 64, 1)}) == \
        (-1 / 8, 1 / 8)
    assert synthetic.value_range("x.cv.weight", (32, 64, 1, 16), {})[1] == 1 / 32


# --------------------------------------------------------------------------------------------
# conversion
# --------------------------------------------------------------------------------------------

def test_convert_roundtrip(tmp_path, synth_sd):
    ckpt = tmp_path / "sparse_nbEnc_6_noBackprop_DistConf" / "check_point_last.pth"
    ckpt.parent.mkdir()
    torch.save({"epoch": 3, "net": synth_sd, "optimizer": {}, "scheduler": {}, "best_recall": 0.5,
                "best_rre": 1.0}, ckpt)
    out = tmp_path / "model.safetensors"
    convert.main([str(ckpt), "-o", str(out), "--name", "kitti-sparse"])
    back = load_pt(str(out))
    assert set(back) == set(synth_sd)
    for k, v in synth_sd.items():
        assert back[k].dtype == torch.float32 and torch.equal(back[k], v), k
    with safe_open(str(out), "pt") as f:
        meta = f.metadata()
    assert meta["format"] == "pt" and meta["pcam_map"] == "sparse"   # inferred from the path
    assert meta["pcam_num_neighbors"] == "32" and meta["pcam_nb_encoders"] == "6"
    assert meta["pcam_name"] == "kitti-sparse"
    assert convert.sha256_file(str(ckpt)) in meta["pcam_provenance"]
    assert str(ckpt) in meta["pcam_provenance"]

    # f16, from a bare state dict, explicit map
    bare = tmp_path / "bare.pt"
    torch.save(synth_sd, bare)
    out16 = tmp_path / "model16.safetensors"
    convert.main([str(bare), "-o", str(out16), "--dtype", "f16", "--map", "soft"])
    back16 = load_pt(str(out16))
    for k, v in synth_sd.items():
        assert back16[k].dtype == torch.float16 and torch.equal(back16[k], v.half()), k
    with safe_open(str(out16), "pt") as f:
        assert f.metadata()["pcam_map"] == "soft"

    # safetensors input round-trips too, and the result loads strictly
    out2 = tmp_path / "again.safetensors"
    convert.convert(str(out), str(out2))
    back2 = load_pt(str(out2))
    with safe_open(str(out2), "pt") as f:
        assert f.metadata()["pcam_map"] == "sparse"   # inherited from the input's metadata
    assert all(torch.equal(back2[k], v) for k, v in synth_sd.items())
    PoseEstimator().load_state_dict(back2, strict=True)

    # wrong shapes / missing keys are refused
    broken = OrderedDict(synth_sd)
    broken["confid.cv4.network.cv.weight"] = torch.zeros(2, 64, 1, 16)
    torch.save({"net": broken}, tmp_path / "broken.pth")
    with pytest.raises(ValueError):
        convert.convert(str(tmp_path / "broken.pth"), str(tmp_path / "x.safetensors"))


def test_synthetic_cli(tmp_path, synth_sd):
    out = tmp_path / "syn.safetensors"
    synthetic.main(["--seed", "1234", "-o", str(out)])
    back = load_pt(str(out))
    assert all(torch.equal(back[k], v) for k, v in synth_sd.items())
    with safe_open(str(out), "pt") as f:
        meta = f.metadata()
    assert meta["pcam_provenance"].startswith("synthetic seed=1234")
    assert meta["pcam_map"] == "soft" and meta["pcam_nb_encoders"] == "6"


# --------------------------------------------------------------------------------------------
# parity vectors
# --------------------------------------------------------------------------------------------

def _full_log_attention(t, rows=None):
    """Λ of the committed clouds with the synthetic weights (rows of it), for near-tie checks."""
    model = parity.build_model()
    P = torch.from_numpy(t["P"]).T[None]
    Q = torch.from_numpy(t["Q"]).T[None]
    with torch.no_grad():
        out = model(P, Q, torch.from_numpy(t["nbr_P"])[None], torch.from_numpy(t["nbr_Q"])[None],
                    both_directions=False)
    lam = out["log_attn"][0].numpy()
    return lam if rows is None else lam[rows]


def test_parity_regenerates(tmp_path):
    """The committed vectors are what pcam_train.parity computes today, within the float32
    error model of tests/f32_error.py (they were made on another CPU: torch's float32 sums are
    ordered differently on AVX-512 and AVX2), end to end and, for the head, stage by stage from
    the committed inputs."""
    bunny = parity.default_bunny_path()
    if not os.path.isfile(bunny):
        absent("shared-data", f"the clouds are crops of {bunny} (or $PCAM_BUNNY)")
    written = parity.export(str(tmp_path))
    model = parity.build_model()
    for fname, n, m, _ in parity.PAIRS:
        committed = DATA / fname
        assert committed.stat().st_size <= 3_000_000
        a, b = load_np(str(committed)), load_np(written[fname])
        assert list(sorted(a)) == list(sorted(b))
        for k in a:
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, (fname, k)
        for k in ("nbr_P", "nbr_Q", "rows_P", "rows_Q"):
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{fname}: {k}")
        lam_tol = f32_error.tolerance(f32_error.parity_rule("log_attention", n, m))
        flips = f32_error.argmax_flips(b["sparse_argmax"], a["sparse_argmax"],
                                       lambda rows: _full_log_attention(a, rows),
                                       lam_tol * float(np.abs(a["log_attention"]).max()))
        keys = [k for k in sorted(a) if a[k].dtype != np.int64
                and not (len(flips) and k in f32_error.SPARSE_HEAD)]
        checks = f32_error.compare_parity(b, a, n, m, keys) + f32_error.staged_head_errors(model, a)
        for c in checks:
            print(f"{fname}: {c}")
        f32_error.assert_checks(checks, fname)
        with safe_open(str(committed), "np") as f:
            ma = f.metadata()
        with safe_open(written[fname], "np") as f:
            mb = f.metadata()
        # (soft_phi, a percentile of the raw weights, is the tensor soft_phi checked above)
        for key in ("weight_seed", "N", "M"):
            assert ma[key] == mb[key]


def test_parity_file_contents():
    t = load_np(str(DATA / "parity_700x900.safetensors"))
    with safe_open(str(DATA / "parity_700x900.safetensors"), "np") as f:
        meta = f.metadata()
    n, m = int(meta["N"]), int(meta["M"])
    assert (n, m) == (700, 900) and meta["weight_seed"] == "1234"
    assert t["P"].shape == (n, 3) and t["Q"].shape == (m, 3)
    widths = [32, 32, 64, 64, 128, 128]
    for l, c in enumerate(widths):
        assert t[f"enc{l}_P"].shape == (128, c) and t[f"enc{l}_Q"].shape == (128, c)
        if l < 5:
            assert t[f"xchg{l}_P"].shape == (128, c) and t[f"xchg{l}_Q"].shape == (128, c)
    assert t["log_attention"].shape == (128, m)
    assert np.all(np.diff(t["rows_P"]) > 0) and np.all(np.diff(t["rows_Q"]) > 0)
    # neighbour tables are the knn of the stored clouds
    assert torch.equal(knn(torch.from_numpy(t["P"])), torch.from_numpy(t["nbr_P"]))
    assert torch.equal(knn(torch.from_numpy(t["Q"])), torch.from_numpy(t["nbr_Q"]))
    # sparse map is the row argmax of Λ, matched point = that Q row exactly
    np.testing.assert_array_equal(t["sparse_argmax"][t["rows_P"]], t["log_attention"].argmax(1))
    np.testing.assert_array_equal(t["sparse_matched"], t["Q"][t["sparse_argmax"]])
    # weights: normalised = raw / sum; φ strict
    w = t["soft_weights_raw"].astype(np.float64)
    np.testing.assert_allclose(t["soft_weights"], w / w.sum(), rtol=1e-5)
    phi = t["soft_phi"][0]
    assert float(phi) == float(meta["soft_phi"])
    kept = t["soft_weights_raw"] > phi
    assert 0.25 < kept.mean() < 0.35
    np.testing.assert_array_equal(t["soft_phi_weights"] > 0, kept)
    np.testing.assert_allclose(t["soft_phi_weights"], np.where(kept, w, 0) / w[kept].sum(), rtol=1e-5)
    for p in ("soft", "sparse", "soft_phi"):
        r = t[f"{p}_R"].astype(np.float64)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-5)
        assert abs(np.linalg.det(r) - 1) < 1e-5


def test_full_sparse_model_matches_parity(synth_sd):
    """A PoseEstimator(sparse=True) forward reproduces the sparse entries (built via head()),
    within the float32 error model of tests/f32_error.py."""
    t = load_np(str(DATA / "parity_700x900.safetensors"))
    n, m = len(t["P"]), len(t["Q"])
    model = PoseEstimator(sparse=True)
    model.load_state_dict(synth_sd, strict=True)
    model.eval()
    P = torch.from_numpy(t["P"]).T[None]
    Q = torch.from_numpy(t["Q"]).T[None]
    with torch.no_grad():
        out = model(P, Q, torch.from_numpy(t["nbr_P"])[None], torch.from_numpy(t["nbr_Q"])[None])
    assert "log_attn_col" not in out   # eval: only P->Q
    lam = out["log_attn"][0].numpy()
    new = {"log_attention": lam[t["rows_P"]], "sparse_matched": out["m_Q"][0].T.numpy(),
           "sparse_weights_raw": out["w_raw"][0].numpy(), "sparse_weights": out["w"][0].numpy(),
           "sparse_R": out["R"][0].numpy(), "sparse_t": out["t"][0].numpy()}
    lam_tol = f32_error.tolerance(f32_error.parity_rule("log_attention", n, m))
    flips = f32_error.argmax_flips(out["argmax"][0].numpy(), t["sparse_argmax"], lambda rows: lam[rows],
                                   lam_tol * float(np.abs(t["log_attention"]).max()))
    keys = ["log_attention"] + ([] if len(flips) else [k for k in new if k != "log_attention"])
    checks = f32_error.compare_parity(new, t, n, m, keys)
    for c in checks:
        print(c)
    f32_error.assert_checks(checks, "sparse forward")
    # the matched points are rows of Q: exact where the argmax agrees
    same = np.setdiff1d(np.arange(n), flips)
    np.testing.assert_array_equal(new["sparse_matched"][same], t["sparse_matched"][same])


# --------------------------------------------------------------------------------------------
# building blocks
# --------------------------------------------------------------------------------------------

def _small_cloud(n, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g)


def test_knn_naive():
    pts = _small_cloud(60, 0)
    nbr = knn(pts, k=32)
    assert nbr.dtype == torch.int64 and nbr.shape == (60, 32)
    assert torch.equal(nbr[:, 0], torch.arange(60))
    p = pts.numpy()
    for i in range(60):
        d = []
        for j in range(60):
            dx = np.float32(p[i, 0] - p[j, 0])
            dy = np.float32(p[i, 1] - p[j, 1])
            dz = np.float32(p[i, 2] - p[j, 2])
            d.append((np.float32(np.float32(dx * dx + dy * dy) + dz * dz), j))
        expect = [j for _, j in sorted(d)][:32]
        assert nbr[i].tolist() == expect
    # chunking does not change anything; ties keep the lower index first
    assert torch.equal(knn(pts, k=32, chunk=7), nbr)
    grid = torch.tensor([[float(i), 0.0, 0.0] for i in range(40)])
    row = knn(grid, k=32)[20].tolist()
    assert row[:3] == [20, 19, 21]


def test_instance_norm_matches_torch():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 50, 8, generator=g) * 3 + 1
    norm = InstanceNorm(8)
    with torch.no_grad():
        norm.weight.uniform_(0.5, 1.5, generator=g)
        norm.bias.uniform_(-1, 1, generator=g)
    ref = F.instance_norm(x.transpose(1, 2), weight=norm.weight, bias=norm.bias, eps=1e-5)
    torch.testing.assert_close(norm(x), ref.transpose(1, 2), rtol=1e-5, atol=1e-5)
    x4 = torch.randn(1, 40, 32, 16, generator=g)
    ref4 = F.instance_norm(x4.permute(0, 3, 1, 2), weight=norm.weight.repeat(2), bias=norm.bias.repeat(2),
                           eps=1e-5)
    norm16 = InstanceNorm(16)
    with torch.no_grad():
        norm16.weight.copy_(norm.weight.repeat(2))
        norm16.bias.copy_(norm.bias.repeat(2))
    torch.testing.assert_close(norm16(x4), ref4.permute(0, 2, 3, 1), rtol=1e-5, atol=1e-5)


def _fkaconv_reference(layer, x_cf, pts_cf, nbr):
    """Literal channel-first transcription of spec §2.2 using conv2d / instance_norm."""
    b, c, n = x_cf.shape
    k = nbr.shape[2]
    idx = nbr[0]
    X = x_cf[0][:, idx].unsqueeze(0)                          # (1, C, N, K)
    Y = pts_cf[0][:, idx].unsqueeze(0)                        # (1, 3, N, K)
    L = Y - pts_cf.unsqueeze(3)
    dist = torch.sqrt((L.detach() ** 2).sum(1))               # (1, N, K)
    Ln = L / layer.norm_radius
    dw = torch.sigmoid(-layer.alpha * dist + layer.beta)
    sw = dw.sum(2, keepdim=True)
    sw = sw + (sw == 0).float() + 1e-6
    dw = (dw / sw * k).unsqueeze(1)                           # (1, 1, N, K)
    h = torch.relu(F.instance_norm(F.conv2d(Ln, layer.fc1.weight), weight=layer.bn1.weight,
                                   bias=layer.bn1.bias, eps=1e-5))
    m = (h * dw).max(3, keepdim=True)[0].expand_as(h)
    h = torch.cat([h, m], 1)
    h = torch.relu(F.instance_norm(F.conv2d(h, layer.fc2.weight), weight=layer.bn2.weight,
                                   bias=layer.bn2.bias, eps=1e-5))
    m = (h * dw).max(3, keepdim=True)[0].expand_as(h)
    h = torch.cat([h, m], 1)
    wk = torch.relu(F.conv2d(h, layer.fc3.weight)) * dw       # (1, 16, N, K)
    z = torch.einsum("bcnk,bjnk->bcnj", X, wk)                # (1, C, N, 16)
    return F.conv2d(z, layer.cv.weight).squeeze(3)            # (1, C_out, N)


def test_fkaconv_matches_literal_reference():
    torch.manual_seed(0)
    n, cin, cout = 80, 12, 5
    pts = _small_cloud(n, 2)
    nbr = knn(pts)[None]
    layer = FKAConv(cin, cout)
    with torch.no_grad():
        layer.norm_radius.fill_(0.3)
        layer.alpha.fill_(1.3)
        layer.beta.fill_(0.7)
        for nrm in (layer.bn1, layer.bn2):
            nrm.weight.uniform_(0.5, 1.5)
            nrm.bias.uniform_(-0.3, 0.3)
    layer.eval()
    x = torch.randn(1, cin, n)
    geom = Geometry.build(pts[None], nbr)
    got = layer(x.transpose(1, 2), geom).transpose(1, 2)
    ref = _fkaconv_reference(layer, x, pts.T[None], nbr)
    torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5)


def test_norm_radius_train_update():
    pts = _small_cloud(64, 3)
    nbr = knn(pts)[None]
    geom = Geometry.build(pts[None], nbr)
    layer = FKAConv(4, 4)
    with torch.no_grad():
        layer.norm_radius.fill_(0.5)
    x = torch.randn(1, 64, 4)
    d = torch.sqrt(((pts[nbr[0]] - pts[:, None, :]) ** 2).sum(-1))
    mean_radius = d.max(1).values.mean()
    expected = 0.9 * 0.5 + 0.1 * mean_radius
    layer.train()
    y_train = layer(x, geom)
    assert torch.allclose(layer.norm_radius, expected.reshape(1), rtol=1e-6)
    assert layer.norm_radius.grad is None and not layer.norm_radius.requires_grad
    # the train-mode pass normalised with the updated radius
    layer.eval()
    y_eval = layer(x, geom)
    torch.testing.assert_close(y_train, y_eval, rtol=0, atol=0)
    assert torch.allclose(layer.norm_radius, expected.reshape(1), rtol=1e-6)   # eval: no update
    # second train pass: updated again from the current value
    layer.train()
    layer(x, geom)
    assert torch.allclose(layer.norm_radius, (0.9 * expected + 0.1 * mean_radius).reshape(1), rtol=1e-6)


def test_training_forward_both_directions(synth_sd):
    model = PoseEstimator()
    model.load_state_dict(synth_sd, strict=True)
    model.train()
    n, m = 40, 48
    p, q = _small_cloud(n, 4), _small_cloud(m, 5)
    out = model(p.T[None], q.T[None], knn(p)[None], knn(q)[None], return_intermediates=True)
    assert out["log_attn"].shape == (1, n, m) and out["log_attn_col"].shape == (1, n, m)
    assert out["m_Q"].shape == (1, 3, n) and out["m_P"].shape == (1, 3, m)
    assert out["w_raw"].shape == (1, n) and out["w_Q_raw"].shape == (1, m)
    assert len(out["E_P"]) == 6 and len(out["X_P"]) == 5
    assert out["E_Q"][5].shape == (1, 128, m) and out["X_Q"][4].shape == (1, 128, m)
    loss = -out["log_attn"].mean() - out["log_attn_col"].mean() + out["w_raw"].mean() + out["w_Q_raw"].mean()
    loss.backward()
    assert model.matcher.encoders[0].layers[0].enc1.network.cv.weight.grad is not None
    assert model.confid.cv4.network.alpha.grad is not None
    assert all(p.grad is None for n_, p in model.named_parameters() if n_.endswith("norm_radius"))
    # radius moved in train mode (it started at the synthetic value)
    r0 = synth_sd["matcher.encoders.0.layers.0.enc1.network.norm_radius"]
    assert not torch.equal(model.matcher.encoders[0].layers[0].enc1.network.norm_radius, r0)


def test_soft_map_clamp_and_sparse():
    lam = torch.tensor([[[-200.0, -210.0, -205.0], [-1.0, -2.0, -0.5]]])
    a = soft_map(lam)
    assert torch.equal(a[0, 0], torch.zeros(3))          # exp underflows to 0, denominator clamped
    torch.testing.assert_close(a[0, 1].sum(), torch.tensor(1.0))
    q = torch.tensor([[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]])
    m, idx = match_points(lam, q, sparse=False)
    assert torch.equal(m[0, 0], torch.zeros(3))
    m, idx = match_points(torch.tensor([[[0.0, 1.0, 1.0]]]), q, sparse=True)
    assert idx.tolist() == [[1]] and torch.equal(m[0, 0], q[0, 1])   # first index on ties


def test_procrustes_recovers_rigid_motion():
    gen = torch.Generator().manual_seed(7)
    for trial in range(5):
        r_true = random_rotation(gen).float()
        t_true = torch.randn(3, generator=gen)
        x = torch.randn(1, 3, 200, generator=gen)
        y = r_true @ x + t_true.view(1, 3, 1)
        w = torch.rand(1, 200, generator=gen) + 0.1
        r, t, wn = estimate_rot_trans(x, y, w)
        torch.testing.assert_close(r[0], r_true, atol=1e-5, rtol=0)
        torch.testing.assert_close(t[0], t_true, atol=1e-5, rtol=0)
        torch.testing.assert_close(wn.sum(), torch.tensor(1.0))
        torch.testing.assert_close(r[0] @ r[0].T, torch.eye(3), atol=1e-5, rtol=0)
        assert abs(torch.det(r[0].double()).item() - 1.0) < 1e-5
    # outliers below φ (strict) and outside top-N are ignored
    y_bad = y.clone()
    y_bad[..., :50] += 5 * torch.randn(1, 3, 50, generator=gen)
    w = torch.full((1, 200), 0.9)
    w[:, :50] = 0.3
    r, t, wn = estimate_rot_trans(x, y_bad, w, threshold=0.3)
    assert torch.all(wn[:, :50] == 0)
    torch.testing.assert_close(r[0], r_true, atol=1e-5, rtol=0)
    w2 = torch.linspace(0.1, 1.0, 200).view(1, 200)   # the 50 outliers have the smallest weights
    r, t, wn = estimate_rot_trans(x, y_bad, w2, top_n=150)
    assert int((wn > 0).sum()) == 150 and torch.all(wn[:, :50] == 0)
    torch.testing.assert_close(r[0], r_true, atol=1e-5, rtol=0)
    # a reflection-like cross-covariance still yields a proper rotation
    xr = torch.randn(1, 3, 30, generator=gen)
    yr = xr * torch.tensor([1.0, 1.0, -1.0]).view(1, 3, 1)
    r, _ = weighted_procrustes(xr, yr, torch.full((1, 30), 1 / 30))
    assert abs(torch.det(r[0].double()).item() - 1.0) < 1e-5
    # degenerate: nothing survives φ -> weights all zero, no NaN
    wn = filter_weights(torch.full((1, 10), 0.2), threshold=0.5)
    assert torch.equal(wn, torch.zeros(1, 10))
