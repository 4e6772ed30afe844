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
    point: float = 1.0  # the point head's displacement loss
    # the weight of an agent that does not move in its future (parked, queued) against 1 for
    # one that does: such agents are a third of the simulated ones and easy, and would
    # otherwise teach the network that standing still is the likely future
    stationary: float = 0.1
    moving_m: float = 1.0  # an agent moves when it gets this far from its position now


def motion_weights(
    future: torch.Tensor, future_valid: torch.Tensor, agent_mask: torch.Tensor, weights: LossWeights
) -> torch.Tensor:
    """(B, A) per-agent loss weights: 1 for an agent whose future (agent frame, relative to
    its position now) gets ``moving_m`` away at some valid step, ``stationary`` otherwise, 0
    for padding."""
    reach = torch.linalg.vector_norm(future, dim=-1).masked_fill(~future_valid, 0.0)
    moving = reach.amax(-1) >= weights.moving_m
    w = torch.where(moving, 1.0, weights.stationary)
    return w * agent_mask.float()


def laplace_wta(
    loc: torch.Tensor,
    scale: torch.Tensor,
    logits: torch.Tensor,
    target: torch.Tensor,
    step_mask: torch.Tensor,
    agent_weight: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Winner-take-all Laplace NLL and soft-target cross-entropy over the modes.

    loc, scale (N, K, T, 2); logits (N, K); target (N, T, 2); step_mask (N, T) bool. Agents
    without a supervised step are ignored. The best mode has the lowest mean displacement
    over supervised steps; the classification target is softmax(-ADE_k), detached.
    ``agent_weight`` (N,) weighs each agent's terms (default 1).
    Returns (reg, cls), each a weighted mean (0 when nothing is supervised).
    """
    steps = step_mask.sum(-1)  # (N,)
    agents = steps > 0
    if agent_weight is not None:
        agents = agents & (agent_weight > 0)
    if not agents.any():
        zero = loc.sum() * 0.0
        return zero, zero
    loc, scale, logits = loc[agents], scale[agents], logits[agents]
    target, m, steps = target[agents], step_mask[agents].float(), steps[agents].float()
    w = agent_weight[agents] if agent_weight is not None else torch.ones_like(steps)
    dist = torch.linalg.vector_norm(loc - target.unsqueeze(1), dim=-1)  # (N, K, T)
    ade = (dist * m.unsqueeze(1)).sum(-1) / steps.unsqueeze(1)  # (N, K)
    best = ade.argmin(dim=1)
    idx = torch.arange(len(best), device=best.device)
    b_loc, b_scale = loc[idx, best], scale[idx, best]  # (N, T, 2)
    # scales are > 1e-3 by construction (ELU + 1 + 1e-3), so the log is always finite
    nll = torch.log(2 * b_scale) + (target - b_loc).abs() / b_scale
    wm = m * w.unsqueeze(-1)
    reg = (nll * wm.unsqueeze(-1)).sum() / (wm.sum() * 2)
    soft = F.softmax(-ade.detach(), dim=1)
    cls = _weighted_mean(-(soft * F.log_softmax(logits, dim=1)).sum(1), w)
    return reg, cls


def _weighted_mean(values: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    if weight is None:
        return values.mean()
    return (values * weight).sum() / weight.sum().clamp(min=1e-9)


def mixture_classification(
    loc: torch.Tensor,
    scale: torch.Tensor,
    logits: torch.Tensor,
    target: torch.Tensor,
    step_mask: torch.Tensor,
    agent_weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """The mixture NLL -log Σ_k π_k p_k(y) of the Laplace modes, with every location and scale
    detached: the gradient reaches the mode weights only, and drives them to the posterior
    of each mode given the truth (QCNet's classification loss).

    A proper scoring rule for the weights, so unlike softmax(-ADE) it has no temperature of
    its own that would set how sure the modes should be. Shapes as ``laplace_wta``.
    """
    agents = step_mask.any(-1)
    if agent_weight is not None:
        agents = agents & (agent_weight > 0)
    if not agents.any():
        return logits.sum() * 0.0
    w = agent_weight[agents] if agent_weight is not None else None
    loc, scale = loc[agents].detach(), scale[agents].detach()
    target, m = target[agents], step_mask[agents].float()
    nll = torch.log(2 * scale) + (target.unsqueeze(1) - loc).abs() / scale  # (N, K, T, 2)
    log_lik = -(nll.sum(-1) * m.unsqueeze(1)).sum(-1)  # (N, K)
    log_pi = F.log_softmax(logits[agents], dim=1)
    # the cross-entropy against the detached posterior has the mixture NLL's gradient
    # (π − posterior) and a readable value (nats), without the truth's own likelihood
    posterior = F.softmax(log_pi.detach() + log_lik, dim=1)
    return _weighted_mean(-(posterior * log_pi).sum(1), w)


def proposal_loss(
    proposal: torch.Tensor,
    target: torch.Tensor,
    step_mask: torch.Tensor,
    agent_weight: torch.Tensor | None = None,
):
    """Winner-take-all mean displacement of the first-pass proposals (they have no spread)."""
    agents = step_mask.any(-1)
    if agent_weight is not None:
        agents = agents & (agent_weight > 0)
    if not agents.any():
        return proposal.sum() * 0.0
    w = agent_weight[agents] if agent_weight is not None else None
    m = step_mask[agents].float()
    dist = torch.linalg.vector_norm(proposal[agents] - target[agents].unsqueeze(1), dim=-1)
    ade = (dist * m.unsqueeze(1)).sum(-1) / m.sum(-1, keepdim=True)  # (N, K)
    return _weighted_mean(ade.min(dim=1).values, w)


def point_loss(
    point: torch.Tensor,
    target: torch.Tensor,
    step_mask: torch.Tensor,
    agent_weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """The point head's loss: mean displacement over the supervised steps plus the
    displacement at the last supervised step (minADE1 + minFDE1 of the one answer; the
    Euclidean distance, not its square, so the head learns the spatial median, which a
    rare far-off future does not drag). point, target (N, T, 2); step_mask (N, T)."""
    agents = step_mask.any(-1)
    if agent_weight is not None:
        agents = agents & (agent_weight > 0)
    if not agents.any():
        return point.sum() * 0.0
    w = agent_weight[agents] if agent_weight is not None else None
    m = step_mask[agents].float()
    dist = torch.linalg.vector_norm(point[agents] - target[agents], dim=-1)  # (N, T)
    ade = (dist * m).sum(-1) / m.sum(-1)
    last = m.shape[1] - 1 - torch.argmax(m.flip(-1), dim=-1)
    fde = dist.gather(1, last.unsqueeze(1)).squeeze(1)
    return _weighted_mean(ade + fde, w)


def motion_forecasting_loss(
    out: Output,
    future: torch.Tensor,
    future_valid: torch.Tensor,
    agent_mask: torch.Tensor,
    weights: LossWeights,
) -> dict[str, torch.Tensor]:
    """L_MF over every real agent that is present now and has future steps, each weighted
    by :func:`motion_weights`. A network with a refinement stage is scored by the mixture
    NLL of its refined modes' weights; one without (the first checkpoints) by the
    soft-target cross-entropy it was trained with. With a point head its displacement loss
    is part of L_MF."""
    w = motion_weights(future, future_valid, agent_mask, weights).flatten()
    m = (future_valid & agent_mask.unsqueeze(-1)).flatten(0, 1)
    flat = future.flatten(0, 1)
    reg, cls = laplace_wta(
        out.loc.flatten(0, 1), out.scale.flatten(0, 1), out.logits.flatten(0, 1), flat, m, w
    )
    losses = {"reg": reg}
    if out.proposal_loc is not None:
        losses["proposal"] = proposal_loss(out.proposal_loc.flatten(0, 1), flat, m, w)
        cls = mixture_classification(
            out.loc.flatten(0, 1), out.scale.flatten(0, 1), out.logits.flatten(0, 1), flat, m, w
        )
        reg = reg + losses["proposal"]
    losses["cls"] = cls
    mf = reg + weights.alpha * cls
    if out.point is not None:
        losses["point"] = point_loss(out.point.flatten(0, 1), flat, m, w)
        mf = mf + weights.point * losses["point"]
    losses["mf"] = mf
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
