"""Simulated real scans for training (issue #16): ``python -m pcam_train.simulate --out DIR ...``.

Two kinds of procedurally generated scenes, both at metric scale and both scanned with Open3D's
ray caster (``o3d.t.geometry.RaycastingScene``):

* **indoor** rooms, scanned like 3DMatch: walls built from boxes around door, window and recess
  openings, floor, ceiling, furniture assembled from primitives with clutter on its surfaces and
  ModelNet *train* meshes (``data.list_object_meshes()["train"]``) at metric size.  A pinhole depth
  camera (60° horizontal field of view, 0.5-4 m, Kinect-like depth noise, no returns at grazing
  angles, random dropouts) moves along smooth trajectories; every ``frames_per_fragment`` frames
  are fused in a TSDF (``o3d.t.geometry.VoxelBlockGrid``, 1.5 cm voxels) in the frame of their
  first camera pose, kept within a 3 m cube in front of that camera (the size of 3DMatch's fusion
  volume) and voxelised at 2 cm.
* **outdoor** streets, scanned like KITTI: sloped ground with kerbs, façades with recesses, poles,
  parked cars and trees, seen by a spinning 64-beam sensor (−25°..+3°, 0.35° azimuth step,
  0.5-80 m, 2 cm range noise) 1.73 m above the ground at poses 1-10 m apart along the road.
  Each sweep is expressed in its sensor frame and voxelised at 0.15 m.

Every scene is stored as one compressed npz (``indoor_0003.npz``, ``outdoor_0001.npz``) holding
``points`` (float32, all clouds concatenated), ``offsets`` (cloud k is
``points[offsets[k]:offsets[k+1]]``), ``poses`` (world_from_cloud 4×4), ``trajectory`` (the
camera trajectory of each cloud), ``voxel`` (the storage voxel), and the directed overlap matrix
``overlap[i, j]`` (share of the points of cloud i within ``overlap_voxels`` voxels of cloud j after
the ground-truth alignment), so that :class:`SimPairSource` can load a large cache quickly.

Generation is seeded: scene ``k`` of a kind draws from ``default_rng([seed, kind, k])`` only, so a
scene does not depend on how many others are generated with it.

:class:`SimPairSource` turns the cache into training pairs with the same format and semantics as
:class:`pcam_train.data.RealPairSource`.  It needs numpy only when the cache holds the overlap
matrix for the requested ``overlap_voxels``; Open3D is needed to generate scenes or to compute
overlaps.
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import time
from dataclasses import asdict, dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from . import data as D

KIND_CODE = {"indoor": 0, "outdoor": 1}
OVERLAP_VOXELS = 3.0          # overlap radius in storage voxels
OVERLAP_MAX_POINTS = 4000     # source points (strided subset) used per overlap estimate
MIN_CLOUD_POINTS = 100        # SimPairSource never pairs a smaller cloud


def _o3d():
    import open3d as o3d  # imported lazily: only generation and overlap computation need it
    return o3d


# ---------------------------------------------------------------------------------------------
# triangle-mesh assembly (numpy arrays; unit primitives come from Open3D)
# ---------------------------------------------------------------------------------------------

_PRIMS: Dict[str, Tuple[np.ndarray, np.ndarray]] = {}


def _prim(name: str) -> Tuple[np.ndarray, np.ndarray]:
    """Unit primitives: 'box' [0,1]^3, 'cyl' radius 1 height 1 centred on the z axis
    (z in [-0.5, 0.5]), 'cone' radius 1 height 1 (base z=0), 'ico' unit icosphere (320 faces)."""
    if name not in _PRIMS:
        o3d = _o3d()
        G = o3d.geometry.TriangleMesh
        if name == "box":
            m = G.create_box(1.0, 1.0, 1.0)
        elif name == "cyl":
            m = G.create_cylinder(radius=1.0, height=1.0, resolution=16, split=1)
        elif name == "cone":
            m = G.create_cone(radius=1.0, height=1.0, resolution=16)
        elif name == "ico":
            m = G.create_icosahedron(radius=1.0).subdivide_midpoint(2)
        else:
            raise KeyError(name)
        v = np.asarray(m.vertices, dtype=np.float64).copy()
        if name == "ico":
            v /= np.linalg.norm(v, axis=1, keepdims=True)
        _PRIMS[name] = (v, np.asarray(m.triangles, dtype=np.int64).copy())
    return _PRIMS[name]


class MeshParts:
    """A growing triangle soup (lists of vertex / face arrays, merged on demand)."""

    def __init__(self):
        self.V: List[np.ndarray] = []
        self.F: List[np.ndarray] = []
        self.n = 0

    def add(self, V: np.ndarray, F: np.ndarray):
        V = np.asarray(V, dtype=np.float64)
        self.V.append(V)
        self.F.append(np.asarray(F, dtype=np.int64) + self.n)
        self.n += len(V)

    def box(self, lo, hi):
        """Axis-aligned box between corners lo and hi (any order)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        a, b = np.minimum(lo, hi), np.maximum(lo, hi)
        v, f = _prim("box")
        self.add(a + v * (b - a), f)

    def obox(self, center, size, R=None):
        """Box of ``size`` centred at ``center``, turned by R (default: none)."""
        v, f = _prim("box")
        v = (v - 0.5) * np.asarray(size, float)
        if R is not None:
            v = v @ np.asarray(R).T
        self.add(v + np.asarray(center, float), f)

    def cylinder(self, base, radius, height, R=None, cone=False, radius2=None):
        """Cylinder (or cone) standing on ``base`` along local z, turned by R about base."""
        if cone:
            v, f = _prim("cone")
            v = v * np.array([radius, radius, height])
        else:
            v, f = _prim("cyl")
            v = (v + np.array([0.0, 0.0, 0.5])) * np.array([radius, radius2 or radius, height])
        if R is not None:
            v = v @ np.asarray(R).T
        self.add(v + np.asarray(base, float), f)

    def blob(self, center, radii, rng, rough=0.25):
        """A perturbed icosphere: smooth random radial bumps plus a little jitter."""
        v, f = _prim("ico")
        r = np.ones(len(v))
        amp = rng.dirichlet(np.ones(3)) * rough
        for a in amp:
            k = rng.normal(size=3) * rng.uniform(1.5, 4.0)
            r += a * np.sin(v @ k + rng.uniform(0, 2 * np.pi))
        r += rng.normal(0.0, 0.03, len(v))
        self.add(v * r[:, None] * np.asarray(radii, float) + np.asarray(center, float), f)

    def extend(self, other: "MeshParts", R=None, t=None):
        if not other.V:
            return
        V, F = other.arrays()
        if R is not None:
            V = V @ np.asarray(R).T
        if t is not None:
            V = V + np.asarray(t, float)
        self.add(V, F)

    def arrays(self) -> Tuple[np.ndarray, np.ndarray]:
        if not self.V:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
        return np.concatenate(self.V, 0), np.concatenate(self.F, 0)


def _raycasting_scene(V: np.ndarray, F: np.ndarray):
    o3d = _o3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(V, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(F, dtype=np.uint32)))
    return scene


def _smooth(rng: np.random.Generator, s: np.ndarray, freq=(0.08, 0.25), waves: int = 3) -> np.ndarray:
    """A smooth random signal in [-1, 1]: a convex mix of sines with ``freq`` cycles per unit s."""
    w = rng.dirichlet(np.ones(waves))
    out = np.zeros_like(s, dtype=np.float64)
    for a in w:
        out += a * np.sin(2 * np.pi * rng.uniform(*freq) * s + rng.uniform(0, 2 * np.pi))
    return out


def _rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return _rigid(R.T, -R.T @ t)


def _sorted_voxel_downsample(pts: np.ndarray, voxel: float) -> np.ndarray:
    """data.voxel_downsample after a lexicographic sort, so that the result does not depend on
    the order in which a library returned the points."""
    if len(pts) == 0:
        return pts
    order = np.lexsort((pts[:, 2], pts[:, 1], pts[:, 0]))
    return D.voxel_downsample(pts[order], voxel)


# ---------------------------------------------------------------------------------------------
# ModelNet train meshes at metric size
# ---------------------------------------------------------------------------------------------

# longest horizontal extent in metres for the categories of shared/data/objects
MESH_SIZES = {"sofa": (1.8, 2.3), "table": (0.8, 1.2), "desk": (1.1, 1.6), "monitor": (0.45, 0.65),
              "chair": (0.5, 0.6), "bed": (1.9, 2.1)}
_MESH_CACHE: Dict[str, Tuple[np.ndarray, np.ndarray]] = {}


