"""PyTorch re-implementation of the released PCAM network (Cao et al., ICCV 2021).

Written from ``shared/design/pcam-spec.md``; the module tree reproduces the released
``PoseEstimator`` state_dict key for key (741 entries, see ``state_dict_keys.txt``), so a
released checkpoint's ``ckpt['net']`` loads with ``strict=True``.

Conventions
-----------
* The public ``PoseEstimator.forward`` takes channel-first clouds ``P (B,3,N)``, ``Q (B,3,M)``
  and int64 neighbour tables ``nbr (B,N,K)`` (K = 32 in PCAM), like the released code.
* Internally every feature tensor is kept **point-major** ``(B, N, C)``; this avoids transposes
  around the gathers and the attention matmuls.  Channel order and every reduction are the
  same as in the spec, only the memory layout differs.
* Neighbour geometry (local offsets, raw distances and the flat gather index) depends only on
  the coordinates and the table, so it is computed once per cloud (:class:`Geometry`) and
  shared by all FKAConv layers that run on that cloud (matcher and confidence estimator).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

NUM_NEIGHBORS = 32
KERNEL_SIZE = 16
SOFTMAX_TEMPERATURE = 0.03
IN_EPS = 1e-5

# Fast training path (see FKAConv._forward_fast): mathematically identical to the literal
# forward, different only by float rounding.  Off by default so that eval / parity outputs and
# the tests are bit-for-bit the literal path; the trainer turns it on with set_fast_training.
FAST_TRAIN = False


def set_fast_training(on: bool = True) -> None:
    global FAST_TRAIN
    FAST_TRAIN = bool(on)

# channel lists of the matcher encoders (spec §6); nb_encoders = 2/4/6 keep a prefix,
# 8 appends two more [256,128,128,128] encoders.
_ENCODER_CHANNELS = [
    [3, 32, 32, 32],
    [64, 32, 32, 32],
    [64, 64, 64, 64],
    [128, 64, 64, 64],
    [128, 128, 128, 128],
    [256, 128, 128, 128],
    [256, 128, 128, 128],
    [256, 128, 128, 128],
]
_CONFID_CHANNELS = [6, 16, 16, 16, 32, 32, 32, 64, 64, 64]


# ---------------------------------------------------------------------------------------------
# neighbour search
# ---------------------------------------------------------------------------------------------

def knn(points: torch.Tensor, k: int = NUM_NEIGHBORS, chunk: int = 1024) -> torch.Tensor:
    """Exact brute-force kNN of a cloud in itself.

    ``points``: (N, 3) float32.  Returns (N, k) int64.  The squared distance is computed in
    float32 as ``((dx*dx) + dy*dy) + dz*dz`` with explicit differences, rows are sorted with a
    *stable* ascending argsort (ties keep the lower index first) and the first k columns are
    kept, so the point itself is column 0 unless an exact duplicate exists.
    """
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"knn expects (N, 3) points, got {tuple(points.shape)}")
    pts = points.detach().to(torch.float32)
    n = pts.shape[0]
    if n < k:
        raise ValueError(f"knn needs at least k={k} points, got {n}")
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    out = torch.empty((n, k), dtype=torch.int64, device=pts.device)
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        dx = x[s:e, None] - x[None, :]
        dy = y[s:e, None] - y[None, :]
        dz = z[s:e, None] - z[None, :]
        d2 = dx * dx
        d2 = d2 + dy * dy
        d2 = d2 + dz * dz
        out[s:e] = torch.argsort(d2, dim=1, stable=True)[:, :k]
    return out


# ---------------------------------------------------------------------------------------------
# shared neighbourhood geometry
# ---------------------------------------------------------------------------------------------

@dataclass
class Geometry:
    """Per-cloud neighbourhood data shared by every FKAConv layer run on that cloud.

    flat_index: (B*N*K,) int64 index into the flattened (B*N, C) point-major feature array.
    local:      (B, N, K, 3) offsets neighbour - support point (un-normalised).
    dist:       (B, N, K) Euclidean length of ``local`` (gradient stopped).
    """

    batch: int
    num_points: int
    k: int
    flat_index: torch.Tensor
    local: torch.Tensor
    dist: torch.Tensor
    sequential: bool = False   # batch elements stand for consecutive single-cloud calls

    @staticmethod
    def build(points_pm: torch.Tensor, nbr: torch.Tensor, sequential: bool = False) -> "Geometry":
        """points_pm: (B, N, 3) point-major coordinates; nbr: (B, N, K) int64."""
        b, n, _ = points_pm.shape
        if nbr.shape[0] != b or nbr.shape[1] != n:
            raise ValueError(
                f"neighbour table {tuple(nbr.shape)} does not match cloud {tuple(points_pm.shape)}")
        k = nbr.shape[2]
        nbr = nbr.to(torch.int64)
        offs = (torch.arange(b, device=nbr.device, dtype=torch.int64) * n).view(b, 1, 1)
        flat_index = (nbr + offs).reshape(-1)
        geom = Geometry(b, n, k, flat_index, None, None, sequential)  # type: ignore[arg-type]
        nb = geom.gather(points_pm)                      # (B, N, K, 3)
        local = nb - points_pm.unsqueeze(2)
        ld = local.detach()
        dist = torch.sqrt((ld * ld).sum(-1))
        geom.local = local
        geom.dist = dist
        return geom

    def local_stats(self):
        """(mean (B,1,3), covariance (B,3,3)) of ``local`` over points x neighbours (biased),
        computed once per cloud in float64 and cached (used by the fast bn1 folding)."""
        st = getattr(self, "_stats", None)
        if st is None:
            ld = self.local.detach().to(torch.float64).reshape(self.batch, -1, 3)
            mu = ld.mean(dim=1, keepdim=True)
            c = ld - mu
            cov = torch.matmul(c.transpose(1, 2), c) / ld.shape[1]
            dt = self.local.dtype
            st = (mu.to(dt), cov.to(dt), mu, cov)
            self._stats = st
        return st

    def gather(self, feats_pm: torch.Tensor) -> torch.Tensor:
        """(B, N, C) point-major features -> (B, N, K, C) neighbour features."""
        b, n, c = feats_pm.shape
        g = feats_pm.reshape(b * n, c).index_select(0, self.flat_index)
        return g.view(b, n, self.k, c)


def instance_norm(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                  dims, eps: float = IN_EPS) -> torch.Tensor:
    """Affine instance norm of a channels-last tensor, statistics over ``dims`` (biased var)."""
    var, mean = torch.var_mean(x, dim=dims, correction=0, keepdim=True)
    return (x - mean) / torch.sqrt(var + eps) * weight + bias


def _fast_stats(x3: torch.Tensor):
    """Per-channel (mean, biased var) of (B, L, C) over L, shapes (B, 1, C).

    One pass (E[x²] − E[x]²), much faster on CPU than torch.var_mean over a non-inner axis;
    used only by the fast training path (values are O(1) after the preceding norms)."""
    mean = x3.mean(dim=1, keepdim=True)
    var = (x3 * x3).mean(dim=1, keepdim=True) - mean * mean
    return mean, torch.clamp(var, min=0.0)


class InstanceNorm(nn.Module):
    """InstanceNorm1d/2d(C, affine=True), no running stats, eps 1e-5 (state keys weight/bias).

    Applied to channels-last tensors; statistics are taken over every axis except batch and
    channel: the points (1d) or points x neighbours (2d, inside FKAConv).
    """

    def __init__(self, channels: int, eps: float = IN_EPS):
        super().__init__()
        self.channels = channels
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if FAST_TRAIN and self.training:
            b, c = x.shape[0], x.shape[-1]
            mean, var = _fast_stats(x.reshape(b, -1, c))
            s = self.weight / torch.sqrt(var + self.eps)                    # (B, 1, C)
            shp = (b,) + (1,) * (x.dim() - 2) + (c,)
            return torch.addcmul((self.bias - mean * s).view(shp), x, s.view(shp))
        dims = tuple(range(1, x.dim() - 1))
        return instance_norm(x, self.weight, self.bias, dims, self.eps)


# ---------------------------------------------------------------------------------------------
# FKAConv (spec §2)
# ---------------------------------------------------------------------------------------------

class FKAConv(nn.Module):
    """FKAConv(C_in, C_out, kernel_size=16), bias False, as PCAM builds it.

    Parameter registration order reproduces the released state_dict:
    norm_radius, alpha, beta, cv, fc1, fc2, fc3, bn1, bn2.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = KERNEL_SIZE):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.norm_radius = nn.Parameter(torch.ones(1), requires_grad=False)
        self.alpha = nn.Parameter(torch.ones(1))
        self.beta = nn.Parameter(torch.ones(1))
        self.cv = nn.Conv2d(in_channels, out_channels, (1, kernel_size), bias=False)
        self.fc1 = nn.Conv2d(3, kernel_size, 1, bias=False)
        self.fc2 = nn.Conv2d(2 * kernel_size, kernel_size, 1, bias=False)
        self.fc3 = nn.Conv2d(2 * kernel_size, kernel_size, 1, bias=False)
        self.bn1 = InstanceNorm(kernel_size)
        self.bn2 = InstanceNorm(kernel_size)

    def forward(self, x_pm: torch.Tensor, geom: Geometry) -> torch.Tensor:
        """x_pm: (B, N, C_in) point-major input features; returns (B, N, C_out)."""
        j = self.kernel_size
        k = geom.k
        dist = geom.dist                                     # (B, N, K), no grad

        if self.training and geom.sequential and geom.batch > 1:
            # stacked clouds standing for consecutive calls (fast training path): the radius is
            # updated once per cloud in batch order and each cloud uses its own updated value,
            # exactly as if the clouds had been run one after the other.
            with torch.no_grad():
                per = dist.max(dim=2).values.mean(dim=1)              # (B,)
                r = self.norm_radius.detach().clone()
                rs = []
                for bi in range(geom.batch):
                    r = r * 0.9 + 0.1 * per[bi]
                    rs.append(r)
                self.norm_radius.copy_(r)
            return self._forward_fast(x_pm, geom, torch.cat(rs).view(geom.batch, 1, 1))
        if self.training:
            # §2.3: running update of the radius, then normalise with the updated value
            with torch.no_grad():
                mean_radius = dist.max(dim=2).values.mean()
                self.norm_radius.mul_(0.9).add_(0.1 * mean_radius)
        radius = self.norm_radius.detach().clone()
        if FAST_TRAIN and self.training:
            return self._forward_fast(x_pm, geom, radius)
        pts = geom.local / radius                            # (B, N, K, 3)

        # distance weights on raw distances
        dw = torch.sigmoid(-self.alpha * dist + self.beta)   # (B, N, K)
        sw = dw.sum(dim=2, keepdim=True)
        sw = sw + (sw == 0).to(sw.dtype) + 1e-6
        dw = dw / sw * k
        dw4 = dw.unsqueeze(-1)                               # (B, N, K, 1)

        w1 = self.fc1.weight.view(j, 3)
        w2 = self.fc2.weight.view(j, 2 * j)
        w3 = self.fc3.weight.view(j, 2 * j)

        h = torch.relu(self.bn1(torch.matmul(pts, w1.t())))             # (B, N, K, 16)
        m = torch.max(h * dw4, dim=2, keepdim=True).values.expand_as(h)
        h = torch.cat([h, m], dim=-1)                                     # (B, N, K, 32)
        h = torch.relu(self.bn2(torch.matmul(h, w2.t())))
        m = torch.max(h * dw4, dim=2, keepdim=True).values.expand_as(h)
        h = torch.cat([h, m], dim=-1)
        wk = torch.relu(torch.matmul(h, w3.t())) * dw4                    # (B, N, K, 16)

        xg = geom.gather(x_pm)                                            # (B, N, K, C_in)
        z = torch.matmul(wk.transpose(2, 3), xg)                          # (B, N, 16, C_in)
        b, n = z.shape[0], z.shape[1]
        z = z.reshape(b, n, j * self.in_channels)                         # index j*C_in + c
        wcv = self.cv.weight.view(self.out_channels, self.in_channels, j)
        wcv = wcv.transpose(1, 2).reshape(self.out_channels, j * self.in_channels)
        return torch.matmul(z, wcv.t())                                   # (B, N, C_out)


    def _forward_fast(self, x_pm: torch.Tensor, geom: Geometry, radius: torch.Tensor) -> torch.Tensor:
        """Same function as the literal forward, reorganised for speed (training):

        * bn1 of the linear map pts·w1ᵀ is folded into that map: its per-channel mean and
          variance follow exactly from the mean / covariance of the neighbour offsets, which
          are computed once per cloud (Geometry.local_stats), so no N×K×16 statistics pass;
        * cat([h, max_k h]) · w2ᵀ is split as h·w2aᵀ + (max_k h)·w2bᵀ (the max term is a per-point
          row, broadcast over K), so the N×K×32 concatenation is never built; same for fc3;
        * bn2 uses one var_mean and a single scale/shift.
        """
        j = self.kernel_size
        b = geom.batch
        mu, cov, _, _ = geom.local_stats()                    # (B,1,3), (B,3,3)
        kernel_fn = _COMPILED_KERNEL_WEIGHTS or _kernel_weights
        wk = kernel_fn(geom.local.reshape(b, -1, 3), geom.dist, mu, cov, radius,
                       self.fc1.weight.view(j, 3), self.fc2.weight.view(j, 2 * j),
                       self.fc3.weight.view(j, 2 * j), self.bn1.weight, self.bn1.bias,
                       self.bn2.weight, self.bn2.bias, self.alpha, self.beta)
        xg = geom.gather(x_pm)                                # (B, N, K, C_in)
        z = torch.matmul(wk.transpose(2, 3), xg)              # (B, N, 16, C_in)
        n = z.shape[1]
        z = z.reshape(b, n, j * self.in_channels)
        wcv = self.cv.weight.view(self.out_channels, self.in_channels, j)
        wcv = wcv.transpose(1, 2).reshape(self.out_channels, j * self.in_channels)
        return torch.matmul(z, wcv.t())


