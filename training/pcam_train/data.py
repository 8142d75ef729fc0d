"""Training / validation data for PCAM (spec §10-§11).

Everything here is numpy (float64 geometry, float32 at the network boundary) plus torch for the
brute-force nearest-neighbour searches.  No third-party geometry libraries are needed.

Contents
--------
* Mesh I/O: :func:`read_off`, :func:`read_obj` (polygons are fan-triangulated, so suzanne's quads
  work), :func:`read_ply_xyz` (binary little-endian / ASCII PLY vertices).
* :func:`sample_surface`: area-weighted uniform sampling of a triangle mesh.
* Procedural meshes of many kinds with a category label (:data:`PROCEDURAL_CATEGORIES`,
  :func:`procedural_mesh`).
* :func:`modelnet_pair`: PRNet's partial-to-partial protocol (spec §11.3).
* :func:`scan_crop_pair`: two overlapping crops of one real scan under a random rigid motion.
* :func:`bunny_val_pairs`: the true Stanford bunny scan pairs with GT (validation).
* :class:`ThreeDMatchPairs` and :class:`KittiPairs`: loaders for the DGR-preprocessed 3DMatch
  npz files and the KITTI odometry layout (spec §11.1-§11.2), for users who have those data sets.
* :func:`ground_truth_matches`: mutual nearest neighbours (spec §10, no distance threshold).

A *pair* is a dict with float32 ``P (N,3)``, ``Q (M,3)``, ``R (3,3)``, ``t (3,)`` such that
``Q ≈ R P + t`` on the overlap, plus ``name`` and, once :func:`prepare` ran, the 32-NN tables
``nbr_P``, ``nbr_Q`` and the GT match index arrays ``gt_i``, ``gt_j``.
"""

from __future__ import annotations

import glob
import math
import os
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from .model import NUM_NEIGHBORS, knn

DATA_ROOT = os.environ.get("PCAM_DATA", "/work/shared/data")

Pair = Dict[str, object]

# ---------------------------------------------------------------------------------------------
# mesh / point-cloud I/O
# ---------------------------------------------------------------------------------------------


def _fan(face: Sequence[int]) -> List[Tuple[int, int, int]]:
    return [(face[0], face[i], face[i + 1]) for i in range(1, len(face) - 1)]


def read_off(path: str) -> Tuple[np.ndarray, np.ndarray]:
    """Vertices (V,3) float64 and triangles (F,3) int64 of an OFF file (polygons fan-split).

    Accepts the ModelNet quirk where the counts follow ``OFF`` on the same line."""
    with open(path) as f:
        tokens_lines = [ln.split("#", 1)[0].split() for ln in f]
    lines = [t for t in tokens_lines if t]
    head = lines[0]
    if head[0].upper().startswith("OFF") and len(head[0]) > 3:      # 'OFF490 518 0'
        counts = [head[0][3:]] + head[1:]
        body = lines[1:]
    elif head[0].upper() == "OFF" and len(head) > 1:
        counts = head[1:]
        body = lines[1:]
    elif head[0].upper() == "OFF":
        counts = lines[1]
        body = lines[2:]
    else:
        raise ValueError(f"{path}: not an OFF file")
    nv, nf = int(counts[0]), int(counts[1])
    verts = np.array([[float(x) for x in body[i][:3]] for i in range(nv)], dtype=np.float64)
    tris: List[Tuple[int, int, int]] = []
    for i in range(nv, nv + nf):
        row = body[i]
        k = int(row[0])
        tris.extend(_fan([int(x) for x in row[1:1 + k]]))
    return verts, np.array(tris, dtype=np.int64).reshape(-1, 3)


def read_obj(path: str) -> Tuple[np.ndarray, np.ndarray]:
    """Vertices and fan-triangulated faces of a Wavefront OBJ (``v``/``f`` records only)."""
    verts: List[List[float]] = []
    tris: List[Tuple[int, int, int]] = []
    with open(path) as f:
        for ln in f:
            parts = ln.split()
            if not parts:
                continue
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
            elif parts[0] == "f":
                idx = []
                for p in parts[1:]:
                    v = int(p.split("/")[0])
                    idx.append(v - 1 if v > 0 else len(verts) + v)
                tris.extend(_fan(idx))
    return np.asarray(verts, dtype=np.float64), np.array(tris, dtype=np.int64).reshape(-1, 3)


def read_mesh(path: str) -> Tuple[np.ndarray, np.ndarray]:
    if path.lower().endswith(".off"):
        return read_off(path)
    if path.lower().endswith(".obj"):
        return read_obj(path)
    if path.lower().endswith(".ply"):
        return read_ply_mesh(path)
    raise ValueError(f"unsupported mesh format: {path}")


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}


def _ply_header(f):
    fmt = None
    elements = []   # [name, count, [(prop, type) | ('list', cnt_t, item_t, name)]]
    while True:
        line = f.readline().decode("ascii", "replace").strip()
        if line.startswith("format"):
            fmt = line.split()[1]
        elif line.startswith("element"):
            _, name, cnt = line.split()
            elements.append([name, int(cnt), []])
        elif line.startswith("property"):
            parts = line.split()
            if parts[1] == "list":
                elements[-1][2].append(("list", parts[2], parts[3], parts[4]))
            else:
                elements[-1][2].append((parts[2], parts[1]))
        elif line == "end_header":
            return fmt, elements
        elif not line and f.tell() > 1 << 16:
            raise ValueError("PLY header without end_header")


