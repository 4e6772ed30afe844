"""The training losses of the three POP stages.

L_MF  = L_reg + α·L_cls   (winner-take-all Laplace NLL + soft-target mode classification)
L_SSL = L_MF + β·L_recon  (reconstruction of hidden-but-recorded history steps only)
L_FD  = L_MF + λ·L_D      (feature distillation from the frozen teacher)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from model.network import Output


@dataclass(frozen=True)
class LossWeights:
    alpha: float = 1.0  # mode classification
    beta: float = 0.5  # reconstruction (stage 2)
    lam: float = 0.5  # distillation (stage 3)


def laplace_wta(
    loc: torch.Tensor,
    scale: torch.Tensor,
    logits: torch.Tensor,
    target: torch.Tensor,
    step_mask: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Winner-take-all Laplace NLL and soft-target cross-entropy over the modes.

    loc, scale (N, K, T, 2); logits (N, K); target (N, T, 2); step_mask (N, T) bool. Agents
    without a supervised step are ignored. The best mode has the lowest mean displacement
    over supervised steps; the classification target is softmax(-ADE_k), detached.
    Returns (reg, cls), each a mean (0 when nothing is supervised).
    """
    steps = step_mask.sum(-1)  # (N,)
    agents = steps > 0
    if not agents.any():
        zero = loc.sum() * 0.0
        return zero, zero
    loc, scale, logits = loc[agents], scale[agents], logits[agents]
    target, m, steps = target[agents], step_mask[agents].float(), steps[agents].float()
    dist = torch.linalg.vector_norm(loc - target.unsqueeze(1), dim=-1)  # (N, K, T)
    ade = (dist * m.unsqueeze(1)).sum(-1) / steps.unsqueeze(1)  # (N, K)
    best = ade.argmin(dim=1)
    idx = torch.arange(len(best), device=best.device)
    b_loc, b_scale = loc[idx, best], scale[idx, best]  # (N, T, 2)
    # scales are > 1e-3 by construction (ELU + 1 + 1e-3), so the log is always finite
    nll = torch.log(2 * b_scale) + (target - b_loc).abs() / b_scale
    reg = (nll * m.unsqueeze(-1)).sum() / (m.sum() * 2)
    soft = F.softmax(-ade.detach(), dim=1)
    cls = -(soft * F.log_softmax(logits, dim=1)).sum(1).mean()
    return reg, cls


def motion_forecasting_loss(
    out: Output,
    future: torch.Tensor,
    future_valid: torch.Tensor,
    agent_mask: torch.Tensor,
    weights: LossWeights,
) -> dict[str, torch.Tensor]:
    """L_MF over every real agent that is present now and has future steps."""
    reg, cls = _padded_wta(out.loc, out.scale, out.logits, future, future_valid, agent_mask)
    return {"reg": reg, "cls": cls, "mf": reg + weights.alpha * cls}


def reconstruction_loss(
    out: Output, recon_target: torch.Tensor, recon_mask: torch.Tensor, agent_mask: torch.Tensor
) -> torch.Tensor:
    """L_recon: only on steps the mask hid that are valid in the data, against their true
    positions (never the masked input, never a visible step)."""
    if out.recon_loc is None:
        raise ValueError("the network was run without reconstruct=True")
    reg, cls = _padded_wta(
        out.recon_loc, out.recon_scale, out.recon_logits, recon_target, recon_mask, agent_mask
    )
    return reg + cls


def _padded_wta(
    loc: torch.Tensor,
    scale: torch.Tensor,
    logits: torch.Tensor,
    target: torch.Tensor,
    step_mask: torch.Tensor,
    agent_mask: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``laplace_wta`` over a padded (B, A, ...) batch: padding agents supervise nothing."""
    m = step_mask & agent_mask.unsqueeze(-1)
    return laplace_wta(
        loc.flatten(0, 1), scale.flatten(0, 1), logits.flatten(0, 1),
        target.flatten(0, 1), m.flatten(0, 1),
    )  # fmt: skip


def distillation_loss(student: Output, teacher: Output, agent_mask: torch.Tensor) -> torch.Tensor:
    """L_D: MSE of h_a, h_m and h_f between student and teacher, averaged per feature
    dimension over real (non-padding) agents."""
    m = agent_mask.float()
    count = m.sum().clamp(min=1.0)
    total = student.h_a.new_zeros(())
    for name in ("h_a", "h_m", "h_f"):
        s, t = getattr(student, name), getattr(teacher, name).detach()
        sq = (s - t).pow(2)
        per_agent = sq.flatten(2).mean(-1) if sq.dim() > 3 else sq.mean(-1)  # (B, A)
        total = total + (per_agent * m).sum() / count
    return total