def _kernel_weights(loc, dist, mu, cov, radius, w1, w2, w3, g1, b1, g2, b2, alpha, beta):
    """FKAConv's kernel weights (the fast training path): relu(fc3(...)) * distance weights,
    (B, N, K, 16).  A pure function of the neighbourhood geometry and the layer's small
    parameters, with the same shapes in every layer, so one compiled graph serves all layers
    (see :func:`compile_kernel_weights`).  loc: (B, N*K, 3); dist: (B, N, K)."""
    b, n, k = dist.shape
    j = w1.shape[0]
    w1s = w1.t() / radius                                 # (3, 16): pts = local / r
    mean_a = torch.matmul(mu, w1s)                        # (B, 1, 16)
    var_a = (torch.matmul(cov, w1s) * w1s).sum(dim=1, keepdim=True)   # (B, 1, 16)
    scale1 = g1 / torch.sqrt(var_a + IN_EPS)              # (B, 1, 16)
    wa = (w1s * scale1)                                   # (B, 3, 16)
    ca = b1 - mean_a * scale1                             # (B, 1, 16)
    h = torch.relu(torch.baddbmm(ca, loc, wa)).view(b, n, k, j)

    dw = torch.sigmoid(-alpha * dist + beta)              # (B, N, K)
    sw = dw.sum(dim=2, keepdim=True)
    sw = sw + (sw == 0).to(sw.dtype) + 1e-6
    dw4 = (dw / sw * k).unsqueeze(-1)                     # (B, N, K, 1)

    m = torch.max(h * dw4, dim=2, keepdim=True).values    # (B, N, 1, 16)
    h = torch.matmul(h, w2[:, :j].t()) + torch.matmul(m, w2[:, j:].t())
    mean, var = _fast_stats(h.view(b, -1, j))
    s2 = g2 / torch.sqrt(var + IN_EPS)
    h = torch.addcmul((b2 - mean * s2).unsqueeze(1), h, s2.unsqueeze(1))
    h = torch.relu(h)
    m = torch.max(h * dw4, dim=2, keepdim=True).values
    h = torch.matmul(h, w3[:, :j].t()) + torch.matmul(m, w3[:, j:].t())
    return torch.relu(h) * dw4