def read_ply(path: str) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """(vertices (V, 3) float64, triangles (F, 3) or None) of a PLY file (binary LE or ASCII)."""
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise ValueError(f"{path}: not a PLY file")
        fmt, elements = _ply_header(f)
        verts = None
        tris: Optional[List[Tuple[int, int, int]]] = None
        if fmt == "ascii":
            rest = f.read().decode("ascii", "replace").split("\n")
            pos = 0
            for name, cnt, props in elements:
                rows = rest[pos:pos + cnt]
                pos += cnt
                if name == "vertex":
                    names = [p[0] for p in props]
                    ix = [names.index(c) for c in ("x", "y", "z")]
                    arr = np.array([[float(r.split()[i]) for i in ix] for r in rows])
                    verts = arr.reshape(-1, 3)
                elif name == "face":
                    tris = []
                    for r in rows:
                        vals = [int(float(x)) for x in r.split()]
                        tris.extend(_fan(vals[1:1 + vals[0]]))
        elif fmt == "binary_little_endian":
            for name, cnt, props in elements:
                if any(p[0] == "list" for p in props):
                    if len(props) != 1:
                        raise ValueError("only single-list elements are supported")
                    _, ct, it, _n = props[0]
                    ct_d, it_d = np.dtype("<" + _PLY_TYPES[ct]), np.dtype("<" + _PLY_TYPES[it])
                    out = []
                    for _ in range(cnt):
                        k = int(np.frombuffer(f.read(ct_d.itemsize), ct_d)[0])
                        vals = np.frombuffer(f.read(it_d.itemsize * k), it_d).astype(np.int64)
                        out.extend(_fan(list(vals)))
                    if name == "face":
                        tris = out
                else:
                    dt = np.dtype([(p[0], "<" + _PLY_TYPES[p[1]]) for p in props])
                    arr = np.frombuffer(f.read(dt.itemsize * cnt), dtype=dt, count=cnt)
                    if name == "vertex":
                        verts = np.stack([arr["x"], arr["y"], arr["z"]], 1).astype(np.float64)
        else:
            raise ValueError(f"{path}: unsupported PLY format {fmt}")
    if verts is None:
        raise ValueError(f"{path}: no vertex element")
    t = None if tris is None else np.array(tris, dtype=np.int64).reshape(-1, 3)
    return verts, t


def read_ply_xyz(path: str) -> np.ndarray:
    return read_ply(path)[0]


def read_ply_mesh(path: str) -> Tuple[np.ndarray, np.ndarray]:
    v, t = read_ply(path)
    if t is None:
        raise ValueError(f"{path}: PLY has no faces")
    return v, t


# ---------------------------------------------------------------------------------------------
# geometry helpers
# ---------------------------------------------------------------------------------------------


