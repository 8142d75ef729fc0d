"""A float32 error model for comparing a torch run with vectors committed from another machine.

torch's float32 sums (BLAS, its vectorised reductions) are ordered differently on an AVX-512 CPU
than on an AVX2 one, and from one torch version to the next, so a regenerated tensor is not
bit-identical to the committed one.  Each sum of K terms rounds with a relative error that grows
like eps32 * sqrt(K) (a random walk of K roundings of at most eps/2 each), measured against the
magnitude of the terms, i.e. against the tensor's scale, not against each element (a small element
that is the difference of large terms carries the absolute error of the large ones).  So every
float tensor ``t`` is compared as

    err(t) = max |new - ref| / scale(t)   <=   C * eps * sqrt(K_t)  (+ propagated input error)

with scale(t) = max |ref| (for a translation, the clouds' max |coordinate|: t = ȳ - R x̄ is the
difference of terms that large), ``C = 2`` (two machines, each an independent random walk, and
room for the depth of the network), ``eps`` the machine epsilon of the arithmetic (float32:
1.19e-7) and ``K_t`` the length of the longest reduction that produces ``t`` (see
:func:`parity_rule`): the encoder features 2 sqrt(16 C_l) = 45-91 eps (5.4e-6 .. 1.1e-5 of the
scale), the exchanges, Λ and the head 2 sqrt(N or M) = 53-64 eps (6e-6 .. 7.6e-6).  Measured
between an AVX-512 and an AVX2 CPU (torch 2.15 and 2.16): at most 0.36 of these bounds.
``tests/parity.rs`` holds the Rust engine to 1e-4 (relative where above 1) against the same
vectors; this model is about ten times tighter.

Tensors computed from an exponent carry the error of the exponent: a soft map's weights are
exp(Λ), so an absolute error d of Λ is a relative error d of the weights (and, on the rows whose
Σ exp(Λ) is below the 1e-12 clamp, of the matched point itself).  Those tensors (the soft head:
soft_matched and everything computed from it) are allowed ``2 * d`` more, with ``d`` the largest
|ΔΛ| measured on the rows stored in the file; on top of that, the soft head is checked *stage by
stage* from the committed inputs (:func:`staged_head_errors`), where only its own rounding is
allowed, so the tight check does not depend on the amplification.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Dict, Iterable, List, Optional

import numpy as np

EPS32 = float(np.finfo(np.float32).eps)
EPS64 = float(np.finfo(np.float64).eps)
C = 2.0
ENCODER_WIDTHS = (32, 32, 64, 64, 128, 128)
CONFIDENCE_LAST_WIDTH = 64      # the confidence net's last FKAConv reads 64 channels x 16 kernel points
KERNEL_POINTS = 16


@dataclass
class Rule:
    k: int                 # reduction length
    eps: float = EPS32     # the arithmetic's epsilon
    exponent: bool = False  # carries the error of Λ through exp (the soft head)
    why: str = ""
    cloud_scale: bool = False  # measured against the clouds' coordinates (t = ȳ - R x̄ cancels)


def parity_rule(key: str, n: int, m: int) -> Rule:
    """The reduction behind each float tensor of a parity file (pcam_train.parity.TENSOR_DOC)."""
    if key in ("P", "Q", "R_gt", "t_gt"):
        return Rule(3, why="inputs: numpy float64 -> float32, 3-term sums")
    mo = re.fullmatch(r"enc(\d)_[PQ]", key)
    if mo:
        c = ENCODER_WIDTHS[int(mo.group(1))]
        return Rule(KERNEL_POINTS * c, why=f"FKAConv kernel product: {KERNEL_POINTS} x {c} channels")
    if re.fullmatch(r"xchg\d_[PQ]", key):
        return Rule(max(n, m), why="exchange: exp(attention) @ features over the other cloud")
    if key == "log_attention":
        return Rule(m, why="log-softmax over the M targets (cosines of <= 128 channels)")
    soft = key.startswith("soft")
    if key.endswith(("_R64", "_t64")):
        # float64 Procrustes of float32 inputs: the inputs' float32 error dominates
        return Rule(n, exponent=soft, cloud_scale=key.endswith("_t64"),
                    why="weighted sums over the N pairs")
    if key == "soft_matched":
        return Rule(m, exponent=True, why="soft map: exp(Λ) @ Q over the M targets")
    if key in ("sparse_matched",):
        return Rule(1, why="rows of Q picked by the argmax: exact")
    if key.endswith("_weights_raw"):
        return Rule(KERNEL_POINTS * CONFIDENCE_LAST_WIDTH, exponent=soft,
                    why="confidence FKAConv kernel product, then a sigmoid")
    if key.endswith("_weights") or key.endswith(("_R", "_t")) or key == "soft_phi":
        return Rule(max(n, KERNEL_POINTS * CONFIDENCE_LAST_WIDTH), exponent=soft,
                    cloud_scale=key.endswith("_t"), why="normalisation / Procrustes sums over the N pairs, of the raw weights")
    raise KeyError(f"no error model for parity tensor {key!r}")


def scaled_error(new: np.ndarray, ref: np.ndarray, scale: Optional[float] = None) -> float:
    """max |new - ref| / scale in float64, scale = max |ref| unless given (0 for two empty or
    all-zero tensors)."""
    new = np.asarray(new, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    assert new.shape == ref.shape, (new.shape, ref.shape)
    if ref.size == 0:
        return 0.0
    diff = float(np.abs(new - ref).max())
    if scale is None:
        scale = float(np.abs(ref).max())
    if scale == 0.0:
        return diff if diff == 0.0 else math.inf
    return diff / scale


def tolerance(rule: Rule, exponent_error: float = 0.0) -> float:
    tol = C * rule.eps * math.sqrt(rule.k)
    if rule.exponent:
        tol += 2.0 * exponent_error
    return tol


@dataclass
class Check:
    name: str
    err: float
    tol: float
    why: str = ""

    @property
    def ok(self) -> bool:
        return self.err <= self.tol

    def __str__(self) -> str:
        return (f"{self.name}: error {self.err:.3e} of the scale ({self.err / EPS32:.1f} eps32), "
                f"tolerance {self.tol:.3e} ({self.tol / EPS32:.1f} eps32) [{self.why}]")


def cloud_scale(t: Dict[str, np.ndarray]) -> float:
    """The coordinates' magnitude: a translation t = ȳ - R x̄ is the difference of terms this large."""
    return float(max(np.abs(t["P"]).max(), np.abs(t["Q"]).max()))