_COMPILED_KERNEL_WEIGHTS = None


def compile_kernel_weights(on: bool = True) -> None:
    """torch.compile (inductor) the kernel-weight MLP of the fast training path.  It fuses the
    elementwise chains over the (B, N, K, 16) tensors, which dominate the step's non-GEMM time.
    One graph per crop size (the shapes do not depend on the layer)."""
    global _COMPILED_KERNEL_WEIGHTS
    _COMPILED_KERNEL_WEIGHTS = torch.compile(_kernel_weights, dynamic=False) if on else None


class Conv(nn.Module):
    """``lcp_nn.Conv`` wrapper: FKAConv, then normalisation, then activation (spec §3)."""

    def __init__(self, network: FKAConv, norm: Optional[InstanceNorm], activation: Optional[str]):
        super().__init__()
        self.network = network
        self.norm = norm
        if activation not in (None, "relu", "sigmoid"):
            raise ValueError(activation)
        self.activation = activation

    def forward(self, x_pm: torch.Tensor, geom: Geometry) -> torch.Tensor:
        y = self.network(x_pm, geom)
        if self.norm is not None:
            y = self.norm(y)
        if self.activation == "relu":
            y = torch.relu(y)
        elif self.activation == "sigmoid":
            y = torch.sigmoid(y)
        return y