def train_object_meshes() -> Dict[str, List[str]]:
    """{category: [paths]} of the ModelNet *train* meshes (never the held-out test meshes)."""
    out: Dict[str, List[str]] = {}
    for p in D.list_object_meshes()["train"]:
        parts = p.split(os.sep)
        if "train" not in parts or "common_3d_test_models" in parts:
            continue
        cat = parts[parts.index("train") - 1]
        if cat in MESH_SIZES:
            out.setdefault(cat, []).append(p)
    return out


def _metric_mesh(path: str, size: float) -> Tuple[np.ndarray, np.ndarray]:
    """The mesh (z up) with its longest horizontal side along x scaled to ``size`` metres, centred
    on its footprint and standing on z = 0."""
    if path not in _MESH_CACHE:
        _MESH_CACHE[path] = D.read_mesh(path)
    v, f = _MESH_CACHE[path]
    lo, hi = v.min(0), v.max(0)
    v = v - np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    ext = hi - lo
    if ext[1] > ext[0]:
        v = v[:, [1, 0, 2]] * np.array([1.0, -1.0, 1.0])
    return v * (size / max(ext[0], ext[1], 1e-12)), f


# ---------------------------------------------------------------------------------------------
# indoor rooms
# ---------------------------------------------------------------------------------------------


@dataclass
class IndoorConfig:
    width: int = 320                  # depth image, pixels
    height: int = 240
    hfov_deg: float = 60.0
    depth_min: float = 0.5
    depth_max: float = 4.0
    grazing_deg: float = 78.0         # no return beyond this angle between ray and normal
    dropout: float = 0.02             # random missing pixels
    frames_per_fragment: int = 50
    fragments_per_trajectory: Tuple[int, int] = (3, 4)
    trajectories: int = 2
    sweep_deg_per_fragment: Tuple[float, float] = (30.0, 65.0)
    # the fused volume, in the first camera's frame (x0, x1, y0, y1, z0, z1): a 3 m cube in front
    # of the camera, the size of 3DMatch's fusion volume; None keeps everything within depth_max
    fragment_box: Optional[Tuple[float, float, float, float, float, float]] = (-1.5, 1.5, -1.5, 1.5, 0.5, 3.5)
    tsdf_voxel: float = 0.015
    tsdf_block_count: int = 60000
    tsdf_weight_threshold: float = 3.0
    out_voxel: float = 0.02
    room_x: Tuple[float, float] = (3.0, 7.0)
    room_y: Tuple[float, float] = (3.0, 6.0)
    room_z: Tuple[float, float] = (2.4, 3.0)
    mesh_prob: float = 0.35           # chance that a furniture slot takes a ModelNet train mesh


