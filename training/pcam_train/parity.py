"""Export parity vectors for the Rust engine.

    python -m pcam_train.parity --out-dir tests/data          # from the repo root, PYTHONPATH=training

Writes ``parity_1024.safetensors`` (N = M = 1024) and ``parity_700x900.safetensors``
(N = 700, M = 900): synthetic weights (seed 1234), float32, eval mode, no grad, on partially
overlapping crops of the Stanford bunny (see :func:`make_pair`).  Tensor list in
:data:`TENSOR_DOC`.
"""

from __future__ import annotations

import argparse
import os
from typing import Dict, Optional, Tuple

import numpy as np
import torch
from safetensors.numpy import save_file

from .model import Geometry, PoseEstimator, knn
from .synthetic import synthetic_state_dict

WEIGHT_SEED = 1234
NUM_ROWS = 128
# The float32 results depend on how BLAS splits the work (differences ~1e-5 between 1 and 2
# threads), so the export always runs single-threaded; the regeneration test does the same.
PARITY_THREADS = 1
PHI_PERCENTILE = 70.0
BUNNY = "/work/shared/data/stanford_bunny/reconstruction/bun_zipper_res2.ply"

# (file name, N, M, cloud seed)
PAIRS = [
    ("parity_1024.safetensors", 1024, 1024, 101),
    ("parity_700x900.safetensors", 700, 900, 202),
]

TENSOR_DOC = """\
P (N,3) f32, Q (M,3) f32, R_gt (3,3) f32, t_gt (3,) f32 (Q = R_gt Q0 + t_gt),
nbr_P (N,32) i64, nbr_Q (M,32) i64, rows_P (128,) i64, rows_Q (128,) i64,
enc{l}_P / enc{l}_Q (128, C_l) f32, l=0..5, C = 32,32,64,64,128,128 (encoder output before the exchange),
xchg{l}_P / xchg{l}_Q (128, C_l) f32, l=0..4 (exchanged features X),
log_attention (128, M) f32 (rows rows_P of the summed row log-attention),
soft_matched (N,3), soft_weights_raw (N,), soft_weights (N,), soft_R (3,3), soft_t (3,),
sparse_argmax (N,) i64, sparse_matched (N,3), sparse_weights_raw (N,), sparse_weights (N,), sparse_R, sparse_t,
soft_phi (1,), soft_phi_weights (N,), soft_phi_R (3,3), soft_phi_t (3,),
{soft,sparse,soft_phi}_R64 (3,3) f64 and _t64 (3,) f64: the same Procrustes in float64 from the
reference's matches and normalised weights"""


def default_bunny_path() -> str:
    """$PCAM_BUNNY, else the shared copy of bun_zipper_res2.ply."""
    if os.environ.get("PCAM_BUNNY"):
        return os.environ["PCAM_BUNNY"]
    here = os.path.dirname(os.path.abspath(__file__))
    cand = os.path.join(here, "..", "..", "..", "shared", "data", "stanford_bunny", "reconstruction",
                        "bun_zipper_res2.ply")
    return BUNNY if os.path.exists(BUNNY) else os.path.normpath(cand)


def read_ascii_ply_vertices(path: str) -> np.ndarray:
    """x, y, z of every vertex of an ASCII PLY file, float64 (N, 3)."""
    with open(path, "r") as f:
        if f.readline().strip() != "ply":
            raise ValueError(f"{path}: not a PLY file")
        n_vertex = None
        props = []
        in_vertex = False
        fmt = None
        for line in f:
            tok = line.split()
            if not tok:
                continue
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                in_vertex = tok[1] == "vertex"
                if in_vertex:
                    n_vertex = int(tok[2])
            elif tok[0] == "property" and in_vertex:
                props.append(tok[-1])
            elif tok[0] == "end_header":
                break
        if fmt != "ascii":
            raise ValueError(f"{path}: only ascii PLY is supported (got {fmt})")
        if n_vertex is None:
            raise ValueError(f"{path}: no vertex element")
        rows = [f.readline().split() for _ in range(n_vertex)]
    data = np.array(rows, dtype=np.float64)
    cols = [props.index(c) for c in ("x", "y", "z")]
    return data[:, cols]