class Block(nn.Module):
    """Residual block (spec §4)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.enc1 = Conv(FKAConv(out_channels, out_channels), InstanceNorm(out_channels), "relu")
        self.enc2 = Conv(FKAConv(out_channels, out_channels), InstanceNorm(out_channels), None)
        if in_channels != out_channels:
            self.conv = nn.Conv1d(in_channels, out_channels, 1, bias=True)
            self.norm = InstanceNorm(out_channels)
        else:
            self.conv = None
            self.norm = None

    def forward(self, x_pm: torch.Tensor, geom: Geometry) -> torch.Tensor:
        if self.conv is not None:
            w = self.conv.weight.view(self.out_channels, self.in_channels)
            skip = self.norm(torch.matmul(x_pm, w.t()) + self.conv.bias)
        else:
            skip = x_pm
        h = self.enc1(skip, geom)
        h = self.enc2(h, geom)
        return torch.relu(skip + h)


class Encoder(nn.Module):
    """A chain of Blocks c0->c1->...; all share the cloud's coordinates and neighbour table."""

    def __init__(self, channels: List[int]):
        super().__init__()
        self.channels = list(channels)
        self.layers = nn.ModuleList(
            [Block(channels[i], channels[i + 1]) for i in range(len(channels) - 1)])

    def forward(self, x_pm: torch.Tensor, geom: Geometry) -> torch.Tensor:
        for layer in self.layers:
            x_pm = layer(x_pm, geom)
        return x_pm