def kinect_sigma(z: np.ndarray) -> np.ndarray:
    """Axial depth noise (m) of a Kinect-like sensor at depth z (m)."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


WALL_T = 0.12


class _Wall:
    """One wall: inner face along u from ``o`` (direction eu), thickness outward along ew."""

    def __init__(self, o, eu, ew, length, height):
        self.o, self.eu, self.ew = np.asarray(o, float), np.asarray(eu, float), np.asarray(ew, float)
        self.L, self.H = length, height
        self.inward = -self.ew
        self.openings: List[Tuple[float, float, float, float, str]] = []

    def point(self, u, w, z):
        return self.o + u * self.eu + w * self.ew + np.array([0.0, 0.0, z])

    def box(self, mesh: MeshParts, u0, u1, w0, w1, z0, z1):
        mesh.box(self.point(u0, w0, z0), self.point(u1, w1, z1))

    def free_interval(self, width, rng, margin=0.3):
        """A random [u0, u1] of ``width`` not touching existing openings (None if no room)."""
        for _ in range(30):
            u0 = rng.uniform(margin, self.L - margin - width) if self.L - 2 * margin > width else None
            if u0 is None:
                return None
            u1 = u0 + width
            if all(u1 + margin <= a or u0 >= b + margin for a, b, *_ in self.openings):
                return u0, u1
        return None

    def build(self, mesh: MeshParts, rng):
        cuts = sorted({0.0, self.L} | {u for op in self.openings for u in op[:2]})
        for a, b in zip(cuts[:-1], cuts[1:]):
            if b - a < 1e-6:
                continue
            holes = sorted((op[2], op[3]) for op in self.openings if op[0] <= a + 1e-9 and op[1] >= b - 1e-9)
            z = 0.0
            for z0, z1 in holes:
                if z0 > z:
                    self.box(mesh, a, b, 0.0, WALL_T, z, z0)
                z = max(z, z1)
            if z < self.H:
                self.box(mesh, a, b, 0.0, WALL_T, z, self.H)
        t = WALL_T
        for u0, u1, z0, z1, kind in self.openings:
            if kind == "recess":
                rd = rng.uniform(0.15, 0.45)
                self.box(mesh, u0, u1, rd, rd + t, z0, z1)                      # back
                self.box(mesh, u0 - t, u0, t, rd + t, z0 - t, z1 + t)           # sides
                self.box(mesh, u1, u1 + t, t, rd + t, z0 - t, z1 + t)
                self.box(mesh, u0, u1, t, rd + t, z0 - t, z0)                   # bottom / top
                self.box(mesh, u0, u1, t, rd + t, z1, z1 + t)
            elif kind == "window":
                self.box(mesh, u0 - 0.05, u1 + 0.05, -rng.uniform(0.03, 0.2), t, z0 - 0.04, z0)   # sill
                if rng.random() < 0.5:
                    um = 0.5 * (u0 + u1)
                    self.box(mesh, um - 0.03, um + 0.03, t * 0.4, t * 0.6, z0, z1)            # mullion
                if rng.random() < 0.5 and z0 > 0.6:                                           # radiator
                    w = min(u1 - u0, rng.uniform(0.6, 1.2))
                    um = 0.5 * (u0 + u1)
                    self.box(mesh, um - w / 2, um + w / 2, -0.1, -0.02, 0.15, min(z0 - 0.1, 0.75))
            elif kind == "door":
                # a hallway wall behind the opening, and the door leaf open by some angle
                self.box(mesh, u0 - 0.8, u1 + 0.8, t + 1.2, t + 1.3, 0.0, z1 + 0.4)
                self.box(mesh, u0 - 0.8, u1 + 0.8, t, t + 1.3, -0.1, 0.0)
                self.box(mesh, u0 - 0.8, u1 + 0.8, t, t + 1.3, z1, z1 + 0.1)
                self.box(mesh, u0 - 0.8, u0, t, t + 1.3, 0.0, z1)
                self.box(mesh, u1, u1 + 0.8, t, t + 1.3, 0.0, z1)
                ang = rng.uniform(0.0, 1.7) if rng.random() < 0.8 else 0.0
                wd = u1 - u0
                hinge = self.point(u0, 0.0, 0.0)
                d = math.cos(ang) * self.eu + math.sin(ang) * self.inward
                n = np.array([-d[1], d[0], 0.0])
                R = np.stack([d, n, np.array([0.0, 0.0, 1.0])], 1)
                c = hinge + d * wd / 2 + np.array([0.0, 0.0, z1 / 2])
                if ang == 0.0:
                    c = c + self.ew * (t / 2)
                mesh.obox(c, (wd - 0.01, 0.04, z1 - 0.01), R)


def _rect_overlaps(a, rects, margin=0.05):
    return any(a[0] < b[2] + margin and b[0] < a[2] + margin and a[1] < b[3] + margin and b[1] < a[3] + margin
               for b in rects)


def _clutter(m: MeshParts, rng, z, cx, cy, hx, hy, ctx, n=None):
    """Small objects on a horizontal surface (local rect centre (cx, cy), half sizes hx, hy)."""
    n = int(rng.integers(0, 4)) if n is None else n
    for _ in range(n):
        x = cx + rng.uniform(-0.8, 0.8) * hx
        y = cy + rng.uniform(-0.8, 0.8) * hy
        k = rng.random()
        if k < 0.3:            # a stack of books / boxes
            h = z
            for _ in range(int(rng.integers(1, 4))):
                s = (rng.uniform(0.12, 0.3), rng.uniform(0.1, 0.24), rng.uniform(0.02, 0.07))
                m.obox((x + rng.normal(0, 0.01), y + rng.normal(0, 0.01), h + s[2] / 2), s,
                       D.rot_z(rng.uniform(-0.4, 0.4)))
                h += s[2]
        elif k < 0.5:          # cup / vase
            m.cylinder((x, y, z), rng.uniform(0.03, 0.08), rng.uniform(0.08, 0.3))
        elif k < 0.65:         # bottle
            r, h = rng.uniform(0.03, 0.045), rng.uniform(0.18, 0.3)
            m.cylinder((x, y, z), r, h)
            m.cylinder((x, y, z + h), r * 0.4, 0.07)
        elif k < 0.8:          # fruit / ball / bowl
            r = rng.uniform(0.04, 0.12)
            m.blob((x, y, z + r * 0.6), (r, r, r * rng.uniform(0.5, 1.0)), rng, rough=0.1)
        elif k < 0.9 and "monitor" in ctx["meshes"]:
            v, f = _metric_mesh(ctx["meshes"]["monitor"][0], rng.uniform(*MESH_SIZES["monitor"]))
            m.add(v @ D.rot_z(rng.uniform(-0.5, 0.5)).T + np.array([x, y, z]), f)
        else:                  # desk lamp
            m.cylinder((x, y, z), 0.07, 0.02)
            m.cylinder((x, y, z + 0.02), 0.012, rng.uniform(0.25, 0.45))
            m.cylinder((x, y, z + 0.3), 0.1, 0.15, cone=True)


# Each furniture builder returns (local mesh, footprint (w, d)); the local frame has its origin at
# the footprint centre on the floor, the item's width along x and its back towards +y.

def _table(rng, ctx, desk=False):
    m = MeshParts()
    w, d = (rng.uniform(1.0, 1.6), rng.uniform(0.6, 0.8)) if desk else (rng.uniform(0.8, 1.8), rng.uniform(0.6, 1.0))
    h, th = rng.uniform(0.7, 0.78), rng.uniform(0.025, 0.05)
    m.box((-w / 2, -d / 2, h - th), (w / 2, d / 2, h))
    if not desk and rng.random() < 0.3:
        m.cylinder((0, 0, 0), 0.05, h - th)
        m.cylinder((0, 0, 0), 0.3, 0.03)
    else:
        lw = rng.uniform(0.04, 0.07)
        for sx in (-1, 1):
            for sy in (-1, 1):
                x, y = sx * (w / 2 - lw), sy * (d / 2 - lw)
                m.box((x - lw / 2, y - lw / 2, 0), (x + lw / 2, y + lw / 2, h - th))
    if desk:
        if rng.random() < 0.6:                                   # drawer block
            s = rng.choice([-1, 1])
            m.box((s * w / 2, -d / 2 + 0.02, 0), (s * (w / 2 - 0.4), d / 2 - 0.02, h - th))
        m.box((-w / 2 + 0.05, d / 2 - 0.04, 0.3), (w / 2 - 0.05, d / 2 - 0.02, h - th))    # modesty panel
    _clutter(m, rng, h, 0.0, 0.0, w / 2, d / 2, ctx, n=int(rng.integers(1 if desk else 0, 5)))
    return m, (w, d)


def _chair(rng, ctx):
    m = MeshParts()
    s, h = rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.48)
    m.box((-s / 2, -s / 2, h - 0.04), (s / 2, s / 2, h))
    lw = 0.035
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (s / 2 - lw), sy * (s / 2 - lw)
            m.box((x - lw / 2, y - lw / 2, 0), (x + lw / 2, y + lw / 2, h - 0.04))
    top = h + rng.uniform(0.35, 0.5)
    m.box((-s / 2, s / 2 - 0.04, h), (s / 2, s / 2, top))
    return m, (s, s)


def _shelf(rng, ctx):
    m = MeshParts()
    w, d, h = rng.uniform(0.6, 1.5), rng.uniform(0.25, 0.45), rng.uniform(1.0, 2.2)
    t = 0.02
    m.box((-w / 2, -d / 2, 0), (-w / 2 + t, d / 2, h))
    m.box((w / 2 - t, -d / 2, 0), (w / 2, d / 2, h))
    m.box((-w / 2, d / 2 - t, 0), (w / 2, d / 2, h))
    n = int(rng.integers(2, 6))
    for k in range(n + 1):
        z = 0.05 + k * (h - 0.05) / n
        m.box((-w / 2, -d / 2, z - t), (w / 2, d / 2, z))
        if k < n:
            if rng.random() < 0.6:           # a row of standing books
                x = -w / 2 + t
                while x < w / 2 - 0.1 and rng.random() > 0.08:
                    bw, bh = rng.uniform(0.02, 0.06), min(rng.uniform(0.15, 0.32), (h - 0.05) / n - 0.03)
                    m.box((x, -d / 2 + 0.03, z), (x + bw, d / 2 - t - 0.01, z + bh))
                    x += bw + (rng.uniform(0.05, 0.3) if rng.random() < 0.1 else 0.002)
            else:
                _clutter(m, rng, z, 0.0, 0.0, w / 2 - t, d / 2 - t, ctx)
    return m, (w, d)


def _sofa(rng, ctx):
    m = MeshParts()
    w, d = rng.uniform(1.5, 2.4), rng.uniform(0.8, 1.0)
    seat, back, arm = rng.uniform(0.38, 0.46), rng.uniform(0.75, 0.95), rng.uniform(0.12, 0.25)
    m.box((-w / 2, -d / 2, 0.08), (w / 2, d / 2, seat - 0.1))
    m.box((-w / 2, d / 2 - 0.22, 0.08), (w / 2, d / 2, back))
    for s in (-1, 1):
        m.box((s * w / 2, -d / 2, 0.08), (s * (w / 2 - arm), d / 2, rng.uniform(0.55, 0.7)))
        m.box((s * (w / 2 - 0.05), -d / 2 + 0.05, 0), (s * (w / 2 - 0.1), -d / 2 + 0.1, 0.08))
        m.box((s * (w / 2 - 0.05), d / 2 - 0.05, 0), (s * (w / 2 - 0.1), d / 2 - 0.1, 0.08))
    nc = int(rng.integers(2, 4))
    cw = (w - 2 * arm) / nc
    for k in range(nc):
        x0 = -w / 2 + arm + k * cw
        m.box((x0 + 0.01, -d / 2 + 0.02, seat - 0.1), (x0 + cw - 0.01, d / 2 - 0.22, seat))
        if rng.random() < 0.5:
            m.obox((x0 + cw / 2, d / 2 - 0.3, seat + 0.2), (cw * 0.7, 0.12, 0.35), D.rot_x(-0.25))
    return m, (w, d)


def _bed(rng, ctx):
    m = MeshParts()
    w, L = rng.uniform(1.0, 1.8), rng.uniform(1.9, 2.1)
    fh, mh = rng.uniform(0.15, 0.35), rng.uniform(0.15, 0.25)
    m.box((-w / 2, -L / 2, 0.05), (w / 2, L / 2, fh))
    m.box((-w / 2 + 0.03, -L / 2 + 0.03, fh), (w / 2 - 0.03, L / 2 - 0.03, fh + mh))
    m.box((-w / 2, L / 2 - 0.06, 0), (w / 2, L / 2, rng.uniform(0.8, 1.2)))
    npil = 1 if w < 1.3 else 2
    for k in range(npil):
        x = -w / 2 + (k + 0.5) * w / npil
        m.blob((x, L / 2 - 0.3, fh + mh + 0.06), (w / npil * 0.38, 0.2, 0.07), rng, rough=0.1)
    if rng.random() < 0.5:   # a blanket
        m.box((-w / 2 + 0.01, -L / 2 + 0.01, fh + mh), (w / 2 - 0.01, rng.uniform(-0.2, 0.3), fh + mh + 0.04))
    return m, (w, L)


def _cabinet(rng, ctx):
    m = MeshParts()
    w, d, h = rng.uniform(0.5, 1.2), rng.uniform(0.4, 0.6), rng.uniform(0.7, 2.0)
    m.box((-w / 2, -d / 2, 0.05), (w / 2, d / 2, h))
    m.box((-w / 2 + 0.02, -d / 2 + 0.02, 0), (w / 2 - 0.02, d / 2, 0.05))
    nd = 1 if w < 0.7 else 2
    for k in range(nd):
        x = -w / 2 + (k + 0.5) * w / nd + (0.4 * w / nd if k == 0 else -0.4 * w / nd) * 0.8
        m.box((x - 0.01, -d / 2 - 0.03, h * 0.45), (x + 0.01, -d / 2, h * 0.45 + 0.15))
    if h < 1.3:
        _clutter(m, rng, h, 0.0, 0.0, w / 2, d / 2, ctx)
    return m, (w, d)


def _boxes(rng, ctx):
    m = MeshParts()
    z, w0 = 0.0, rng.uniform(0.3, 0.7)
    for k in range(int(rng.integers(1, 5))):
        s = np.array([w0, w0 * rng.uniform(0.6, 1.0), rng.uniform(0.2, 0.5)]) * (0.85 ** k)
        m.obox((rng.normal(0, 0.03), rng.normal(0, 0.03), z + s[2] / 2), s, D.rot_z(rng.uniform(-0.3, 0.3)))
        z += s[2]
    return m, (w0 * 1.1, w0 * 1.1)


def _plant_or_lamp(rng, ctx):
    m = MeshParts()
    if rng.random() < 0.5:
        r = rng.uniform(0.12, 0.25)
        h = rng.uniform(0.25, 0.5)
        m.cylinder((0, 0, 0), r, h, cone=False, radius2=r)
        c = rng.uniform(0.25, 0.5)
        m.blob((0, 0, h + c * 0.8), (c, c, c * rng.uniform(0.9, 1.6)), rng, rough=0.35)
        s = 2 * c
    else:
        h = rng.uniform(1.4, 1.8)
        m.cylinder((0, 0, 0), 0.15, 0.03)
        m.cylinder((0, 0, 0.03), 0.015, h)
        m.cylinder((0, 0, h - 0.1), 0.22, 0.3, cone=True)
        s = 0.45
    return m, (s, s)


def _mesh_item(cat):
    def build(rng, ctx):
        m = MeshParts()
        v, f = _metric_mesh(ctx["meshes"][cat][int(rng.integers(len(ctx["meshes"][cat])))],
                            rng.uniform(*MESH_SIZES[cat]))
        if rng.random() < 0.5:
            v = v * np.array([-1.0, -1.0, 1.0])          # turned by 180° (which side is the front?)
        m.add(v, f)
        lo, hi = v.min(0), v.max(0)
        if cat in ("table", "desk"):
            _clutter(m, rng, hi[2], 0.0, 0.0, 0.35 * (hi[0] - lo[0]), 0.35 * (hi[1] - lo[1]), ctx)
        return m, (2 * max(-lo[0], hi[0]), 2 * max(-lo[1], hi[1]))
    return build


FURNITURE = {"table": _table, "desk": lambda r, c: _table(r, c, desk=True), "chair": _chair,
             "shelf": _shelf, "sofa": _sofa, "bed": _bed, "cabinet": _cabinet, "boxes": _boxes,
             "plant_lamp": _plant_or_lamp}
# (weight, against a wall?)
FURNITURE_MIX = {"table": (1.0, False), "desk": (1.0, True), "chair": (1.0, False), "shelf": (1.2, True),
                 "sofa": (0.8, True), "bed": (0.5, True), "cabinet": (1.0, True), "boxes": (0.8, False),
                 "plant_lamp": (0.7, False)}


def build_room(rng: np.random.Generator, cfg: IndoorConfig):
    """(V, F, info) of a furnished room; world frame: floor z = 0, interior [0, X] × [0, Y]."""
    X, Y, H = rng.uniform(*cfg.room_x), rng.uniform(*cfg.room_y), rng.uniform(*cfg.room_z)
    mesh = MeshParts()
    t = WALL_T
    mesh.box((-t, -t, -0.1), (X + t, Y + t, 0.0))             # floor
    mesh.box((-t, -t, H), (X + t, Y + t, H + 0.1))            # ceiling
    for cx in (-t, X):
        for cy in (-t, Y):
            mesh.box((cx, cy, 0.0), (cx + t, cy + t, H))      # corner posts
    ex, ey = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    walls = [_Wall((0, 0, 0), ex, -ey, X, H), _Wall((X, 0, 0), ey, ex, Y, H),
             _Wall((X, Y, 0), -ex, ey, X, H), _Wall((0, Y, 0), -ey, -ex, Y, H)]
    # openings: 1-2 doors, 0-2 windows per wall, some recesses
    for k in range(1 + int(rng.random() < 0.3)):
        w = walls[int(rng.integers(4))]
        iv = w.free_interval(rng.uniform(0.8, 1.0), rng)
        if iv:
            w.openings.append((iv[0], iv[1], 0.0, min(rng.uniform(2.0, 2.1), H - 0.15), "door"))
    for w in walls:
        for _ in range(int(rng.integers(0, 3))):
            iv = w.free_interval(rng.uniform(0.6, 1.6), rng)
            if iv:
                z0 = rng.uniform(0.7, 1.0)
                w.openings.append((iv[0], iv[1], z0, min(z0 + rng.uniform(0.9, 1.4), H - 0.2), "window"))
        if rng.random() < 0.35:
            iv = w.free_interval(rng.uniform(0.4, 1.5), rng)
            if iv:
                z0 = 0.0 if rng.random() < 0.4 else rng.uniform(0.4, 1.2)
                w.openings.append((iv[0], iv[1], z0, min(z0 + rng.uniform(0.5, 2.0), H - 0.1), "recess"))
    for w in walls:
        w.build(mesh, rng)
    occupied: List[Tuple[float, float, float, float]] = []
    for w in walls:                                   # keep doorways free
        for u0, u1, z0, z1, kind in w.openings:
            if kind == "door":
                a, b = w.point(u0 - 0.2, 0, 0), w.point(u1 + 0.2, -1.1, 0)
                occupied.append((min(a[0], b[0]), min(a[1], b[1]), max(a[0], b[0]), max(a[1], b[1])))
    if rng.random() < 0.3:                            # a pillar against a wall
        w = walls[int(rng.integers(4))]
        s = rng.uniform(0.25, 0.5)
        u = rng.uniform(0.3, w.L - 0.3 - s)
        a, b = w.point(u, 0, 0), w.point(u + s, -s, H)
        mesh.box(a, b)
        occupied.append((min(a[0], b[0]), min(a[1], b[1]), max(a[0], b[0]), max(a[1], b[1])))
    if rng.random() < 0.3:                            # a ceiling beam
        if rng.random() < 0.5:
            y = rng.uniform(0.5, Y - 0.5)
            mesh.box((0, y - 0.12, H - rng.uniform(0.15, 0.35)), (X, y + 0.12, H))
        else:
            x = rng.uniform(0.5, X - 0.5)
            mesh.box((x - 0.12, 0, H - rng.uniform(0.15, 0.35)), (x + 0.12, Y, H))
    ctx = {"meshes": train_object_meshes()}
    names = list(FURNITURE_MIX)
    weights = np.array([FURNITURE_MIX[n][0] for n in names])
    n_items = int(round(X * Y / 2.5)) + int(rng.integers(1, 4))
    placed = []
    for _ in range(n_items):
        name = names[int(rng.choice(len(names), p=weights / weights.sum()))]
        at_wall = FURNITURE_MIX[name][1] or rng.random() < 0.3
        builder = FURNITURE[name]
        if rng.random() < cfg.mesh_prob:
            cands = [c for c in ("sofa", "table", "desk") if c in ctx["meshes"]]
            if cands:
                name = cands[int(rng.integers(len(cands)))]
                builder = _mesh_item(name)
                at_wall = name != "table" and rng.random() < 0.7
        part, (fw, fd) = builder(rng, ctx)
        for _ in range(25):
            if at_wall:
                w = walls[int(rng.integers(4))]
                if w.L < fw + 0.2:
                    continue
                u = rng.uniform(0.05 + fw / 2, w.L - 0.05 - fw / 2)
                c = w.point(u, -(fd / 2 + 0.02), 0.0)
                yaw = math.atan2(w.ew[1], w.ew[0]) - math.pi / 2 + rng.normal(0, 0.03)   # +y to the wall
            else:
                c = np.array([rng.uniform(0.2, X - 0.2), rng.uniform(0.2, Y - 0.2), 0.0])
                yaw = rng.uniform(0, 2 * np.pi)
            R = D.rot_z(yaw)
            corners = np.array([[sx * fw / 2, sy * fd / 2, 0] for sx in (-1, 1) for sy in (-1, 1)]) @ R.T + c
            rect = (corners[:, 0].min(), corners[:, 1].min(), corners[:, 0].max(), corners[:, 1].max())
            if rect[0] < 0 or rect[1] < 0 or rect[2] > X or rect[3] > Y or _rect_overlaps(rect, occupied):
                continue
            occupied.append(rect)
            mesh.extend(part, R, c)
            placed.append(name)
            if name == "table" and builder is FURNITURE["table"]:      # chairs around it
                for k in range(int(rng.integers(0, 4))):
                    ch, (cw, _) = _chair(rng, ctx)
                    side = k * np.pi / 2 + rng.normal(0, 0.1)
                    dist = (fw if k % 2 else fd) / 2 * 0.8 + 0.15
                    cc = c + R @ np.array([math.sin(side), -math.cos(side), 0.0]) * dist
                    Rc = D.rot_z(yaw + side + np.pi)
                    cr = np.array([[sx * cw / 2, sy * cw / 2, 0] for sx in (-1, 1) for sy in (-1, 1)]) @ Rc.T + cc
                    rc = (cr[:, 0].min(), cr[:, 1].min(), cr[:, 0].max(), cr[:, 1].max())
                    if rc[0] < 0 or rc[1] < 0 or rc[2] > X or rc[3] > Y or _rect_overlaps(rc, occupied[:-1]):
                        continue
                    occupied.insert(len(occupied) - 1, rc)     # the table's own rect stays last
                    mesh.extend(ch, Rc, cc)
                    placed.append("chair")
            break
    V, F = mesh.arrays()
    info = {"size": [X, Y, H], "furniture": placed,
            "openings": [op[4] for w in walls for op in w.openings]}
    return V, F, info


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """world_from_camera (OpenCV axes: x right, y down, z forward), z up in the world."""
    f = target - eye
    f = f / np.linalg.norm(f)
    r = np.cross(f, np.array([0.0, 0.0, 1.0]))
    r = r / max(np.linalg.norm(r), 1e-9)
    d = np.cross(f, r)
    R = np.stack([r, d, f], 1) @ D.rot_z(roll)
    return _rigid(R, eye)


def camera_trajectory(rng, cfg: IndoorConfig, size, n_frames: int, scene) -> np.ndarray:
    """(n_frames, 4, 4) world_from_camera poses on a smooth path at least 0.35 m from geometry
    (or, in a room too cluttered for that, the clearest of 40 tries)."""
    o3d = _o3d()
    X, Y, H = size
    s = np.arange(n_frames) / cfg.frames_per_fragment            # in fragments
    best, best_d = None, -1.0
    for attempt in range(40):
        shrink = 1.0 if attempt < 20 else 0.5
        m = 0.7
        cx, cy = rng.uniform(m + 0.2, X - m - 0.2), rng.uniform(m + 0.2, Y - m - 0.2)
        ax = shrink * rng.uniform(0.3, 1.0) * min(cx - m, X - m - cx)
        ay = shrink * rng.uniform(0.3, 1.0) * min(cy - m, Y - m - cy)
        x = cx + ax * _smooth(rng, s)
        y = cy + ay * _smooth(rng, s)
        z = np.clip(rng.uniform(1.3, 1.7) + rng.uniform(0.05, 0.3) * _smooth(rng, s), 1.0, min(2.0, H - 0.3))
        eyes = np.stack([x, y, z], 1)
        dist = float(scene.compute_distance(o3d.core.Tensor(eyes.astype(np.float32))).numpy().min())
        if dist > best_d:
            best, best_d = eyes, dist
        if dist >= 0.35:
            break
    eyes = best
    rate = np.deg2rad(rng.uniform(*cfg.sweep_deg_per_fragment)) * rng.choice([-1.0, 1.0])
    yaw = rng.uniform(0, 2 * np.pi) + rate * s + 0.35 * _smooth(rng, s, freq=(0.3, 0.8))
    pitch = np.deg2rad(rng.uniform(-30.0, -8.0)) + np.deg2rad(12.0) * _smooth(rng, s, freq=(0.2, 0.8))
    roll = np.deg2rad(4.0) * _smooth(rng, s, freq=(0.2, 0.8))
    dirs = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], 1)
    targets = eyes + 2.0 * dirs
    return np.stack([look_at(e, g, r) for e, g, r in zip(eyes, targets, roll)])


_RAY_INV_NORM: Dict[tuple, np.ndarray] = {}


def depth_frame(scene, K: np.ndarray, world_from_cam: np.ndarray, cfg: IndoorConfig,
                rng: np.random.Generator) -> np.ndarray:
    """A noisy z-depth image (H, W) float32 with 0 for no return."""
    o3d = _o3d()
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(K), o3d.core.Tensor(_inv(world_from_cam)), cfg.width, cfg.height)
    ans = scene.cast_rays(rays)
    dirs = rays.numpy()[..., 3:]
    # the ray directions have unit z in the camera frame, so t_hit is the z depth; their lengths
    # depend on the pixel only
    key = (cfg.width, cfg.height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    if key not in _RAY_INV_NORM:
        _RAY_INV_NORM[key] = 1.0 / np.linalg.norm(dirs, axis=-1)
    z = ans["t_hit"].numpy().astype(np.float64)
    n = ans["primitive_normals"].numpy()
    ok = np.isfinite(z) & (z >= cfg.depth_min) & (z <= cfg.depth_max)
    cosang = np.abs(np.einsum("ijk,ijk->ij", n, dirs)) * _RAY_INV_NORM[key]
    ok &= cosang >= math.cos(math.radians(cfg.grazing_deg))
    ok &= rng.random(z.shape) >= cfg.dropout
    zn = np.where(ok, z, 0.0)
    zn = zn + ok * rng.normal(size=z.shape) * kinect_sigma(zn)
    zn[~ok] = 0.0
    return zn.astype(np.float32)


def fuse_fragment(scene, K, poses: np.ndarray, cfg: IndoorConfig, rng) -> np.ndarray:
    """TSDF fusion of the depth frames seen from ``poses`` (world_from_cam), in the frame of the
    first camera (so that every fragment has its own voxel grid, as in 3DMatch); points in that
    frame."""
    o3d = _o3d()
    o3c = o3d.core
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32),
        attr_channels=((1), (1)), voxel_size=cfg.tsdf_voxel, block_resolution=8,
        block_count=cfg.tsdf_block_count, device=o3c.Device("CPU:0"))
    Kt = o3c.Tensor(K)
    frag_from_world = _inv(poses[0])
    used = 0
    bsize, pad = 8 * cfg.tsdf_voxel, 8 * cfg.tsdf_voxel          # block size, truncation band
    if cfg.fragment_box is not None:
        box_lo, box_hi = np.array(cfg.fragment_box[0::2]), np.array(cfg.fragment_box[1::2])
    for T in poses:
        d = depth_frame(scene, K, T, cfg, rng)
        if not (d > 0).any():                    # nothing in range (e.g. facing a window)
            continue
        depth = o3d.t.geometry.Image(o3c.Tensor(d))
        ext = o3c.Tensor(_inv(frag_from_world @ T))                 # camera_from_fragment
        blocks = vbg.compute_unique_block_coordinates(depth, Kt, ext, 1.0, cfg.depth_max)
        if cfg.fragment_box is not None:         # only the blocks that can reach the kept volume
            bc = blocks.numpy()
            lo, hi = bc * bsize - pad, (bc + 1) * bsize + pad
            keep = np.all((hi >= box_lo) & (lo <= box_hi), axis=1)
            if not keep.any():
                continue
            blocks = o3c.Tensor(np.ascontiguousarray(bc[keep]))
        vbg.integrate(blocks, depth, Kt, ext, 1.0, cfg.depth_max)
        used += 1
    if used == 0:
        return np.zeros((0, 3))
    try:
        pc = vbg.extract_point_cloud(weight_threshold=cfg.tsdf_weight_threshold)
    except RuntimeError:                         # no voxel seen often enough
        return np.zeros((0, 3))
    return pc.point.positions.numpy().astype(np.float64).reshape(-1, 3)


def intrinsics(cfg: IndoorConfig) -> np.ndarray:
    f = cfg.width / 2 / math.tan(math.radians(cfg.hfov_deg) / 2)
    return np.array([[f, 0, cfg.width / 2], [0, f, cfg.height / 2], [0, 0, 1]], dtype=np.float64)


def simulate_room(seed: int, index: int, cfg: Optional[IndoorConfig] = None, keep_mesh: bool = False) -> Dict:
    """Indoor scene ``index``: fragments (in their own frames) and world_from_fragment poses."""
    cfg = cfg or IndoorConfig()
    rng = np.random.default_rng([seed, KIND_CODE["indoor"], index])
    V, F, info = build_room(rng, cfg)
    scene = _raycasting_scene(V, F)
    K = intrinsics(cfg)
    clouds, poses, traj = [], [], []
    for tr in range(cfg.trajectories):
        nf = int(rng.integers(cfg.fragments_per_trajectory[0], cfg.fragments_per_trajectory[1] + 1))
        cams = camera_trajectory(rng, cfg, info["size"], nf * cfg.frames_per_fragment, scene)
        for k in range(nf):
            batch = cams[k * cfg.frames_per_fragment:(k + 1) * cfg.frames_per_fragment]
            local = fuse_fragment(scene, K, batch, cfg, rng)     # in the frame of batch[0]
            if cfg.fragment_box is not None:
                b = cfg.fragment_box
                local = local[(local[:, 0] >= b[0]) & (local[:, 0] <= b[1]) & (local[:, 1] >= b[2]) &
                              (local[:, 1] <= b[3]) & (local[:, 2] >= b[4]) & (local[:, 2] <= b[5])]
            clouds.append(_sorted_voxel_downsample(local, cfg.out_voxel).astype(np.float32))
            poses.append(batch[0])
            traj.append(tr)
    out = {"kind": "indoor", "clouds": clouds, "poses": np.stack(poses), "trajectory": np.array(traj),
           "voxel": cfg.out_voxel, "info": info, "config": asdict(cfg)}
    if keep_mesh:
        out["mesh"] = (V, F)
    return out


# ---------------------------------------------------------------------------------------------
# outdoor streets
# ---------------------------------------------------------------------------------------------


@dataclass
class OutdoorConfig:
    beams: int = 64
    elevation_deg: Tuple[float, float] = (-25.0, 3.0)
    azimuth_step_deg: float = 0.35
    range_min: float = 0.5
    range_max: float = 80.0
    range_noise: float = 0.02
    dropout: float = 0.03
    grazing_deg: float = 88.0
    sensor_height: float = 1.73
    sweeps: Tuple[int, int] = (6, 10)
    spacing: Tuple[float, float] = (1.0, 10.0)
    out_voxel: float = 0.15
    margin: float = 70.0              # street beyond the first / last sensor pose


class _Ground:
    """Height of the street surface: slope and undulation along x, road camber, kerbs."""

    def __init__(self, rng, road_half, walk):
        self.g = rng.uniform(-0.04, 0.04)
        self.a, self.lam, self.ph = rng.uniform(0, 0.6), rng.uniform(60, 200), rng.uniform(0, 2 * np.pi)
        self.cross = rng.uniform(-0.01, 0.01)
        self.rh, self.walk = road_half, walk
        self.kerb = rng.uniform(0.1, 0.16)

    def __call__(self, x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        base = self.g * x + self.a * np.sin(2 * np.pi * x / self.lam + self.ph) + self.cross * y
        ay = np.abs(y)
        road = 0.06 * (1 - np.clip(ay / self.rh, 0, 1) ** 2)
        side = self.kerb + 0.02 * np.clip((ay - self.rh) / self.walk, 0, 1)
        return base + np.where(ay <= self.rh, road, side)

    def mesh(self, x0, x1, ymax) -> Tuple[np.ndarray, np.ndarray]:
        xs = np.linspace(x0, x1, int((x1 - x0) / 2.0) + 2)
        half = np.concatenate([np.linspace(0, self.rh, 8), [self.rh + 0.005],
                               np.linspace(self.rh + 0.3, self.rh + self.walk, 4),
                               np.linspace(self.rh + self.walk + 2.0, ymax, 6)])
        ys = np.concatenate([-half[::-1], half[1:]])
        xx, yy = np.meshgrid(xs, ys, indexing="ij")
        zz = self(xx, yy)                 # the kerb is the step between |y| = rh and rh + 5 mm
        V = np.stack([xx, yy, zz], -1).reshape(-1, 3)
        nx, ny = len(xs), len(ys)
        i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
        a = (i * ny + j).ravel()
        b, c, d = a + ny, a + ny + 1, a + 1
        F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
        return V, F


def _car(mesh: MeshParts, rng, c, yaw, ground_z):
    L, W = rng.uniform(3.8, 4.9), rng.uniform(1.65, 1.9)
    lo, hi = 0.25, rng.uniform(0.8, 1.05)
    R = D.rot_z(yaw)
    base = np.array([c[0], c[1], ground_z])
    mesh.obox(base + R @ np.array([0, 0, (lo + hi) / 2]), (L, W, hi - lo), R)
    cl, ch = L * rng.uniform(0.45, 0.6), rng.uniform(0.4, 0.6)
    mesh.obox(base + R @ np.array([-L * rng.uniform(0.0, 0.1), 0, hi + ch / 2]), (cl, W - 0.12, ch), R)
    Rw = R @ D.rot_x(np.pi / 2)
    for sx in (-1, 1):
        for sy in (-1, 1):
            p = base + R @ np.array([sx * (L / 2 - 0.75), sy * (W / 2 - 0.12), 0.32])
            mesh.cylinder(p - Rw @ np.array([0, 0, 0.11]), 0.32, 0.22, R=Rw)


def _tree(mesh: MeshParts, rng, x, y, z):
    h = rng.uniform(2.2, 4.0)
    mesh.cylinder((x, y, z - 0.2), rng.uniform(0.1, 0.22), h + 0.5)
    r = rng.uniform(1.0, 2.5)
    rz = r * rng.uniform(0.7, 1.3)
    mesh.blob((x, y, z + h + 0.6 * rz), (r * rng.uniform(0.8, 1.2), r * rng.uniform(0.8, 1.2), rz),
              rng, rough=0.35)


def _building(mesh: MeshParts, rng, side, x0, x1, front, ground):
    """A façade facing the street at |y| = front, with piers, floor bands, balconies."""
    zg = float(ground(0.5 * (x0 + x1), side * front)) - 1.0
    h = rng.uniform(4.0, 22.0)
    depth = rng.uniform(8.0, 16.0)
    rec = rng.uniform(0.15, 0.45)
    y_face, y_back = side * (front + rec), side * (front + depth)
    mesh.box((x0, y_face, zg), (x1, y_back, zg + 1.0 + h))
    if rng.random() < 0.4:       # a setback upper part / roof structure
        mesh.box((x0 + rng.uniform(0, 3), side * (front + rec + rng.uniform(1, 4)), zg + 1.0 + h),
                 (x1 - rng.uniform(0, 3), y_back, zg + 1.0 + h + rng.uniform(1.5, 4)))
    step = rng.uniform(2.5, 4.5)
    pw = rng.uniform(0.25, 0.6)
    x = x0
    while x < x1 - 1e-6:                                  # piers
        mesh.box((x, side * front, zg), (min(x + pw, x1), y_face, zg + 1.0 + h))
        x += step
    mesh.box((x1 - pw, side * front, zg), (x1, y_face, zg + 1.0 + h))
    fh = rng.uniform(2.8, 3.5)
    z = zg + 1.0 + rng.uniform(2.5, 4.0)
    while z < zg + 1.0 + h - 0.5:                         # floor bands (window rows in between)
        mesh.box((x0, side * front, z), (x1, y_face, z + rng.uniform(0.25, 0.9)))
        if rng.random() < 0.25:                           # balcony
            bx = rng.uniform(x0, max(x0, x1 - 3))
            mesh.box((bx, side * (front - 1.2), z), (min(bx + 3, x1), side * front, z + 0.15))
            mesh.box((bx, side * (front - 1.2), z), (min(bx + 3, x1), side * (front - 1.15), z + 1.0))
        z += fh
    mesh.box((x0, side * front, zg + 1.0 + h - 0.4), (x1, y_face, zg + 1.0 + h))       # cornice


def build_street(rng: np.random.Generator, x0: float, x1: float):
    """(V, F, ground, info) of a straight street along x (road centre y = 0)."""
    rh, walk = rng.uniform(3.0, 6.0), rng.uniform(2.0, 4.5)
    ground = _Ground(rng, rh, walk)
    mesh = MeshParts()
    ymax = rh + walk + 45.0
    mesh.add(*ground.mesh(x0, x1, ymax))
    nb = 0
    for side in (-1, 1):
        x = x0
        while x < x1:
            w = rng.uniform(6.0, 22.0)
            if rng.random() < 0.15:                       # a gap / side street with a far façade
                gap = rng.uniform(4.0, 15.0)
                far = rh + walk + rng.uniform(15, 35)
                _building(mesh, rng, side, x, x + gap, far, ground)
                x += gap
                continue
            front = rh + walk + (rng.uniform(0.0, 3.0) if rng.random() < 0.4 else 0.0)
            _building(mesh, rng, side, x, min(x + w, x1), front, ground)
            nb += 1
            if rng.random() < 0.3:                        # a low wall / fence in front
                yf = side * (rh + walk - 0.2)
                z = float(ground(x + w / 2, yf))
                mesh.box((x, yf, z - 0.2), (min(x + w, x1), yf + side * 0.2, z + rng.uniform(0.6, 1.5)))
            x += w
        # street furniture on the sidewalk
        x = x0 + rng.uniform(0, 10)
        while x < x1:
            y = side * (rh + rng.uniform(0.4, 0.9))
            z = float(ground(x, y))
            if rng.random() < 0.5:
                hp = rng.uniform(4.0, 9.0)
                mesh.cylinder((x, y, z - 0.2), rng.uniform(0.06, 0.15), hp + 0.2)
                if rng.random() < 0.6:                    # lamp arm
                    mesh.box((x - 0.05, y, z + hp - 0.15), (x + 0.05, y - side * rng.uniform(1.0, 2.5), z + hp))
                if rng.random() < 0.3:                    # a sign
                    mesh.box((x - 0.3, y - 0.02, z + 2.0), (x + 0.3, y + 0.02, z + 2.6))
            else:
                _tree(mesh, rng, x, side * (rh + walk * rng.uniform(0.4, 0.7)), z)
            x += rng.uniform(6.0, 25.0)
        # parked cars along the kerb
        x = x0 + rng.uniform(0, 6)
        while x < x1:
            if rng.random() < 0.55:
                y = side * (rh - rng.uniform(1.0, 1.3))
                _car(mesh, rng, (x, y), rng.normal(0, 0.04) + (np.pi if rng.random() < 0.5 else 0.0),
                     float(ground(x, y)))
            x += rng.uniform(5.0, 7.5)
    V, F = mesh.arrays()
    return V, F, ground, {"road_half_width": rh, "sidewalk": walk, "buildings": nb,
                          "slope": ground.g}


def lidar_directions(cfg: OutdoorConfig) -> np.ndarray:
    el = np.deg2rad(np.linspace(cfg.elevation_deg[0], cfg.elevation_deg[1], cfg.beams))
    n_az = int(round(360.0 / cfg.azimuth_step_deg))
    az = np.deg2rad(np.arange(n_az) * 360.0 / n_az)
    ee, aa = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(ee) * np.cos(aa), np.cos(ee) * np.sin(aa), np.sin(ee)], -1).reshape(-1, 3)


def lidar_sweep(scene, world_from_sensor: np.ndarray, cfg: OutdoorConfig, rng) -> np.ndarray:
    """Points (sensor frame) of one spinning sweep with range noise and dropouts."""
    o3d = _o3d()
    d_s = lidar_directions(cfg)
    R, t = world_from_sensor[:3, :3], world_from_sensor[:3, 3]
    d_w = d_s @ R.T
    rays = np.concatenate([np.broadcast_to(t, d_w.shape), d_w], 1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    r = ans["t_hit"].numpy().astype(np.float64)
    n = ans["primitive_normals"].numpy()
    ok = np.isfinite(r) & (r >= cfg.range_min) & (r <= cfg.range_max)
    ok &= np.abs((n * d_w).sum(1)) >= math.cos(math.radians(cfg.grazing_deg))
    ok &= rng.random(len(r)) >= cfg.dropout
    rr = r[ok] + rng.normal(0.0, cfg.range_noise, int(ok.sum()))
    return d_s[ok] * rr[:, None]


def simulate_street(seed: int, index: int, cfg: Optional[OutdoorConfig] = None, keep_mesh: bool = False) -> Dict:
    """Outdoor scene ``index``: sweeps (in their sensor frames) and world_from_sensor poses."""
    cfg = cfg or OutdoorConfig()
    rng = np.random.default_rng([seed, KIND_CODE["outdoor"], index])
    n = int(rng.integers(cfg.sweeps[0], cfg.sweeps[1] + 1))
    steps = rng.uniform(*cfg.spacing, n - 1)
    xs = cfg.margin + np.concatenate([[0.0], np.cumsum(steps)])
    V, F, ground, info = build_street(rng, 0.0, xs[-1] + cfg.margin)
    scene = _raycasting_scene(V, F)
    rh = info["road_half_width"]
    s = (xs - xs[0]) / 20.0
    # between the parked cars (their inner side is at least rh - 2.25 m from the road centre)
    lane = max(rh - 2.8, 0.0) * (rng.uniform(-0.6, 0.6) + 0.4 * _smooth(rng, s, freq=(0.05, 0.2)))
    heading = 0.0 if rng.random() < 0.5 else np.pi
    yaw = heading + np.deg2rad(3.0) * _smooth(rng, s, freq=(0.05, 0.3))
    clouds, poses = [], []
    o3d = _o3d()
    for k in range(n):                     # keep the sensor clear of anything (e.g. a tree crown)
        p = np.array([[xs[k], lane[k], float(ground(xs[k], lane[k])) + cfg.sensor_height]], np.float32)
        if float(scene.compute_distance(o3d.core.Tensor(p)).numpy()[0]) < 0.6:
            lane[k] = 0.0
    for x, y, ps in zip(xs, lane, yaw):
        z = float(ground(x, y)) + cfg.sensor_height
        slope = (float(ground(x + 1.0, y)) - float(ground(x - 1.0, y))) / 2.0
        pitch = -math.atan(slope * math.cos(ps))
        roll = rng.normal(0, np.deg2rad(0.4))
        T = _rigid(D.rot_z(ps) @ D.rot_y(pitch) @ D.rot_x(roll), np.array([x, y, z]))
        pts = lidar_sweep(scene, T, cfg, rng)
        clouds.append(D.voxel_downsample(pts, cfg.out_voxel).astype(np.float32))
        poses.append(T)
    out = {"kind": "outdoor", "clouds": clouds, "poses": np.stack(poses), "trajectory": np.zeros(n, np.int64),
           "voxel": cfg.out_voxel, "info": info, "config": asdict(cfg)}
    if keep_mesh:
        out["mesh"] = (V, F)
    return out


# ---------------------------------------------------------------------------------------------
# overlap, cache files
# ---------------------------------------------------------------------------------------------


def relative_pose(poses: np.ndarray, i: int, j: int) -> np.ndarray:
    """T mapping cloud i's frame into cloud j's frame: tgt_from_src = inv(world_from_j) world_from_i."""
    return _inv(poses[j]) @ poses[i]


def overlap_fraction(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, radius: float,
                     max_points: int = OVERLAP_MAX_POINTS) -> float:
    """Share of (a strided subset of) the source points within ``radius`` of the target after T."""
    o3d = _o3d()
    if len(src) == 0 or len(tgt) == 0:
        return 0.0
    s = np.asarray(src, np.float64)[:: max(1, len(src) // max_points)] @ T[:3, :3].T + T[:3, 3]
    ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(s))
    pt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(tgt, np.float64)))
    d = np.asarray(ps.compute_point_cloud_distance(pt))
    return float((d <= radius).mean())


def overlap_matrix(clouds: Sequence[np.ndarray], poses: np.ndarray, radius: float) -> np.ndarray:
    n = len(clouds)
    M = np.zeros((n, n), dtype=np.float64)
    for i in range(n):
        for j in range(n):
            if i != j:
                M[i, j] = overlap_fraction(clouds[i], clouds[j], relative_pose(poses, i, j), radius)
            else:
                M[i, j] = 1.0
    return M


def save_scene(path: str, scene: Dict, seed: int, index: int, overlap_voxels: float = OVERLAP_VOXELS):
    clouds = scene["clouds"]
    offsets = np.concatenate([[0], np.cumsum([len(c) for c in clouds])]).astype(np.int64)
    ov = overlap_matrix(clouds, scene["poses"], overlap_voxels * scene["voxel"])
    tmp = path + ".tmp.npz"
    np.savez_compressed(
        tmp, kind=np.array(scene["kind"]), points=np.concatenate(clouds, 0).astype(np.float32),
        offsets=offsets, poses=scene["poses"].astype(np.float64), trajectory=scene["trajectory"],
        voxel=np.float64(scene["voxel"]), overlap=ov, overlap_voxels=np.float64(overlap_voxels),
        seed=np.int64(seed), index=np.int64(index),
        meta=np.array(json.dumps({"info": scene["info"], "config": scene["config"]})))
    os.replace(tmp, path)
    return ov


def load_scene(path: str) -> Dict:
    with np.load(path, allow_pickle=False) as z:
        pts, off = z["points"], z["offsets"]
        out = {"kind": str(z["kind"]), "clouds": [pts[off[k]:off[k + 1]] for k in range(len(off) - 1)],
               "poses": z["poses"], "trajectory": z["trajectory"], "voxel": float(z["voxel"]),
               "name": os.path.splitext(os.path.basename(path))[0]}
        if "overlap" in z.files:
            out["overlap"] = z["overlap"]
            out["overlap_voxels"] = float(z["overlap_voxels"])
        out["meta"] = json.loads(str(z["meta"])) if "meta" in z.files else {}
    return out


# ---------------------------------------------------------------------------------------------
# training pairs
# ---------------------------------------------------------------------------------------------

OVERLAP_BINS = np.linspace(0.0, 1.0, 11)


class SimPairSource:
    """Pairs of simulated fragments / sweeps in the scan convention, like
    :class:`pcam_train.data.RealPairSource`: the source is aligned by the ground truth, turned by
    a random rotation (up to ``max_angle_deg`` per axis, about its centroid) and both clouds go
    through :func:`pcam_train.data.scan_convention`; ``Q ≈ R P + t``.

    Every directed pair (src i, tgt j) of one scene whose overlap (share of the points of i within
    ``overlap_voxels`` storage voxels of j after the GT alignment) lies in
    [min_overlap, max_overlap] is kept (clouds under ``MIN_CLOUD_POINTS`` points never are); the
    overlaps come from the cache file, or are computed here if it holds none for
    ``overlap_voxels``.  Outdoor pairs are drawn with probability
    ``outdoor_share`` (when both kinds exist).

    ``prethin > 0`` thins each cloud once at load time (after the overlaps are known) with
    :func:`pcam_train.data.voxel_downsample` at ``prethin · voxel_fraction · robust_radius(cloud)``,
    which makes :meth:`sample` faster.  That voxel is never larger than the one
    :func:`~pcam_train.data.scan_convention` applies later, but the second voxelisation on a turned
    grid then finds fewer points (LiDAR pairs often drop below ``num_points`` at ``prethin=1``), so
    the default 0 keeps the stored clouds as they are."""

    def __init__(self, cache_dir: str, num_points: int = 768, voxel_fraction: float = 0.025,
                 max_angle_deg: float = 45.0, min_overlap: float = 0.1, max_overlap: float = 0.8,
                 outdoor_share: float = 0.4, overlap_voxels: float = OVERLAP_VOXELS,
                 prethin: float = 0.0):
        files = sorted(glob.glob(os.path.join(cache_dir, "*.npz")))
        files = [f for f in files if not f.endswith(".tmp.npz")]
        if not files:
            raise FileNotFoundError(
                f"SimPairSource: no simulated scenes (*.npz) in {cache_dir!r}; generate them with "
                f"`python -m pcam_train.simulate --out {cache_dir} --indoor-rooms N --outdoor-streets M`")
        self.cache_dir = cache_dir
        self.num_points = num_points
        self.voxel_fraction = voxel_fraction
        self.max_angle_deg = max_angle_deg
        self.min_overlap, self.max_overlap = min_overlap, max_overlap
        self.outdoor_share = outdoor_share
        self.scenes: List[Dict] = []
        self.pairs: Dict[str, List[Tuple[int, int, int, float]]] = {"indoor": [], "outdoor": []}
        self.candidates = {"indoor": 0, "outdoor": 0}
        for f in files:
            sc = load_scene(f)
            if sc.get("overlap") is None or abs(sc.get("overlap_voxels", -1.0) - overlap_voxels) > 1e-9:
                sc["overlap"] = overlap_matrix(sc["clouds"], sc["poses"], overlap_voxels * sc["voxel"])
            if prethin > 0:
                sc["clouds"] = [D.voxel_downsample(np.asarray(c, np.float64),
                                                   prethin * voxel_fraction * D.robust_radius(c))
                                if len(c) > 0 else c for c in sc["clouds"]]
            s = len(self.scenes)
            self.scenes.append(sc)
            n = len(sc["clouds"])
            for i in range(n):
                for j in range(n):
                    if i == j:
                        continue
                    self.candidates[sc["kind"]] += 1
                    ov = float(sc["overlap"][i, j])
                    big = min(len(sc["clouds"][i]), len(sc["clouds"][j])) >= MIN_CLOUD_POINTS
                    if big and min_overlap <= ov <= max_overlap:
                        self.pairs[sc["kind"]].append((s, i, j, ov))
        if not self.pairs["indoor"] and not self.pairs["outdoor"]:
            raise ValueError(f"SimPairSource: no pair in {cache_dir!r} has an overlap in "
                             f"[{min_overlap}, {max_overlap}]")

    def __len__(self):
        return len(self.pairs["indoor"]) + len(self.pairs["outdoor"])

    def overlap_histogram(self, kind: Optional[str] = None) -> Dict[str, int]:
        """Counts of the kept pairs' overlaps per 10 % bin ({'0-10%': n, ...}); kind None: all."""
        kinds = [kind] if kind else ["indoor", "outdoor"]
        ov = np.array([p[3] for k in kinds for p in self.pairs[k]], dtype=np.float64)
        counts, _ = np.histogram(ov, bins=OVERLAP_BINS)
        return {f"{10 * b}-{10 * (b + 1)}%": int(c) for b, c in enumerate(counts)}

    def pair_clouds(self, kind: str, k: int):
        """(src cloud, tgt cloud, T tgt_from_src, name) of kept pair k of ``kind``."""
        s, i, j, _ = self.pairs[kind][k]
        sc = self.scenes[s]
        return sc["clouds"][i], sc["clouds"][j], relative_pose(sc["poses"], i, j), f"sim_{kind}:{sc['name']}:{i}->{j}"

    def sample(self, rng: np.random.Generator) -> D.Pair:
        if self.pairs["outdoor"] and (not self.pairs["indoor"] or rng.random() < self.outdoor_share):
            kind = "outdoor"
        else:
            kind = "indoor"
        src, tgt, T, name = self.pair_clouds(kind, int(rng.integers(len(self.pairs[kind]))))
        P0 = np.asarray(src, np.float64) @ T[:3, :3].T + T[:3, 3]     # in the target frame
        Q0 = np.asarray(tgt, np.float64)
        a = np.deg2rad(self.max_angle_deg)
        R = D.rot_x(rng.uniform(-a, a)) @ D.rot_y(rng.uniform(-a, a)) @ D.rot_z(rng.uniform(-a, a))
        c = P0.mean(0)
        P1 = (P0 - c) @ R + c                                  # R^T (p - c) + c: Q0 ≈ R (P1 - c) + c
        P, Q, (mp, mq, s) = D.scan_convention(P1, Q0, self.num_points, self.voxel_fraction, rng)
        t = s * (R @ (mp - c) + c - mq)
        return {"P": P, "Q": Q, "R": R, "t": t, "name": name}


