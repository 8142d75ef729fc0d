"""PCAM training losses (spec §10), batch size 1.

* ``L_ca`` attention cross-entropy: −(1/N) Σ_{(i,j)∈T} Λ[i,j] − (1/M) Σ_{(i,j)∈T} Λ_col[i,j],
  with T the mutual-nearest-neighbour matches (no distance threshold).
* ``L_cc`` confidence BCE: y_i = [‖m_Q(p_i) − p̃_i‖ < κ] (strict), BCE(w_P, y) mean over N, plus
  the same for w_Q with m_P and the inverse transform; logs are clamped at −100 like torch.
* ``L_gc`` confidence-weighted geometric error: mean_i w_P,i ‖m_Q(p_i) − p̃_i‖ + mean_j w_Q,j ‖m_P(q_j) − q̃_j‖.
* ``L_ga`` (optional): mean over matched i of ‖m_Q(p_i) − p̃_i‖ plus the symmetric Q term.

Total: L_ca + L_ga + L_cc + L_gc.  κ = 2·max_scale·voxel (0.12 m 3DMatch, 0.6 m KITTI, 0.06 ModelNet).
"""

from __future__ import annotations

from typing import Dict

import torch
import torch.nn.functional as F

KAPPA = {"3dmatch": 0.12, "kitti": 0.6, "modelnet": 0.06}


def attention_loss(log_attn: torch.Tensor, log_attn_col: torch.Tensor, gt_i: torch.Tensor,
                   gt_j: torch.Tensor) -> torch.Tensor:
    """L_ca for one sample. log_attn, log_attn_col: (N, M); gt_i/gt_j: (K,) int64."""
    n, m = log_attn.shape
    row = log_attn[gt_i, gt_j].sum() / n
    col = log_attn_col[gt_i, gt_j].sum() / m
    return -(row + col)


def bce(w: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """torch's BCELoss (mean) with logs clamped at −100."""
    return F.binary_cross_entropy(w, y)


def pcam_losses(out: Dict[str, torch.Tensor], P: torch.Tensor, Q: torch.Tensor, R: torch.Tensor,
                t: torch.Tensor, gt_i: torch.Tensor, gt_j: torch.Tensor, kappa: float,
                use_ca: bool = True, use_cc: bool = True, use_gc: bool = True,
                use_ga: bool = False) -> Dict[str, torch.Tensor]:
    """Losses of one sample (batch index 0 of ``out``).

    P (N,3), Q (M,3) point-major float32; R (3,3), t (3,) with Q ≈ R P + t; ``out`` is the
    PoseEstimator training output (both directions)."""
    R = R.to(P.dtype)
    t = t.to(P.dtype)
    p_t = P @ R.t() + t                      # p̃_i
    q_t = (Q - t) @ R                        # q̃_j = Rᵀ (q_j − t)
    m_q = out["m_Q"][0].t()                  # (N, 3)
    m_p = out["m_P"][0].t()                  # (M, 3)
    err_p = torch.linalg.vector_norm(m_q - p_t, dim=1)    # (N,)
    err_q = torch.linalg.vector_norm(m_p - q_t, dim=1)    # (M,)
    w_p = out["w_raw"][0]
    w_q = out["w_Q_raw"][0]
    zero = P.new_zeros(())
    res: Dict[str, torch.Tensor] = {}
    res["ca"] = attention_loss(out["log_attn"][0], out["log_attn_col"][0], gt_i, gt_j) if use_ca else zero
    if use_cc:
        y_p = (err_p.detach() < kappa).to(w_p.dtype)
        y_q = (err_q.detach() < kappa).to(w_q.dtype)
        res["cc"] = bce(w_p, y_p) + bce(w_q, y_q)
    else:
        res["cc"] = zero
    res["gc"] = (w_p * err_p).mean() + (w_q * err_q).mean() if use_gc else zero
    if use_ga and gt_i.numel() > 0:
        res["ga"] = err_p[gt_i].mean() + err_q[gt_j].mean()
    else:
        res["ga"] = zero
    res["total"] = res["ca"] + res["ga"] + res["cc"] + res["gc"]
    with torch.no_grad():
        res["inlier_frac"] = (err_p < kappa).float().mean()
    return res