# ---------------------------------------------------------------------------------------------
# PointMatcher (spec §6)
# ---------------------------------------------------------------------------------------------

def cross_attention(e_p: torch.Tensor, e_q: torch.Tensor):
    """Row and column log-softmax of the cosine scores / 0.03.  e_*: (B, N|M, C) point-major."""
    n_p = F.normalize(e_p, p=2, dim=-1)
    n_q = F.normalize(e_q, p=2, dim=-1)
    scores = torch.matmul(n_p, n_q.transpose(1, 2)) / SOFTMAX_TEMPERATURE   # (B, N, M)
    return F.log_softmax(scores, dim=2), F.log_softmax(scores, dim=1)


class PointMatcher(nn.Module):
    def __init__(self, nb_encoders: int = 6, last_attention: bool = False):
        super().__init__()
        if not 1 <= nb_encoders <= len(_ENCODER_CHANNELS):
            raise ValueError(f"nb_encoders must be in 1..{len(_ENCODER_CHANNELS)}")
        self.nb_encoders = nb_encoders
        self.last_attention = last_attention
        self.encoders = nn.ModuleList([Encoder(_ENCODER_CHANNELS[l]) for l in range(nb_encoders)])

    def forward(self, p_pm: torch.Tensor, q_pm: torch.Tensor, geom_p: Geometry, geom_q: Geometry,
                need_col: bool = False, return_intermediates: bool = False) -> Dict[str, object]:
        """Returns {'log_attn': Λ (B,N,M), 'log_attn_col': Λ_col or None, and, with
        return_intermediates, lists 'E_P','E_Q' (per encoder) and 'X_P','X_Q' (per exchange,
        encoders 0..L-2), all point-major (B, N, C)}."""
        f_p, f_q = p_pm, q_pm
        lam = None
        lam_col = None
        inter = {"E_P": [], "E_Q": [], "X_P": [], "X_Q": []}
        last = self.nb_encoders - 1
        for l, enc in enumerate(self.encoders):
            e_p = enc(f_p, geom_p)
            e_q = enc(f_q, geom_q)
            la_row, la_col = cross_attention(e_p, e_q)
            if self.last_attention:
                if l == last:
                    lam, lam_col = la_row, la_col
            else:
                lam = la_row if lam is None else lam + la_row
                if need_col:
                    lam_col = la_col if lam_col is None else lam_col + la_col
            if return_intermediates:
                inter["E_P"].append(e_p)
                inter["E_Q"].append(e_q)
            if l < last:   # the exchange after the last encoder is never used
                x_p = torch.matmul(torch.exp(la_row), e_q)                  # (B, N, C)
                x_q = torch.matmul(torch.exp(la_col).transpose(1, 2), e_p)  # (B, M, C)
                if return_intermediates:
                    inter["X_P"].append(x_p)
                    inter["X_Q"].append(x_q)
                f_p = torch.cat([e_p, x_p], dim=-1)
                f_q = torch.cat([e_q, x_q], dim=-1)
        out: Dict[str, object] = {"log_attn": lam, "log_attn_col": lam_col if need_col else None}
        if return_intermediates:
            out.update(inter)
        return out