def sample_surface(verts: np.ndarray, tris: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniformly on the surface (triangles chosen by area, uniform barycentrics)."""
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tot = area.sum()
    if not np.isfinite(tot) or tot <= 0:
        raise ValueError("mesh has zero area")
    idx = rng.choice(len(tris), size=n, p=area / tot)
    u = rng.random(n)
    v = rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return a[idx] + u[:, None] * (b[idx] - a[idx]) + v[:, None] * (c[idx] - a[idx])


def normalize_unit_sphere(pts: np.ndarray) -> np.ndarray:
    """Centre on the mean and scale so the farthest point is at distance 1."""
    c = pts - pts.mean(0, keepdims=True)
    r = np.sqrt((c * c).sum(1)).max()
    return c / max(r, 1e-12)


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def random_rotation(rng: np.random.Generator, max_angle: float = math.pi) -> np.ndarray:
    """Rotation about a uniform random axis by an angle uniform in [0, max_angle]."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis) + 1e-12
    ang = rng.uniform(0, max_angle)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(ang) * k + (1 - math.cos(ang)) * (k @ k)


def voxel_downsample(pts: np.ndarray, voxel: float, rng: Optional[np.random.Generator] = None) -> np.ndarray:
    """One point per occupied voxel ``floor(x / voxel)`` (a random one if rng, else the first)."""
    keys = np.floor(pts / voxel).astype(np.int64)
    if rng is not None:
        perm = rng.permutation(len(pts))
        pts, keys = pts[perm], keys[perm]
    _, first = np.unique(keys, axis=0, return_index=True)
    return pts[np.sort(first)]


def nearest_k_to(pts: np.ndarray, point: np.ndarray, k: int) -> np.ndarray:
    """The k points of ``pts`` nearest to ``point`` (kept in their original order)."""
    d = ((pts - point[None]) ** 2).sum(1)
    k = min(k, len(pts))
    idx = np.argpartition(d, k - 1)[:k]
    return pts[np.sort(idx)]


def nn_index(src: torch.Tensor, dst: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    """Index of the nearest ``dst`` point for every ``src`` point (exact, brute force)."""
    out = torch.empty(src.shape[0], dtype=torch.int64)
    for s in range(0, src.shape[0], chunk):
        d = torch.cdist(src[s:s + chunk].double(), dst.double())
        out[s:s + chunk] = d.argmin(1)
    return out


def ground_truth_matches(P: np.ndarray, Q: np.ndarray, R: np.ndarray, t: np.ndarray):
    """Mutual nearest neighbours between R P + t and Q (spec §10).

    Returns (gt_i, gt_j) int64 arrays: T[gt_i[k], gt_j[k]] = 1."""
    pt = torch.from_numpy(np.asarray(P, np.float64) @ np.asarray(R, np.float64).T + np.asarray(t, np.float64))
    q = torch.from_numpy(np.asarray(Q, np.float64))
    j_of_i = nn_index(pt, q)
    i_of_j = nn_index(q, pt)
    i = torch.arange(pt.shape[0])
    mutual = i_of_j[j_of_i] == i
    return i[mutual].numpy(), j_of_i[mutual].numpy()


def prepare(pair: Pair, k: int = NUM_NEIGHBORS) -> Pair:
    """Adds float32 P/Q, the k-NN tables (spec §1) and the GT mutual-NN matches."""
    P = np.ascontiguousarray(pair["P"], dtype=np.float32)
    Q = np.ascontiguousarray(pair["Q"], dtype=np.float32)
    pair["P"], pair["Q"] = P, Q
    pair["R"] = np.asarray(pair["R"], dtype=np.float64)
    pair["t"] = np.asarray(pair["t"], dtype=np.float64)
    pair["nbr_P"] = knn(torch.from_numpy(P), k).numpy()
    pair["nbr_Q"] = knn(torch.from_numpy(Q), k).numpy()
    gi, gj = ground_truth_matches(P, Q, pair["R"], pair["t"])
    pair["gt_i"], pair["gt_j"] = gi, gj
    return pair


# ---------------------------------------------------------------------------------------------
# procedural meshes
# ---------------------------------------------------------------------------------------------


def grid_mesh(fn: Callable[[np.ndarray, np.ndarray], np.ndarray], nu: int, nv: int,
              wrap_u: bool = False, wrap_v: bool = False) -> Tuple[np.ndarray, np.ndarray]:
    """Triangulated parametric surface; fn(u, v) with u, v in [0, 1] -> (..., 3)."""
    us = np.linspace(0, 1, nu, endpoint=not wrap_u)
    vs = np.linspace(0, 1, nv, endpoint=not wrap_v)
    uu, vv = np.meshgrid(us, vs, indexing="ij")
    verts = fn(uu, vv).reshape(-1, 3)
    tris = []
    iu_max = nu if wrap_u else nu - 1
    iv_max = nv if wrap_v else nv - 1
    for i in range(iu_max):
        for j in range(iv_max):
            a = i * nv + j
            b = ((i + 1) % nu) * nv + j
            c = ((i + 1) % nu) * nv + (j + 1) % nv
            d = i * nv + (j + 1) % nv
            tris.append((a, b, c))
            tris.append((a, c, d))
    return verts, np.array(tris, dtype=np.int64)


def merge_meshes(meshes: Sequence[Tuple[np.ndarray, np.ndarray]]) -> Tuple[np.ndarray, np.ndarray]:
    vs, ts, off = [], [], 0
    for v, t in meshes:
        vs.append(v)
        ts.append(t + off)
        off += len(v)
    return np.concatenate(vs, 0), np.concatenate(ts, 0)


def _box(rng, size=None):
    s = rng.uniform(0.3, 1.0, 3) if size is None else np.asarray(size)
    # six faces as grids so that later deformations bend them smoothly
    faces = []
    for axis in range(3):
        for sign in (-1, 1):
            def f(u, v, axis=axis, sign=sign):
                out = np.zeros(u.shape + (3,))
                a1, a2 = [a for a in range(3) if a != axis]
                out[..., axis] = sign * s[axis] / 2
                out[..., a1] = (u - 0.5) * s[a1]
                out[..., a2] = (v - 0.5) * s[a2]
                return out
            faces.append(grid_mesh(f, 6, 6))
    return merge_meshes(faces)


def _disk(radius_fn, z, n=32, flip=False):
    """Fan-triangulated star-shaped planar polygon at height z."""
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = radius_fn(th)
    v = np.concatenate([[[0.0, 0.0, z]], np.stack([r * np.cos(th), r * np.sin(th), np.full(n, z)], 1)])
    t = np.array([(0, 1 + i, 1 + (i + 1) % n) for i in range(n)], dtype=np.int64)
    if flip:
        t = t[:, [0, 2, 1]]
    return v, t


def _cylinder(rng, cone=False):
    r0 = rng.uniform(0.2, 0.6)
    r1 = rng.uniform(0.0, 0.2) if cone else r0 * rng.uniform(0.7, 1.3)
    h = rng.uniform(0.4, 1.5)
    ex = rng.uniform(0.6, 1.0)          # elliptic section

    def f(u, v):
        th = 2 * np.pi * u
        r = r0 + (r1 - r0) * v
        return np.stack([r * np.cos(th), ex * r * np.sin(th), (v - 0.5) * h], -1)
    parts = [grid_mesh(f, 32, 8, wrap_u=True)]
    bottom = _disk(lambda th: r0 + 0 * th, -h / 2, flip=True)
    bottom[0][:, 1] *= ex
    parts.append(bottom)
    if r1 > 0.02:
        top = _disk(lambda th: r1 + 0 * th, h / 2)
        top[0][:, 1] *= ex
        parts.append(top)
    return merge_meshes(parts)


def _torus(rng):
    big = rng.uniform(0.35, 0.6)
    small = rng.uniform(0.08, 0.3) * big / 0.5
    squash = rng.uniform(0.5, 1.0)

    def f(u, v):
        a, b = 2 * np.pi * u, 2 * np.pi * v
        rr = big + small * np.cos(b)
        return np.stack([rr * np.cos(a), rr * np.sin(a), squash * small * np.sin(b)], -1)
    return grid_mesh(f, 40, 16, wrap_u=True, wrap_v=True)


def _superquadric(rng, e1=None, e2=None):
    ax = rng.uniform(0.3, 1.0, 3)
    e1 = rng.uniform(0.2, 2.0) if e1 is None else e1
    e2 = rng.uniform(0.2, 2.0) if e2 is None else e2

    def spow(x, e):
        return np.sign(x) * np.abs(x) ** e

    def f(u, v):
        eta = (v - 0.5) * np.pi
        om = 2 * np.pi * u
        ce, se = np.cos(eta), np.sin(eta)
        return np.stack([ax[0] * spow(ce, e1) * spow(np.cos(om), e2),
                         ax[1] * spow(ce, e1) * spow(np.sin(om), e2),
                         ax[2] * spow(se, e1)], -1)
    return grid_mesh(f, 40, 21, wrap_u=True)


def _ellipsoid(rng):
    return _superquadric(rng, 1.0, 1.0)


def _random_polygon_radius(rng, n_lobes=None, gear=False):
    if gear:
        teeth = int(rng.integers(6, 16))
        r_in, r_out = rng.uniform(0.35, 0.5), rng.uniform(0.55, 0.8)

        def rf(th):
            s = (np.sin(teeth * th) > 0).astype(float)
            return r_in + (r_out - r_in) * s
        return rf
    k = int(rng.integers(3, 9)) if n_lobes is None else n_lobes
    amps = rng.uniform(0.0, 0.25, k) / np.arange(1, k + 1)
    phs = rng.uniform(0, 2 * np.pi, k)
    base = rng.uniform(0.4, 0.7)

    def rf(th):
        r = base + sum(a * np.cos((i + 1) * th + p) for i, (a, p) in enumerate(zip(amps, phs)))
        return np.maximum(r, 0.1)
    return rf


def _extrusion(rng, gear=False):
    rf = _random_polygon_radius(rng, gear=gear)
    h = rng.uniform(0.2, 1.0)
    n = 120 if gear else 48
    twist = rng.uniform(-0.6, 0.6) if not gear else 0.0

    def f(u, v):
        th = 2 * np.pi * u
        r = rf(th)
        a = th + twist * v
        return np.stack([r * np.cos(a), r * np.sin(a), (v - 0.5) * h], -1)
    side = grid_mesh(f, n, 4, wrap_u=True)
    bottom = _disk(rf, -h / 2, n=n, flip=True)
    top_v, top_t = _disk(rf, h / 2, n=n)
    c, s = math.cos(twist), math.sin(twist)
    top_v = top_v @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    return merge_meshes([side, bottom, (top_v, top_t)])


def _heightfield(rng):
    k = int(rng.integers(2, 7))
    cx, cy = rng.uniform(-0.5, 0.5, k), rng.uniform(-0.5, 0.5, k)
    amp = rng.uniform(-0.5, 0.5, k)
    wid = rng.uniform(0.1, 0.4, k)
    sx, sy = rng.uniform(0.7, 1.0), rng.uniform(0.7, 1.0)

    def f(u, v):
        x, y = (u - 0.5) * 2 * sx, (v - 0.5) * 2 * sy
        z = sum(a * np.exp(-((x - px) ** 2 + (y - py) ** 2) / (2 * w * w))
                for a, px, py, w in zip(amp, cx, cy, wid))
        return np.stack([x, y, z], -1)
    return grid_mesh(f, 40, 40)


def _random_pose_mesh(m, rng, scale):
    v, t = m
    R = random_rotation(rng)
    return (v * scale) @ R.T + rng.uniform(-0.6, 0.6, 3), t


def _union(rng):
    makers = [_box, _cylinder, lambda r: _cylinder(r, cone=True), _ellipsoid, _superquadric]
    k = int(rng.integers(2, 5))
    parts = []
    for _ in range(k):
        mk = makers[int(rng.integers(len(makers)))]
        parts.append(_random_pose_mesh(mk(rng), rng, rng.uniform(0.4, 1.0)))
    return merge_meshes(parts)


def _table_like(rng):
    """A slab on 3-4 legs (furniture-like assembly)."""
    w, d = rng.uniform(0.8, 1.6), rng.uniform(0.5, 1.2)
    th = rng.uniform(0.04, 0.15)
    hgt = rng.uniform(0.4, 1.2)
    leg = rng.uniform(0.04, 0.12)
    top_v, top_t = _box(rng, (w, d, th))
    parts = [(top_v + [0, 0, hgt], top_t)]
    n_leg = 4 if rng.random() < 0.8 else 3
    corners = [(-1, -1), (1, -1), (1, 1), (-1, 1)][:n_leg]
    inset = rng.uniform(0.0, 0.15)
    for sx, sy in corners:
        lv, lt = _box(rng, (leg, leg, hgt))
        parts.append((lv + [sx * (w / 2 - inset - leg), sy * (d / 2 - inset - leg), hgt / 2], lt))
    if rng.random() < 0.5:   # back panel (chair / monitor / shelf look)
        bv, bt = _box(rng, (w, th, rng.uniform(0.3, 1.0)))
        parts.append((bv + [0, d / 2, hgt + 0.3], bt))
    return merge_meshes(parts)


def _tube(rng):
    """Swept circle along a random smooth 3-D curve (pipes, handles, springs)."""
    k = int(rng.integers(2, 5))
    coef = rng.normal(scale=0.5, size=(k, 3, 2))
    rad = rng.uniform(0.05, 0.15)

    def curve(s):
        out = np.zeros(s.shape + (3,))
        for i in range(k):
            out += coef[i, :, 0] * np.sin((i + 1) * np.pi * s)[..., None] \
                + coef[i, :, 1] * np.cos((i + 1) * np.pi * s)[..., None] / (i + 1)
        return out

    def f(u, v):
        c = curve(v)
        eps = 1e-3
        tan = curve(np.clip(v + eps, 0, 1)) - curve(np.clip(v - eps, 0, 1))
        tan /= np.linalg.norm(tan, axis=-1, keepdims=True) + 1e-12
        ref = np.array([0.3, 0.5, 0.81])
        n1 = np.cross(tan, ref)
        n1 /= np.linalg.norm(n1, axis=-1, keepdims=True) + 1e-12
        n2 = np.cross(tan, n1)
        a = 2 * np.pi * u
        return c + rad * (np.cos(a)[..., None] * n1 + np.sin(a)[..., None] * n2)
    return grid_mesh(f, 12, 60, wrap_u=True)


def _deform(mesh, rng):
    """Random anisotropic scale, taper, bend and twist (breaks symmetries)."""
    v, t = mesh
    v = normalize_unit_sphere(v) * rng.uniform(0.7, 1.3, 3)
    if rng.random() < 0.5:   # taper along z
        k = rng.uniform(-0.4, 0.4)
        v[:, :2] *= (1 + k * v[:, 2:3])
    if rng.random() < 0.4:   # bend around y
        k = rng.uniform(-0.5, 0.5)
        v[:, 0] += k * v[:, 2] ** 2
    if rng.random() < 0.3:   # twist around z
        k = rng.uniform(-0.8, 0.8)
        a = k * v[:, 2]
        x, y = v[:, 0].copy(), v[:, 1].copy()
        v[:, 0], v[:, 1] = np.cos(a) * x - np.sin(a) * y, np.sin(a) * x + np.cos(a) * y
    return v @ random_rotation(rng).T, t


PROCEDURAL_MAKERS: Dict[str, Callable] = {
    "box": _box,
    "cylinder": _cylinder,
    "cone": lambda rng: _cylinder(rng, cone=True),
    "torus": _torus,
    "ellipsoid": _ellipsoid,
    "superquadric": _superquadric,
    "union": _union,
    "extrusion": _extrusion,
    "gear": lambda rng: _extrusion(rng, gear=True),
    "heightfield": _heightfield,
    "table": _table_like,
    "tube": _tube,
}
PROCEDURAL_CATEGORIES = list(PROCEDURAL_MAKERS)
# held-out procedural categories ("unseen categories" validation split)
VAL_CATEGORIES = ("torus", "gear", "tube")
TRAIN_CATEGORIES = tuple(c for c in PROCEDURAL_CATEGORIES if c not in VAL_CATEGORIES)


def procedural_mesh(category: str, rng: np.random.Generator, deform: bool = True):
    m = PROCEDURAL_MAKERS[category](rng)
    return _deform(m, rng) if deform else m


# ---------------------------------------------------------------------------------------------
# ModelNet-style pairs (PRNet protocol, spec §11.3)
# ---------------------------------------------------------------------------------------------


def prnet_crop(pts: np.ndarray, far: np.ndarray, k: int) -> np.ndarray:
    return nearest_k_to(pts, far, k)


def modelnet_pair(points: np.ndarray, rng: np.random.Generator, num_crop: int = 768,
                  noise: bool = False, max_angle_deg: float = 45.0, max_trans: float = 0.5,
                  crop: str = "prnet", name: str = "") -> Pair:
    """PRNet-style partial-to-partial pair from a normalised cloud (usually 1024 points).

    R = Rx(ax) Ry(ay) Rz(az), angles U[0, max_angle]; t U[-max_trans, max_trans]^3; Q = R P + t;
    independent shuffles; optional noise clip(0.01 N(0,1), ±0.05) on P then Q; both clouds keep
    their ``num_crop`` points nearest to the same far point r = U[0,1)^3 + 500 s (1,1,1)
    (``crop='prnet'``) or r = 500·(random unit vector) (``crop='random'``).  ``num_crop`` ≥ the
    cloud size disables cropping."""
    a = np.deg2rad(max_angle_deg)
    ax, ay, az = rng.uniform(0, a, 3)
    R = rot_x(ax) @ rot_y(ay) @ rot_z(az)
    t = rng.uniform(-max_trans, max_trans, 3)
    P = np.asarray(points, np.float64)
    Q = P @ R.T + t
    P = P[rng.permutation(len(P))]
    Q = Q[rng.permutation(len(Q))]
    if noise:
        P = P + np.clip(0.01 * rng.normal(size=P.shape), -0.05, 0.05)
        Q = Q + np.clip(0.01 * rng.normal(size=Q.shape), -0.05, 0.05)
    if num_crop < len(P):
        if crop == "prnet":
            far = rng.random(3) + 500.0 * rng.choice([1.0, -1.0]) * np.ones(3)
        elif crop == "random":
            d = rng.normal(size=3)
            far = 500.0 * d / np.linalg.norm(d)
        else:
            raise ValueError(crop)
        P = prnet_crop(P, far, num_crop)
        Q = prnet_crop(Q, far, num_crop)
    return {"P": P, "Q": Q, "R": R, "t": t, "name": name}


def list_object_meshes(root: Optional[str] = None):
    """{'train': [...], 'test': [...]} mesh paths of shared/data/objects.

    ModelNet 'train' meshes are training data; ModelNet 'test' and 'unknown_split' meshes and the
    common 3-D test models are held out."""
    root = root or os.path.join(DATA_ROOT, "objects")
    mn = sorted(glob.glob(os.path.join(root, "modelnet_samples", "*", "*", "*", "*.off")))
    train = [p for p in mn if os.sep + "train" + os.sep in p]
    test = [p for p in mn if p not in train]
    test += sorted(glob.glob(os.path.join(root, "common_3d_test_models", "*.obj")))
    return {"train": train, "test": test}


class MeshCache:
    def __init__(self):
        self._c: Dict[str, Tuple[np.ndarray, np.ndarray]] = {}

    def get(self, path: str):
        if path not in self._c:
            self._c[path] = read_mesh(path)
        return self._c[path]


class SyntheticPairSource:
    """Infinite stream of ModelNet-style pairs for training.

    Mixes procedural shapes of ``categories`` with the given mesh files (probability
    ``mesh_prob``).  Each call draws a fresh shape, 1024 surface samples, normalisation and the
    PRNet pair."""

    def __init__(self, categories: Sequence[str] = TRAIN_CATEGORIES, mesh_paths: Sequence[str] = (),
                 mesh_prob: float = 0.2, num_points: int = 1024, num_crop: int = 768,
                 noise_prob: float = 0.5, random_crop_prob: float = 0.5, max_angle_deg: float = 45.0):
        self.categories = list(categories)
        self.mesh_paths = list(mesh_paths)
        self.mesh_prob = mesh_prob if self.mesh_paths else 0.0
        self.num_points = num_points
        self.num_crop = num_crop
        self.noise_prob = noise_prob
        self.random_crop_prob = random_crop_prob
        self.max_angle_deg = max_angle_deg
        self.cache = MeshCache()

    def shape_points(self, rng: np.random.Generator):
        if self.mesh_prob > 0 and rng.random() < self.mesh_prob:
            path = self.mesh_paths[int(rng.integers(len(self.mesh_paths)))]
            v, t = self.cache.get(path)
            v = normalize_unit_sphere(v) * rng.uniform(0.85, 1.15, 3)   # mild augmentation
            v = v @ random_rotation(rng).T
            name = os.path.basename(path)
        else:
            cat = self.categories[int(rng.integers(len(self.categories)))]
            v, t = procedural_mesh(cat, rng)
            name = cat
        pts = normalize_unit_sphere(sample_surface(v, t, self.num_points, rng))
        return pts, name

    def sample(self, rng: np.random.Generator) -> Pair:
        pts, name = self.shape_points(rng)
        crop = "random" if rng.random() < self.random_crop_prob else "prnet"
        return modelnet_pair(pts, rng, self.num_crop, noise=rng.random() < self.noise_prob,
                             max_angle_deg=self.max_angle_deg, crop=crop, name=name)


def fixed_modelnet_pairs(kind: str, count: int, seed: int = 0, num_crop: int = 768,
                         noise: bool = False, categories: Sequence[str] = VAL_CATEGORIES,
                         mesh_paths: Optional[Sequence[str]] = None) -> List[Pair]:
    """Deterministic validation/test pairs (seeded per item, like PRNet's val/test).

    kind='procedural': held-out procedural ``categories``; kind='meshes': ``mesh_paths``
    (default: the held-out test meshes), cycling through them with different draws."""
    out = []
    cache = MeshCache()
    if kind == "meshes" and mesh_paths is None:
        mesh_paths = list_object_meshes()["test"]
    for item in range(count):
        rng = np.random.default_rng([seed, item])
        if kind == "procedural":
            cat = categories[item % len(categories)]
            v, t = procedural_mesh(cat, rng)
            name = f"{cat}#{item}"
        elif kind == "meshes":
            path = mesh_paths[item % len(mesh_paths)]
            v, t = cache.get(path)
            name = f"{os.path.basename(path)}#{item}"
        else:
            raise ValueError(kind)
        pts = normalize_unit_sphere(sample_surface(v, t, 1024, rng))
        out.append(modelnet_pair(pts, rng, num_crop, noise=noise, name=name))
    return out


# ---------------------------------------------------------------------------------------------
# real scans
# ---------------------------------------------------------------------------------------------


def _read_tsv(path: str) -> List[Dict[str, str]]:
    with open(path) as f:
        rows = [ln.rstrip("\n").split("\t") for ln in f if ln.strip()]
    head = rows[0]
    return [dict(zip(head, r)) for r in rows[1:]]


def bunny_scans(root: Optional[str] = None, world: bool = True) -> Dict[str, np.ndarray]:
    """The 10 bunny range scans (metres), in the world frame if ``world``."""
    root = root or os.path.join(DATA_ROOT, "stanford_bunny")
    poses = {r["scan"]: np.array([float(x) for x in r["T_world_from_scan_rowmajor_16"].split()]).reshape(4, 4)
             for r in _read_tsv(os.path.join(root, "poses.tsv"))}
    out = {}
    for name, T in poses.items():
        p = read_ply_xyz(os.path.join(root, "range_scans", name + ".ply"))
        out[name] = p @ T[:3, :3].T + T[:3, 3] if world else p
    return out


def lidar_scans(root: Optional[str] = None) -> Dict[str, np.ndarray]:
    root = root or os.path.join(DATA_ROOT, "lidar_pair_koide")
    return {n: read_ply_xyz(os.path.join(root, n + ".ply")) for n in ("source", "target")}


def sample_points(pts: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    if len(pts) <= n:
        return pts[rng.permutation(len(pts))]
    return pts[rng.choice(len(pts), n, replace=False)]


def normalise_pair(P: np.ndarray, Q: np.ndarray, R: np.ndarray, t: np.ndarray, scale: Optional[float] = None):
    """Centre each cloud on its own mean and scale both by one factor (default: so the larger
    cloud fits the unit sphere).  Returns (P', Q', R, t', scale) with Q' ≈ R P' + t'."""
    mp, mq = P.mean(0), Q.mean(0)
    if scale is None:
        rp = np.sqrt(((P - mp) ** 2).sum(1)).max()
        rq = np.sqrt(((Q - mq) ** 2).sum(1)).max()
        scale = 1.0 / max(rp, rq, 1e-12)
    P2 = (P - mp) * scale
    Q2 = (Q - mq) * scale
    t2 = scale * (R @ mp + t - mq)
    return P2, Q2, R, t2, scale


def scan_crop_pair(scan: np.ndarray, rng: np.random.Generator, num_points: int = 768,
                   crop_points: int = 6000, voxel: Optional[float] = None, max_angle_deg: float = 45.0,
                   max_trans: float = 0.5, name: str = "") -> Pair:
    """Two overlapping crops of one real scan under a random rigid motion, unit-sphere scale.

    A seed point c is drawn; crop A keeps the ``crop_points`` scan points nearest to c, crop B
    those nearest to c + δ (δ ~ a fraction of the crop radius), so the overlap is partial.  Each
    crop is voxelised at ``voxel`` (default: crop radius / 25), sampled to ``num_points`` and
    B is moved by a random rotation (up to ``max_angle_deg``) and translation."""
    c = scan[int(rng.integers(len(scan)))]
    A = nearest_k_to(scan, c, crop_points)
    rad = np.sqrt(((A - c) ** 2).sum(1)).max()
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    c2 = c + d * rad * rng.uniform(0.2, 0.7)
    B = nearest_k_to(scan, c2, crop_points)
    vox = rad / 25.0 if voxel is None else voxel
    A = sample_points(voxel_downsample(A, vox, rng), num_points, rng)
    B = sample_points(voxel_downsample(B, vox, rng), num_points, rng)
    # shared scale: unit sphere around the midpoint
    mid = 0.5 * (A.mean(0) + B.mean(0))
    s = 1.0 / max(np.sqrt(((np.concatenate([A, B]) - mid) ** 2).sum(1)).max(), 1e-12)
    A = (A - mid) * s
    B = (B - mid) * s
    a = np.deg2rad(max_angle_deg)
    R = rot_x(rng.uniform(-a, a)) @ rot_y(rng.uniform(-a, a)) @ rot_z(rng.uniform(-a, a))
    t = rng.uniform(-max_trans, max_trans, 3)
    return {"P": A, "Q": B @ R.T + t, "R": R, "t": t, "name": name}


class ScanCropSource:
    """Training pairs cut from the bunny range scans and the LiDAR scans."""

    def __init__(self, num_points: int = 768, use_bunny: bool = True, use_lidar: bool = True):
        self.scans: List[Tuple[str, np.ndarray]] = []
        if use_bunny:
            for n, p in bunny_scans(world=False).items():
                self.scans.append(("bunny/" + n, p))
        if use_lidar:
            for n, p in lidar_scans().items():
                # drop the ego returns / far sparse ranges
                r = np.sqrt((p ** 2).sum(1))
                self.scans.append(("lidar/" + n, p[(r > 2.0) & (r < 40.0)]))
        self.num_points = num_points

    def sample(self, rng: np.random.Generator) -> Pair:
        name, scan = self.scans[int(rng.integers(len(self.scans)))]
        if name.startswith("lidar"):
            cp = int(rng.integers(3000, 12000))
        else:
            cp = int(rng.integers(3000, 15000))
        return scan_crop_pair(scan, rng, self.num_points, crop_points=cp, name=name)


def bunny_val_pairs(num_points: int = 768, min_overlap: float = 0.3, seed: int = 0,
                    root: Optional[str] = None, voxel: float = 0.003) -> List[Pair]:
    """The true bunny scan pairs of pairs.tsv (frac_src_within_2mm ≥ min_overlap) as
    validation pairs: voxelised at ``voxel`` m, sampled to ``num_points`` (seeded), each cloud
    centred on its mean and both scaled by one factor to unit-sphere size."""
    root = root or os.path.join(DATA_ROOT, "stanford_bunny")
    scans = bunny_scans(root, world=False)
    out = []
    for k, r in enumerate(_read_tsv(os.path.join(root, "pairs.tsv"))):
        if float(r["frac_src_within_2mm"]) < min_overlap:
            continue
        T = np.array([float(x) for x in r["T_src_to_tgt_rowmajor_16"].split()]).reshape(4, 4)
        rng = np.random.default_rng([seed, k])
        P = sample_points(voxel_downsample(scans[r["src"]], voxel), num_points, rng)
        Q = sample_points(voxel_downsample(scans[r["tgt"]], voxel), num_points, rng)
        P2, Q2, R, t2, s = normalise_pair(P, Q, T[:3, :3], T[:3, 3])
        out.append({"P": P2, "Q": Q2, "R": R, "t": t2, "scale": s, "name": f"{r['src']}->{r['tgt']}"})
    return out


# ---------------------------------------------------------------------------------------------
# 3DMatch (DGR-preprocessed) and KITTI odometry loaders (spec §11.1-§11.2)
# ---------------------------------------------------------------------------------------------


def _rot_expmap(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / (np.linalg.norm(axis) + 1e-12)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def random_rotation_about_centroid(pts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """4x4 T: rotation with axis u-0.5 (u ~ U[0,1)^3), angle 360°(v-0.5), t = -R·centroid."""
    R = _rot_expmap(rng.random(3) - 0.5, 2 * np.pi * (rng.random() - 0.5))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ pts.mean(0)
    return T


class ThreeDMatchPairs:
    """DGR-preprocessed 3DMatch (spec §11.1).

    Layout: ``root/<file>.npz`` (key ``pcd``, fragments in a common world frame) and pair lists
    ``root/<scene>*<overlap>.txt`` whose lines are ``file0 file1 overlap``; ``scenes`` is a list
    of scene names (e.g. from DGR's ``train_3dmatch.txt``) or a path to such a list.  Each item
    is independently rotated about its centroid (GT = T1·T0⁻¹), voxelised at ``voxel`` and
    randomly sampled to ``num_points``."""

    def __init__(self, root: str, scenes, overlap: float = 0.30, voxel: float = 0.05,
                 num_points: int = 4096, augment: bool = True):
        if isinstance(scenes, str):
            with open(scenes) as f:
                scenes = [ln.strip() for ln in f if ln.strip()]
        self.root = root
        self.voxel = voxel
        self.num_points = num_points
        self.augment = augment
        self.files: List[Tuple[str, str]] = []
        for sc in scenes:
            for lst in sorted(glob.glob(os.path.join(root, f"{sc}*{overlap:.2f}.txt"))):
                with open(lst) as f:
                    for ln in f:
                        parts = ln.split()
                        if len(parts) >= 2:
                            self.files.append((parts[0], parts[1]))

    def __len__(self):
        return len(self.files)

    def get(self, idx: int, rng: np.random.Generator) -> Pair:
        f0, f1 = self.files[idx]
        p0 = np.load(os.path.join(self.root, f0))["pcd"].astype(np.float64)
        p1 = np.load(os.path.join(self.root, f1))["pcd"].astype(np.float64)
        T0 = random_rotation_about_centroid(p0, rng) if self.augment else np.eye(4)
        T1 = random_rotation_about_centroid(p1, rng) if self.augment else np.eye(4)
        p0 = p0 @ T0[:3, :3].T + T0[:3, 3]
        p1 = p1 @ T1[:3, :3].T + T1[:3, 3]
        T = T1 @ np.linalg.inv(T0)
        p0 = sample_points(voxel_downsample(p0, self.voxel, rng), self.num_points, rng)
        p1 = sample_points(voxel_downsample(p1, self.voxel, rng), self.num_points, rng)
        return {"P": p0, "Q": p1, "R": T[:3, :3], "t": T[:3, 3], "name": f"{f0} {f1}"}


def read_kitti_calib_tr(path: str) -> np.ndarray:
    """4x4 velo->cam0 transform from a KITTI odometry ``calib.txt`` (``Tr:`` line)."""
    with open(path) as f:
        for ln in f:
            if ln.startswith("Tr:") or ln.startswith("Tr_velo_to_cam"):
                vals = [float(x) for x in ln.split(":", 1)[1].split()]
                T = np.eye(4)
                T[:3, :4] = np.array(vals[:12]).reshape(3, 4)
                return T
    raise ValueError(f"{path}: no Tr line")


def read_kitti_poses(path: str) -> np.ndarray:
    rows = np.loadtxt(path).reshape(-1, 12)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :4] = rows.reshape(-1, 3, 4)
    return T


def read_kitti_bin(path: str) -> np.ndarray:
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)


def kitti_pair_indices(positions: np.ndarray, min_dist: float = 10.0, window: int = 100) -> List[Tuple[int, int]]:
    """DGR's pair selection: from frame i, find the first j in (i, i+window] whose distance is
    > min_dist; the partner is j-1; restart at j.  positions: (F, 3)."""
    pairs = []
    i = 0
    nf = len(positions)
    while i < nf:
        found = None
        for j in range(i + 1, min(nf, i + window + 1)):
            if np.linalg.norm(positions[j] - positions[i]) > min_dist:
                found = j
                break
        if found is None:
            break
        partner = found - 1
        if partner > i:
            pairs.append((i, partner))
        i = partner + 1
    return pairs


class KittiPairs:
    """KITTI odometry (spec §11.2).

    Layout: ``root/sequences/XX/velodyne/NNNNNN.bin``, ``root/sequences/XX/calib.txt`` and
    ``root/poses/XX.txt``.  GT = Tr⁻¹·T_j⁻¹·T_i·Tr (velodyne i -> velodyne j).  The released code
    refines it by ICP and caches ``<drive>_<t0>_<t1>.npy``; if ``icp_cache`` holds such a file
    (4x4) it is used instead.  Input: voxel 0.3 m, at most ``num_points`` random points, no
    augmentation, no centring."""

    SPLITS = {"train": [0, 1, 2, 3, 4, 5], "val": [6, 7], "test": [8, 9, 10]}

    def __init__(self, root: str, split="train", voxel: float = 0.3, num_points: int = 2048,
                 icp_cache: Optional[str] = None, min_dist: float = 10.0):
        seqs = self.SPLITS[split] if isinstance(split, str) else list(split)
        self.root = root
        self.voxel = voxel
        self.num_points = num_points
        self.icp_cache = icp_cache
        self.items: List[Tuple[int, int, int]] = []
        self.poses: Dict[int, np.ndarray] = {}
        self.tr: Dict[int, np.ndarray] = {}
        for s in seqs:
            pose_file = os.path.join(root, "poses", f"{s:02d}.txt")
            if not os.path.exists(pose_file):
                continue
            poses = read_kitti_poses(pose_file)
            self.poses[s] = poses
            self.tr[s] = read_kitti_calib_tr(os.path.join(root, "sequences", f"{s:02d}", "calib.txt"))
            for i, j in kitti_pair_indices(poses[:, :3, 3], min_dist):
                if (s, i, j) == (8, 15, 58):
                    continue
                self.items.append((s, i, j))

    def __len__(self):
        return len(self.items)

    def gt(self, s: int, i: int, j: int) -> np.ndarray:
        if self.icp_cache:
            f = os.path.join(self.icp_cache, f"{s}_{i}_{j}.npy")
            if os.path.exists(f):
                return np.load(f)
        tr = self.tr[s]
        return np.linalg.inv(tr) @ np.linalg.inv(self.poses[s][j]) @ self.poses[s][i] @ tr

    def get(self, idx: int, rng: np.random.Generator) -> Pair:
        s, i, j = self.items[idx]
        d = os.path.join(self.root, "sequences", f"{s:02d}", "velodyne")
        p0 = read_kitti_bin(os.path.join(d, f"{i:06d}.bin"))
        p1 = read_kitti_bin(os.path.join(d, f"{j:06d}.bin"))
        T = self.gt(s, i, j)
        p0 = sample_points(voxel_downsample(p0, self.voxel, rng), self.num_points, rng)
        p1 = sample_points(voxel_downsample(p1, self.voxel, rng), self.num_points, rng)
        return {"P": p0, "Q": p1, "R": T[:3, :3], "t": T[:3, 3], "name": f"{s:02d} {i} {j}"}


# ---------------------------------------------------------------------------------------------
# The scale-free scan convention (models/pcam-scan.md; the Rust engine applies the same steps,
# crates/pcam-core/src/convention.rs): one robust radius for both clouds, voxel and outlier clip
# in units of it, a seeded sample, each cloud centred on its mean, both scaled by one factor so
# the larger sample fits the unit sphere.
# ---------------------------------------------------------------------------------------------

SCAN_RADIUS_QUANTILE = 0.95
SCAN_CLIP_FACTOR = 2.0


def robust_radius(pts: np.ndarray) -> float:
    """The 95th percentile of the distances of the points to their centroid."""
    d = np.sqrt(((pts - pts.mean(0)) ** 2).sum(1))
    return float(np.quantile(d, SCAN_RADIUS_QUANTILE))


def scan_convention(P: np.ndarray, Q: np.ndarray, num_points: int, voxel_fraction: float,
                    rng: np.random.Generator):
    """(P', Q', (mp, mq, s)) in the scale-free convention: r = max robust radius of P and Q;
    points farther than 2r from their cloud's centroid dropped; voxel r·voxel_fraction; sample
    ``num_points``; each sample centred on its mean, both scaled by 1 / (largest radius)."""
    r = max(robust_radius(P), robust_radius(Q), 1e-12)
    out = []
    for X in (P, Q):
        c = X.mean(0)
        X = X[((X - c) ** 2).sum(1) <= (SCAN_CLIP_FACTOR * r) ** 2]
        out.append(sample_points(voxel_downsample(X, r * voxel_fraction), num_points, rng))
    mp, mq = out[0].mean(0), out[1].mean(0)
    s = 1.0 / max(np.sqrt(((out[0] - mp) ** 2).sum(1)).max(), np.sqrt(((out[1] - mq) ** 2).sum(1)).max(), 1e-12)
    return (out[0] - mp) * s, (out[1] - mq) * s, (mp, mq, s)


def read_train_real_pairs(root: Optional[str] = None):
    """The pairs of shared/data/train_real/pairs.tsv (training only), clouds loaded once."""
    root = root or os.path.join(DATA_ROOT, "train_real")
    clouds: Dict[str, np.ndarray] = {}
    pairs = []
    for r in _read_tsv(os.path.join(root, "pairs.tsv")):
        for k in ("src", "tgt"):
            if r[k] not in clouds:
                clouds[r[k]] = read_ply_xyz(os.path.join(root, r[k]))
        T = np.array([float(x) for x in r["T_src_to_tgt_rowmajor_16"].split()]).reshape(4, 4)
        pairs.append((r["dataset"], r["src"], r["tgt"], T))
    return clouds, pairs


class RealPairSource:
    """Real scan pairs (train_real) in the scan convention: the source is aligned by the ground
    truth, then turned by a random rotation (up to ``max_angle_deg`` per axis, about its centroid)
    so that the network sees residual rotations in its trained range; indoor/outdoor alternate."""

    def __init__(self, num_points: int = 768, voxel_fraction: float = 0.025, max_angle_deg: float = 45.0):
        self.clouds, self.pairs = read_train_real_pairs()
        self.lidar = [k for k, p in enumerate(self.pairs) if p[0] == "balm_realworld"]
        self.other = [k for k, p in enumerate(self.pairs) if p[0] != "balm_realworld"]
        self.num_points = num_points
        self.voxel_fraction = voxel_fraction
        self.max_angle_deg = max_angle_deg

    def sample(self, rng: np.random.Generator) -> Pair:
        group = self.lidar if (not self.other or rng.random() < 0.6) else self.other
        ds, src, tgt, T = self.pairs[group[int(rng.integers(len(group)))]]
        if rng.random() < 0.5:   # either direction
            src, tgt, T = tgt, src, np.linalg.inv(T)
        P0 = self.clouds[src] @ T[:3, :3].T + T[:3, 3]       # in the target frame
        Q0 = self.clouds[tgt]
        a = np.deg2rad(self.max_angle_deg)
        R = rot_x(rng.uniform(-a, a)) @ rot_y(rng.uniform(-a, a)) @ rot_z(rng.uniform(-a, a))
        c = P0.mean(0)
        P1 = (P0 - c) @ R + c                                  # R^T (p - c) + c: Q ≈ R (p1 - c) + c
        P, Q, (mp, mq, s) = scan_convention(P1, Q0, self.num_points, self.voxel_fraction, rng)
        # Q0 ≈ R (P1 - c) + c; with P1 = P/s + mp and Q0 = Q/s + mq: Q ≈ R P + s (R (mp - c) + c - mq)
        t = s * (R @ (mp - c) + c - mq)
        return {"P": P, "Q": Q, "R": R, "t": t, "name": f"{ds}:{os.path.basename(src)}"}


def threedmatch_val_pairs(num_points: int = 768, voxel_fraction: float = 0.025, seed: int = 0,
                          benchmark: str = "3DMatch") -> List[Pair]:
    """The redkitchen pairs of shared/data/3dmatch/pairs.tsv in the scan convention (validation only)."""
    root = os.path.join(DATA_ROOT, "3dmatch")
    frag = os.path.join(root, "fragments", "7-scenes-redkitchen")
    out = []
    for k, r in enumerate(_read_tsv(os.path.join(root, "pairs.tsv"))):
        if r["benchmark"] != benchmark:
            continue
        T = np.array([float(x) for x in r["T_src_to_tgt_rowmajor_16"].split()]).reshape(4, 4)
        P0 = read_ply_xyz(os.path.join(frag, r["src"] + ".ply"))
        Q0 = read_ply_xyz(os.path.join(frag, r["tgt"] + ".ply"))
        rng = np.random.default_rng([seed, k])
        P, Q, (mp, mq, s) = scan_convention(P0, Q0, num_points, voxel_fraction, rng)
        R, t0 = T[:3, :3], T[:3, 3]
        out.append({"P": P, "Q": Q, "R": R, "t": s * (R @ mp + t0 - mq), "name": f"{r['src']}->{r['tgt']}"})
    return out