def compare_parity(new: Dict[str, np.ndarray], ref: Dict[str, np.ndarray], n: int, m: int,
                   keys: Optional[Iterable[str]] = None) -> List[Check]:
    """One Check per float tensor of a parity file (integers must be equal: compared elsewhere)."""
    exponent_error = 0.0
    if "log_attention" in new and "log_attention" in ref:
        exponent_error = float(np.abs(new["log_attention"].astype(np.float64)
                                      - ref["log_attention"].astype(np.float64)).max())
    checks = []
    for key in keys if keys is not None else sorted(ref):
        if not np.issubdtype(ref[key].dtype, np.floating):
            continue
        rule = parity_rule(key, n, m)
        scale = cloud_scale(ref) if rule.cloud_scale else None
        checks.append(Check(key, scaled_error(new[key], ref[key], scale),
                            tolerance(rule, exponent_error), rule.why))
    return checks


def assert_checks(checks: List[Check], label: str = "") -> None:
    bad = [c for c in checks if not c.ok]
    assert not bad, (f"{label}: {len(bad)} tensor(s) beyond the float32 error model:\n  "
                     + "\n  ".join(str(c) for c in bad))


def staged_head_errors(model, t: Dict[str, np.ndarray]) -> List[Check]:
    """The head, each stage from the committed inputs, so only that stage's rounding counts:

    * the soft map of the committed Λ rows over the committed Q = soft_matched at those rows;
    * the confidence net on the committed P, nbr_P and matched points = *_weights_raw;
    * φ (70th percentile), the filter and the L1 normalisation of the committed raw weights = the
      normalised weights; the float32 Procrustes of the committed matches and raw weights =
      *_R, *_t; the float64 one (pcam_train.parity.procrustes_f64) = *_R64, *_t64.
    """
    import torch
    from pcam_train import parity
    from pcam_train.model import Geometry, estimate_rot_trans, match_points

    n, m = len(t["P"]), len(t["Q"])
    p_pm = torch.from_numpy(t["P"])[None]
    q_pm = torch.from_numpy(t["Q"])[None]
    geom = Geometry.build(p_pm, torch.from_numpy(t["nbr_P"])[None])
    rows = t["rows_P"]
    out: List[Check] = []

    def check(name, new, ref_key, rule, ref=None):
        ref = t[ref_key] if ref is None else ref
        scale = cloud_scale(t) if ref_key.endswith(("_t", "_t64")) else None
        out.append(Check(name, scaled_error(new, ref, scale), tolerance(rule), rule.why))

    with torch.no_grad():
        lam_rows = torch.from_numpy(t["log_attention"])[None]
        sm, _ = match_points(lam_rows, q_pm, sparse=False, dim=2)
        check("stage soft map -> soft_matched[rows_P]", sm[0].numpy(), "soft_matched",
              Rule(m, why="soft map over the M targets"), ref=t["soft_matched"][rows])
        phi = parity.phi_of(t["soft_weights_raw"])
        for prefix, threshold in (("soft", None), ("sparse", None), ("soft_phi", float(phi))):
            matched_key = "sparse_matched" if prefix == "sparse" else "soft_matched"
            raw_key = "sparse_weights_raw" if prefix == "sparse" else "soft_weights_raw"
            matched = torch.from_numpy(t[matched_key])[None]
            if prefix != "soft_phi":
                w_raw = model.confid(p_pm, matched, geom)
                check(f"stage confidence -> {raw_key}", w_raw[0].numpy(), raw_key,
                      Rule(KERNEL_POINTS * CONFIDENCE_LAST_WIDTH, why="confidence kernel product"))
            raw = torch.from_numpy(t[raw_key])[None]
            r, tr, w = estimate_rot_trans(p_pm.transpose(1, 2), matched.transpose(1, 2), raw,
                                          threshold)
            pose_rule = Rule(n, why="sums over the N pairs, 3x3 SVD")
            check(f"stage normalisation -> {prefix}_weights", w[0].numpy(), f"{prefix}_weights",
                  pose_rule)
            check(f"stage Procrustes -> {prefix}_R", r[0].numpy(), f"{prefix}_R", pose_rule)
            check(f"stage Procrustes -> {prefix}_t", tr[0].numpy(), f"{prefix}_t", pose_rule)
            r64, t64 = parity.procrustes_f64(t["P"], t[matched_key], t[f"{prefix}_weights"])
            rule64 = Rule(n, eps=EPS64, why="float64 Procrustes of the same inputs")
            check(f"stage Procrustes f64 -> {prefix}_R64", r64, f"{prefix}_R64", rule64)
            check(f"stage Procrustes f64 -> {prefix}_t64", t64, f"{prefix}_t64", rule64)
        check("stage φ -> soft_phi", np.array([phi]), "soft_phi", Rule(1, why="a percentile"))
    return out