def soft_map(log_attn: torch.Tensor, dim: int = 2) -> torch.Tensor:
    """exp(Λ) / max(Σ exp(Λ), 1e-12) along ``dim`` -- deliberately *not* max-stabilised."""
    a = torch.exp(log_attn)
    return a / torch.clamp(a.sum(dim=dim, keepdim=True), min=1e-12)


def match_points(log_attn: torch.Tensor, target_pm: torch.Tensor, sparse: bool, dim: int = 2):
    """Matched points.  dim=2: Λ rows over the target (P->Q, target = Q (B,M,3));
    dim=1: Λ_col columns over the source (Q->P, target = P (B,N,3)).
    Returns (matched (B, rows, 3), argmax or None)."""
    if sparse:
        idx = torch.argmax(log_attn, dim=dim)                 # first index on ties
        b = target_pm.shape[0]
        flat = idx + (torch.arange(b, device=idx.device) * target_pm.shape[1]).view(b, 1)
        matched = target_pm.reshape(-1, 3).index_select(0, flat.reshape(-1)).view(b, -1, 3)
        return matched, idx
    a = soft_map(log_attn, dim=dim)
    if dim == 2:
        return torch.matmul(a, target_pm), None
    return torch.matmul(a.transpose(1, 2), target_pm), None


# ---------------------------------------------------------------------------------------------
# Confidence estimator (spec §7)
# ---------------------------------------------------------------------------------------------

class ConfidenceEstimator(nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder1 = Encoder(_CONFID_CHANNELS)
        self.cv4 = Conv(FKAConv(_CONFID_CHANNELS[-1], 1), None, "sigmoid")

    def forward(self, pts_pm: torch.Tensor, matched_pm: torch.Tensor, geom: Geometry) -> torch.Tensor:
        """Returns raw sigmoid confidences (B, N)."""
        x = torch.cat([pts_pm, matched_pm], dim=-1)     # xyz first, matched xyz second
        x = self.encoder1(x, geom)
        return self.cv4(x, geom).squeeze(-1)


# ---------------------------------------------------------------------------------------------
# Pose (spec §8)
# ---------------------------------------------------------------------------------------------

def det3(m: torch.Tensor) -> torch.Tensor:
    """Explicit cofactor determinant of (..., 3, 3) matrices."""
    return (m[..., 0, 0] * (m[..., 1, 1] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 1])
            - m[..., 0, 1] * (m[..., 1, 0] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 0])
            + m[..., 0, 2] * (m[..., 1, 0] * m[..., 2, 1] - m[..., 1, 1] * m[..., 2, 0]))


def filter_weights(w: torch.Tensor, threshold: Optional[float] = None,
                   top_n: Optional[int] = None) -> torch.Tensor:
    """Top-N, strict φ and L1 normalisation (1e-12 floor) of (B, N) weights."""
    if top_n is not None and top_n < w.shape[1]:
        idx = torch.topk(w, int(top_n), dim=1).indices
        mask = torch.zeros_like(w).scatter_(1, idx, 1.0)
        w = w * mask
    if threshold is not None:
        w = w * (w > threshold).to(w.dtype)
    return w / torch.clamp(w.abs().sum(dim=1, keepdim=True), min=1e-12)


def weighted_procrustes(x: torch.Tensor, y: torch.Tensor, w: torch.Tensor):
    """Weighted rigid fit y ≈ R x + t.  x, y: (B, 3, N) channel-first; w: (B, N), already
    normalised to sum 1.  Returns R (B, 3, 3), t (B, 3)."""
    wb = w.unsqueeze(1)                                   # (B, 1, N)
    x_mean = (x * wb).sum(dim=2)                          # (B, 3)
    y_mean = (y * wb).sum(dim=2)
    xc = x - x_mean.unsqueeze(2)
    yc = y - y_mean.unsqueeze(2)
    h = torch.matmul(yc * wb, xc.transpose(1, 2))         # (B, 3, 3): Σ w (y-ȳ)(x-x̄)^T
    u, _, vh = torch.linalg.svd(h)
    v = vh.transpose(1, 2)
    d = det3(u) * det3(v)
    diag = torch.ones_like(x_mean)
    diag[:, 2] = d
    r = torch.matmul(u * diag.unsqueeze(1), vh)           # U diag(1,1,d) V^T
    t = y_mean - torch.matmul(r, x_mean.unsqueeze(2)).squeeze(2)
    return r, t