def rotation_xyz(ax: float, ay: float, az: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rx @ ry @ rz


def _nearest(points: np.ndarray, centre: np.ndarray, count: int) -> np.ndarray:
    d = ((points - centre) ** 2).sum(1)
    return np.argsort(d, kind="stable")[:count]


def _check_generic(cloud: np.ndarray, nbr_k: int = 32) -> None:
    """No duplicate points and no distance ties up to the (k+1)-th neighbour in any row."""
    if len(np.unique(cloud, axis=0)) != len(cloud):
        raise RuntimeError("duplicate points")
    c = cloud.astype(np.float32)
    dx = c[:, None, 0] - c[None, :, 0]
    dy = c[:, None, 1] - c[None, :, 1]
    dz = c[:, None, 2] - c[None, :, 2]
    d2 = (dx * dx + dy * dy) + dz * dz
    s = np.sort(d2, axis=1)[:, : nbr_k + 1]
    if not (np.diff(s, axis=1) > 0).all():
        raise RuntimeError("distance ties among the first k+1 neighbours")


def make_pair(n: int, m: int, seed: int, bunny_path: Optional[str] = None):
    """Partially overlapping bunny crops.

    The bunny vertices are centred (mean) and scaled into the unit sphere.  P is the n points
    nearest to a far point r1 (|r1| = 2) of one noisy copy (σ = 0.002), Q the m points nearest
    to r2 (|r2| = 2, 40-60° away from r1) of an independently noisy copy, each crop in random
    order; then Q ← R_gt Q + t_gt with Euler angles in [0, 45°] and |t_gt| ≤ 0.5.
    Returns float32 arrays P (n,3), Q (m,3), R_gt (3,3), t_gt (3,).
    """
    rng = np.random.default_rng(seed)
    v = read_ascii_ply_vertices(bunny_path or default_bunny_path())
    v = v - v.mean(0)
    v = v / np.linalg.norm(v, axis=1).max()
    v1 = v + 0.002 * rng.standard_normal(v.shape)
    v2 = v + 0.002 * rng.standard_normal(v.shape)
    d1 = rng.standard_normal(3)
    d1 /= np.linalg.norm(d1)
    perp = np.cross(d1, rng.standard_normal(3))
    perp /= np.linalg.norm(perp)
    theta = np.deg2rad(rng.uniform(40.0, 60.0))
    r1 = 2.0 * d1
    r2 = 2.0 * (np.cos(theta) * d1 + np.sin(theta) * perp)
    p = v1[_nearest(v1, r1, n)]
    q = v2[_nearest(v2, r2, m)]
    p = p[rng.permutation(n)]
    q = q[rng.permutation(m)]
    angles = rng.uniform(0.0, np.pi / 4, size=3)
    r_gt = rotation_xyz(*angles)
    tdir = rng.standard_normal(3)
    t_gt = tdir / np.linalg.norm(tdir) * rng.uniform(0.1, 0.5)
    q = q @ r_gt.T + t_gt
    p32, q32 = p.astype(np.float32), q.astype(np.float32)
    _check_generic(p32)
    _check_generic(q32)
    rows_p = np.sort(rng.choice(n, NUM_ROWS, replace=False)).astype(np.int64)
    rows_q = np.sort(rng.choice(m, NUM_ROWS, replace=False)).astype(np.int64)
    return p32, q32, r_gt.astype(np.float32), t_gt.astype(np.float32), rows_p, rows_q


def build_model(seed: int = WEIGHT_SEED) -> PoseEstimator:
    model = PoseEstimator(nb_encoders=6, sparse=False)
    model.load_state_dict(synthetic_state_dict(seed), strict=True)
    return model.eval()


def phi_of(w_raw: np.ndarray) -> np.float32:
    """70th percentile of the raw weights (numpy 'midpoint' rule: halfway between the two
    order statistics around the 70 % rank, which keeps φ as far as possible from any weight)."""
    return np.float32(np.percentile(w_raw.astype(np.float64), PHI_PERCENTILE, method="midpoint"))


def procrustes_f64(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Spec §8 in float64 with numpy: weighted means, H = Σ w (y−ȳ)(x−x̄)ᵀ, R = U diag(1,1,d) Vᵀ."""
    x = x.astype(np.float64)
    y = y.astype(np.float64)
    w = w.astype(np.float64)
    w = w / max(np.abs(w).sum(), 1e-12)
    xm = (w[:, None] * x).sum(0)
    ym = (w[:, None] * y).sum(0)
    h = ((y - ym) * w[:, None]).T @ (x - xm)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    r = u @ np.diag([1.0, 1.0, d]) @ vt
    return r, ym - r @ xm


@torch.no_grad()
def compute_pair(model: PoseEstimator, n: int, m: int, seed: int) -> Tuple[Dict[str, np.ndarray], Dict[str, str]]:
    p, q, r_gt, t_gt, rows_p, rows_q = make_pair(n, m, seed)
    pt, qt = torch.from_numpy(p), torch.from_numpy(q)
    nbr_p, nbr_q = knn(pt), knn(qt)
    P, Q = pt.T.unsqueeze(0), qt.T.unsqueeze(0)
    out = model(P, Q, nbr_p.unsqueeze(0), nbr_q.unsqueeze(0), both_directions=False,
                return_intermediates=True)
    t: Dict[str, np.ndarray] = {
        "P": p, "Q": q, "R_gt": r_gt, "t_gt": t_gt,
        "nbr_P": nbr_p.numpy(), "nbr_Q": nbr_q.numpy(),
        "rows_P": rows_p, "rows_Q": rows_q,
    }
    rp, rq = torch.from_numpy(rows_p), torch.from_numpy(rows_q)
    for l, (ep, eq) in enumerate(zip(out["E_P"], out["E_Q"])):
        t[f"enc{l}_P"] = ep[0].T[rp].numpy()
        t[f"enc{l}_Q"] = eq[0].T[rq].numpy()
    for l, (xp, xq) in enumerate(zip(out["X_P"], out["X_Q"])):
        t[f"xchg{l}_P"] = xp[0].T[rp].numpy()
        t[f"xchg{l}_Q"] = xq[0].T[rq].numpy()
    lam = out["log_attn"]
    t["log_attention"] = lam[0][rp].numpy()
    t["soft_matched"] = out["m_Q"][0].T.numpy()
    t["soft_weights_raw"] = out["w_raw"][0].numpy()
    t["soft_weights"] = out["w"][0].numpy()
    t["soft_R"] = out["R"][0].numpy()
    t["soft_t"] = out["t"][0].numpy()

    # sparse model: same matcher weights, hence the same Λ
    p_pm, q_pm = P.transpose(1, 2).contiguous(), Q.transpose(1, 2).contiguous()
    geom_p = Geometry.build(p_pm, nbr_p.unsqueeze(0))
    sp = model.head(p_pm, q_pm, geom_p, lam, sparse=True)
    t["sparse_argmax"] = sp["argmax"][0].numpy().astype(np.int64)
    t["sparse_matched"] = sp["m_Q"][0].T.numpy()
    t["sparse_weights_raw"] = sp["w_raw"][0].numpy()
    t["sparse_weights"] = sp["w"][0].numpy()
    t["sparse_R"] = sp["R"][0].numpy()
    t["sparse_t"] = sp["t"][0].numpy()

    phi = phi_of(t["soft_weights_raw"])
    ph = model.head(p_pm, q_pm, geom_p, lam, sparse=False, threshold=float(phi))
    t["soft_phi"] = np.array([phi], dtype=np.float32)
    t["soft_phi_weights"] = ph["w"][0].numpy()
    t["soft_phi_R"] = ph["R"][0].numpy()
    t["soft_phi_t"] = ph["t"][0].numpy()

    # The float32 SVD of the reference is itself only good to a few 0.01° on these ill-conditioned
    # random-weight poses; the same Procrustes in float64 from the same matches and weights is the
    # exact target the Rust side (float64 Procrustes) must reach within 1e-3°.
    for prefix, matched in (("soft", "soft_matched"), ("sparse", "sparse_matched"), ("soft_phi", "soft_matched")):
        r64, t64 = procrustes_f64(p, t[matched], t[f"{prefix}_weights"])
        t[f"{prefix}_R64"] = r64
        t[f"{prefix}_t64"] = t64

    t = {k: np.ascontiguousarray(v) for k, v in t.items()}
    w = t["soft_weights_raw"]
    kept = int((w > phi).sum())
    gap = float(np.min(np.abs(w.astype(np.float64) - float(phi))))
    meta = {
        "weight_seed": str(WEIGHT_SEED),
        "cloud_seed": str(seed),
        "N": str(n),
        "M": str(m),
        "num_neighbors": "32",
        "soft_phi": repr(float(phi)),
        "soft_phi_kept": str(kept),
        "soft_phi_min_gap": repr(gap),
        "torch_version": torch.__version__,
        "torch_threads": str(torch.get_num_threads()),
        "note": ("pcam_train.parity: synthetic weights (pcam_train.synthetic, seed 1234), float32, "
                 "eval mode, no grad. Stanford bunny crops (bun_zipper_res2), Q = R_gt Q0 + t_gt. "
                 "Per-row tensors are point-major at rows rows_P / rows_Q. log_attention = rows_P of "
                 "the summed row log-softmaxes (identical for soft and sparse). soft_phi = 70th "
                 "percentile (numpy 'midpoint') of soft_weights_raw; soft_phi_* = soft model with "
                 "threshold soft_phi (strict >). Weights *_weights are the L1-normalised ones used by "
                 "the SVD; *_weights_raw the sigmoid outputs. Tensors: " + TENSOR_DOC),
    }
    return t, meta


def export(out_dir: str, pairs=PAIRS) -> Dict[str, str]:
    os.makedirs(out_dir, exist_ok=True)
    saved_threads = torch.get_num_threads()
    torch.set_num_threads(PARITY_THREADS)
    try:
        model = build_model()
        written = {}
        for fname, n, m, seed in pairs:
            with torch.no_grad():
                tensors, meta = compute_pair(model, n, m, seed)
            path = os.path.join(out_dir, fname)
            save_file(tensors, path, metadata=meta)
            written[fname] = path
    finally:
        torch.set_num_threads(saved_threads)
    return written


def main(argv=None):
    ap = argparse.ArgumentParser(description="export PCAM parity vectors")
    ap.add_argument("--out-dir", default="tests/data")
    ap.add_argument("--only", choices=[p[0] for p in PAIRS], action="append",
                    help="export only this file (repeatable)")
    args = ap.parse_args(argv)
    pairs = [p for p in PAIRS if not args.only or p[0] in args.only]
    for fname, path in export(args.out_dir, pairs).items():
        print(f"wrote {path} ({os.path.getsize(path) / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