# ---------------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------------


def generate(out: str, indoor_rooms: int, outdoor_streets: int, seed: int, first: int = 0,
             indoor_cfg: Optional[IndoorConfig] = None, outdoor_cfg: Optional[OutdoorConfig] = None,
             log=print, skip_existing: bool = False) -> List[str]:
    os.makedirs(out, exist_ok=True)
    jobs = [("indoor", first + k) for k in range(indoor_rooms)] + \
           [("outdoor", first + k) for k in range(outdoor_streets)]
    paths = []
    t_all = time.time()
    for n, (kind, idx) in enumerate(jobs):
        path = os.path.join(out, f"{kind}_{idx:04d}.npz")
        if skip_existing and os.path.exists(path):
            log(f"[{n + 1}/{len(jobs)}] {kind}_{idx:04d}: exists, skipped", flush=True)
            paths.append(path)
            continue
        t0 = time.time()
        if kind == "indoor":
            sc = simulate_room(seed, idx, indoor_cfg)
        else:
            sc = simulate_street(seed, idx, outdoor_cfg)
        t1 = time.time()
        ov = save_scene(path, sc, seed, idx)
        sizes = [len(c) for c in sc["clouds"]]
        ext = [float(np.ptp(c, axis=0).max()) if len(c) else 0.0 for c in sc["clouds"]]
        offd = ov[~np.eye(len(ov), dtype=bool)]
        log(f"[{n + 1}/{len(jobs)}] {kind}_{idx:04d}: {len(sizes)} clouds, points {min(sizes)}-{max(sizes)}, "
            f"extent {min(ext):.1f}-{max(ext):.1f} m, overlap {offd.min():.2f}-{offd.max():.2f}; "
            f"{time.time() - t0:.1f} s (scan {t1 - t0:.1f} s)", flush=True)
        paths.append(path)
    log(f"done: {len(jobs)} scenes in {time.time() - t_all:.0f} s", flush=True)
    return paths


def main(argv=None):
    ap = argparse.ArgumentParser(description="generate simulated RGB-D fragments and LiDAR sweeps")
    ap.add_argument("--out", required=True, help="cache folder (one npz per scene)")
    ap.add_argument("--indoor-rooms", type=int, default=0)
    ap.add_argument("--outdoor-streets", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--first", type=int, default=0, help="index of the first scene of each kind")
    ap.add_argument("--frames-per-fragment", type=int, default=IndoorConfig.frames_per_fragment)
    ap.add_argument("--resolution", type=int, nargs=2, default=(IndoorConfig.width, IndoorConfig.height),
                    metavar=("W", "H"), help="depth image size")
    ap.add_argument("--skip-existing", action="store_true",
                    help="keep scene files already in --out (resume an interrupted run)")
    args = ap.parse_args(argv)
    icfg = IndoorConfig(width=args.resolution[0], height=args.resolution[1],
                        frames_per_fragment=args.frames_per_fragment)
    generate(args.out, args.indoor_rooms, args.outdoor_streets, args.seed, args.first, icfg, OutdoorConfig(),
             skip_existing=args.skip_existing)


if __name__ == "__main__":
    main()
