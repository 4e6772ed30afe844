"""The training losses of the three POP stages.

L_MF  = L_reg + α·L_cls   (winner-take-all Laplace NLL of the refined modes, plus the
                          winner-take-all displacement of the proposals, + the mixture
                          NLL of the mode weights with the modes themselves held fixed)
L_SSL = L_MF + β·L_recon  (reconstruction of hidden-but-recorded history steps only)
L_FD  = L_MF + λ·L_D      (feature distillation from the frozen teacher)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from pop.model.network import Output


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


def mixture_classification(
    loc: torch.Tensor,
    scale: torch.Tensor,
    logits: torch.Tensor,
    target: torch.Tensor,
    step_mask: torch.Tensor,
) -> torch.Tensor:
    """The mixture NLL -log Σ_k π_k p_k(y) of the Laplace modes, with every location and scale
    detached: the gradient reaches the mode weights only, and drives them to the posterior
    of each mode given the truth (QCNet's classification loss).

    A proper scoring rule for the weights, so unlike softmax(-ADE) it has no temperature of
    its own that would set how sure the modes should be. Shapes as ``laplace_wta``.
    """
    agents = step_mask.any(-1)
    if not agents.any():
        return logits.sum() * 0.0
    loc, scale = loc[agents].detach(), scale[agents].detach()
    target, m = target[agents], step_mask[agents].float()
    nll = torch.log(2 * scale) + (target.unsqueeze(1) - loc).abs() / scale  # (N, K, T, 2)
    log_lik = -(nll.sum(-1) * m.unsqueeze(1)).sum(-1)  # (N, K)
    log_pi = F.log_softmax(logits[agents], dim=1)
    # the cross-entropy against the detached posterior has the mixture NLL's gradient
    # (π − posterior) and a readable value (nats), without the truth's own likelihood
    posterior = F.softmax(log_pi.detach() + log_lik, dim=1)
    return -(posterior * log_pi).sum(1).mean()


def proposal_loss(proposal: torch.Tensor, target: torch.Tensor, step_mask: torch.Tensor):
    """Winner-take-all mean displacement of the first-pass proposals (they have no spread)."""
    agents = step_mask.any(-1)
    if not agents.any():
        return proposal.sum() * 0.0
    m = step_mask[agents].float()
    dist = torch.linalg.vector_norm(proposal[agents] - target[agents].unsqueeze(1), dim=-1)
    ade = (dist * m.unsqueeze(1)).sum(-1) / m.sum(-1, keepdim=True)  # (N, K)
    return ade.min(dim=1).values.mean()


def motion_forecasting_loss(
    out: Output,
    future: torch.Tensor,
    future_valid: torch.Tensor,
    agent_mask: torch.Tensor,
    weights: LossWeights,
) -> dict[str, torch.Tensor]:
    """L_MF over every real agent that is present now and has future steps. A network with
    a refinement stage is scored by the mixture NLL of its refined modes' weights; one
    without (the first checkpoints) by the soft-target cross-entropy it was trained with."""
    reg, cls = _padded_wta(out.loc, out.scale, out.logits, future, future_valid, agent_mask)
    losses = {"reg": reg}
    if out.proposal_loc is not None:
        m = (future_valid & agent_mask.unsqueeze(-1)).flatten(0, 1)
        flat = future.flatten(0, 1)
        losses["proposal"] = proposal_loss(out.proposal_loc.flatten(0, 1), flat, m)
        cls = mixture_classification(
            out.loc.flatten(0, 1), out.scale.flatten(0, 1), out.logits.flatten(0, 1), flat, m
        )
        reg = reg + losses["proposal"]
    losses["cls"] = cls
    losses["mf"] = reg + weights.alpha * cls
    return losses


def reconstruction_loss(
    out: Output, recon_target: torch.Tensor, recon_mask: torch.Tensor, agent_mask: torch.Tensor
) -> torch.Tensor:
    """L_recon: only on steps the mask hid that are valid in the data, against their true
    positions (never the masked input, never a visible step)."""
    if out.recon_loc is None or out.recon_scale is None or out.recon_logits is None:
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