def estimate_rot_trans(x: torch.Tensor, y: torch.Tensor, w: torch.Tensor,
                       threshold: Optional[float] = None, top_n: Optional[int] = None):
    """Spec §8 end to end; returns (R, t, normalised weights)."""
    wn = filter_weights(w, threshold, top_n)
    r, t = weighted_procrustes(x, y, wn)
    return r, t, wn


# ---------------------------------------------------------------------------------------------
# PoseEstimator
# ---------------------------------------------------------------------------------------------

class PoseEstimator(nn.Module):
    """The released ``PoseEstimator``: matcher, confidence estimator and weighted SVD.

    sparse:    argmax map instead of the soft map.
    threshold: φ (strict ``w > φ``); top_n: keep the top_n largest weights.
    backprop:  whether the confidence net's gradient reaches the matcher through m_Q (default:
               ``not sparse``, as in the released soft / ``_noBackprop`` sparse models).
    """

    def __init__(self, nb_encoders: int = 6, sparse: bool = False, threshold: Optional[float] = None,
                 top_n: Optional[int] = None, backprop: Optional[bool] = None,
                 last_attention: bool = False):
        super().__init__()
        self.nb_encoders = nb_encoders
        self.sparse = sparse
        self.threshold = threshold
        self.top_n = top_n
        self.backprop = (not sparse) if backprop is None else backprop
        self.matcher = PointMatcher(nb_encoders, last_attention=last_attention)
        self.confid = ConfidenceEstimator()

    def head(self, p_pm: torch.Tensor, q_pm: torch.Tensor, geom_p: Geometry, log_attn: torch.Tensor,
             sparse: Optional[bool] = None, threshold: Optional[float] = None,
             top_n: Optional[int] = None) -> Dict[str, torch.Tensor]:
        """P->Q map, confidences and pose from a given Λ (point-major inputs).

        ``sparse``/``threshold``/``top_n`` default to the module's settings."""
        sparse = self.sparse if sparse is None else sparse
        threshold = self.threshold if threshold is None else threshold
        top_n = self.top_n if top_n is None else top_n
        m_q, idx = match_points(log_attn, q_pm, sparse, dim=2)
        conf_in = m_q if self.backprop else m_q.detach()
        w_raw = self.confid(p_pm, conf_in, geom_p)
        with torch.no_grad():
            r, t, w = estimate_rot_trans(p_pm.transpose(1, 2), m_q.transpose(1, 2), w_raw.detach(),
                                         threshold, top_n)
        out = {"R": r, "t": t, "m_Q": m_q.transpose(1, 2), "w_raw": w_raw, "w": w}
        if idx is not None:
            out["argmax"] = idx
        return out

    def forward(self, P: torch.Tensor, Q: torch.Tensor, nbr_P: torch.Tensor, nbr_Q: torch.Tensor,
                both_directions: Optional[bool] = None,
                return_intermediates: bool = False) -> Dict[str, object]:
        """P (B,3,N), Q (B,3,M), nbr_P (B,N,K), nbr_Q (B,M,K) int64.

        Returns a dict with
          R (B,3,3), t (B,3), m_Q (B,3,N), log_attn Λ (B,N,M), w_raw (B,N) raw sigmoid
          confidences, w (B,N) top-N/φ-filtered L1-normalised weights used by the SVD,
          argmax (B,N) (sparse only);
        with both_directions (default: self.training) also
          log_attn_col Λ_col (B,N,M) (column-normalised), m_P (B,3,M), w_Q_raw (B,M)
          and argmax_col (B,M) (sparse only);
        with return_intermediates the per-encoder outputs E_P/E_Q (lists of (B,C,N)/(B,C,M))
        and the exchanged features X_P/X_Q (lists, encoders 0..L-2).
        """
        if both_directions is None:
            both_directions = self.training
        if (FAST_TRAIN and self.training and both_directions and not return_intermediates
                and P.shape == Q.shape and P.shape[0] == 1 and not self.matcher.last_attention):
            return self._forward_stacked(P, Q, nbr_P, nbr_Q)
        p_pm = P.transpose(1, 2).contiguous()
        q_pm = Q.transpose(1, 2).contiguous()
        geom_p = Geometry.build(p_pm, nbr_P)
        geom_q = Geometry.build(q_pm, nbr_Q)
        mo = self.matcher(p_pm, q_pm, geom_p, geom_q, need_col=both_directions,
                          return_intermediates=return_intermediates)
        lam = mo["log_attn"]
        out: Dict[str, object] = self.head(p_pm, q_pm, geom_p, lam)
        out["log_attn"] = lam
        if both_directions:
            lam_col = mo["log_attn_col"]
            m_p, idx_col = match_points(lam_col, p_pm, self.sparse, dim=1)
            conf_in = m_p if self.backprop else m_p.detach()
            out["log_attn_col"] = lam_col
            out["m_P"] = m_p.transpose(1, 2)
            out["w_Q_raw"] = self.confid(q_pm, conf_in, geom_q)
            if idx_col is not None:
                out["argmax_col"] = idx_col
        if return_intermediates:
            for key in ("E_P", "E_Q", "X_P", "X_Q"):
                out[key] = [f.transpose(1, 2) for f in mo[key]]
        return out