SPARSE_HEAD = ("sparse_matched", "sparse_weights_raw", "sparse_weights", "sparse_R", "sparse_t",
               "sparse_R64", "sparse_t64")


def argmax_flips(new: np.ndarray, ref: np.ndarray, log_attention_of, lam_tol_abs: float) -> np.ndarray:
    """Rows whose sparse argmax differs; each must be a near-tie of Λ (its two best entries closer
    than ``2 * lam_tol_abs``, the rounding of both machines), and at most 0.1 % of the rows (as in
    tests/parity.rs).  ``log_attention_of(rows)`` returns those rows of Λ (only called on a flip)."""
    flips = np.flatnonzero(new != ref)
    if len(flips) == 0:
        return flips
    assert len(flips) <= max(1, len(ref) // 1000), f"sparse argmax differs on {len(flips)} rows"
    lam = np.asarray(log_attention_of(flips), dtype=np.float64)
    top = np.sort(lam, axis=1)[:, -2:]
    gaps = top[:, 1] - top[:, 0]
    assert (gaps <= 2 * lam_tol_abs).all(), (
        f"sparse argmax flipped on rows {flips.tolist()} with top-2 gaps {gaps.tolist()} above "
        f"the rounding of Λ ({2 * lam_tol_abs:.2e})")
    return flips