def _stacked_forward(self: "PoseEstimator", P, Q, nbr_P, nbr_Q) -> Dict[str, object]:
    """Fast training forward for N == M, B == 1: P and Q run as one batch of two clouds
    through every shared-weight network (matcher encoders, confidence net).  Same function as
    the literal forward in train mode, including the order of the norm_radius updates (P, then
    Q, per layer); only float rounding differs."""
    pq = torch.cat([P, Q], 0).transpose(1, 2).contiguous()          # (2, N, 3)
    geom = Geometry.build(pq, torch.cat([nbr_P, nbr_Q], 0), sequential=True)
    f = pq
    lam = None
    lam_col = None
    encs = self.matcher.encoders
    for l, enc in enumerate(encs):
        e = enc(f, geom)
        e_p, e_q = e[0:1], e[1:2]
        la_row, la_col = cross_attention(e_p, e_q)
        lam = la_row if lam is None else lam + la_row
        lam_col = la_col if lam_col is None else lam_col + la_col
        if l < len(encs) - 1:
            x_p = torch.matmul(torch.exp(la_row), e_q)
            x_q = torch.matmul(torch.exp(la_col).transpose(1, 2), e_p)
            f = torch.cat([e, torch.cat([x_p, x_q], 0)], dim=-1)
    p_pm, q_pm = pq[0:1], pq[1:2]
    m_q, idx = match_points(lam, q_pm, self.sparse, dim=2)
    m_p, idx_col = match_points(lam_col, p_pm, self.sparse, dim=1)
    m = torch.cat([m_q, m_p], 0)
    w = self.confid(pq, m if self.backprop else m.detach(), geom)    # (2, N)
    w_raw, w_q_raw = w[0:1], w[1:2]
    with torch.no_grad():
        r, t, wn = estimate_rot_trans(p_pm.transpose(1, 2), m_q.transpose(1, 2), w_raw.detach(),
                                      self.threshold, self.top_n)
    out: Dict[str, object] = {"R": r, "t": t, "m_Q": m_q.transpose(1, 2), "w_raw": w_raw, "w": wn,
                              "log_attn": lam, "log_attn_col": lam_col, "m_P": m_p.transpose(1, 2),
                              "w_Q_raw": w_q_raw}
    if idx is not None:
        out["argmax"] = idx
        out["argmax_col"] = idx_col
    return out


PoseEstimator._forward_stacked = _stacked_forward


def load_state_dict_keys(path: Optional[str] = None):
    """[(key, shape tuple)] from the committed ``state_dict_keys.txt``."""
    import os
    if path is None:
        path = os.path.join(os.path.dirname(__file__), "state_dict_keys.txt")
    entries = []
    with open(path) as f:
        for line in f:
            line = line.rstrip("\n")
            if not line or line.startswith("#"):
                continue
            key, shape = line.split("\t")
            dims = tuple(int(s) for s in shape.strip("()").split(",") if s.strip())
            entries.append((key, dims))
    return entries
