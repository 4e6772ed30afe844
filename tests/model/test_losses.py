"""The motion weights and the point head's loss: agents that never move weigh little, and
the one trajectory is scored by its displacement."""

from __future__ import annotations

import pytest
import torch

from pop.model.losses import LossWeights, laplace_wta, motion_weights, point_loss


def _line(speed: float, steps: int = 60) -> torch.Tensor:
    t = torch.arange(1, steps + 1, dtype=torch.float32) * 0.1
    return torch.stack([speed * t, torch.zeros_like(t)], dim=-1)


def test_an_agent_that_never_moves_weighs_the_stationary_weight() -> None:
    future = torch.stack([_line(5.0), _line(0.01), _line(0.5)])[None]  # (1, 3, 60, 2)
    valid = torch.ones(1, 3, 60, dtype=torch.bool)
    mask = torch.tensor([[True, True, False]])
    w = motion_weights(future, valid, mask, LossWeights(stationary=0.1, moving_m=1.0))
    torch.testing.assert_close(w, torch.tensor([[1.0, 0.1, 0.0]]))
    # only valid steps count: seen 0.1 s into its future only, the mover got 0.5 m away
    valid[0, 0, 1:] = False
    w = motion_weights(future, valid, mask, LossWeights(stationary=0.1, moving_m=1.0))
    assert float(w[0, 0]) == pytest.approx(0.1)


def test_a_zero_weight_leaves_an_agent_out_of_the_mode_loss() -> None:
    torch.manual_seed(0)
    loc = torch.randn(2, 3, 60, 2)
    scale = torch.rand(2, 3, 60, 2) + 0.5
    logits = torch.randn(2, 3)
    target = torch.randn(2, 60, 2)
    m = torch.ones(2, 60, dtype=torch.bool)
    both = laplace_wta(loc, scale, logits, target, m, torch.tensor([1.0, 0.0]))
    first = laplace_wta(loc[:1], scale[:1], logits[:1], target[:1], m[:1])
    torch.testing.assert_close(both[0], first[0])
    torch.testing.assert_close(both[1], first[1])


def test_the_point_loss_is_the_mean_plus_the_final_displacement() -> None:
    truth = _line(10.0)[None]
    m = torch.ones(1, 60, dtype=torch.bool)
    assert float(point_loss(truth, truth, m)) == 0.0
    shifted = truth + torch.tensor([0.0, 2.0])
    torch.testing.assert_close(point_loss(shifted, truth, m), torch.tensor(4.0))
    # the final displacement is taken at the last supervised step
    m[0, 30:] = False
    late = truth.clone()
    late[0, 29] += torch.tensor([3.0, 0.0])
    torch.testing.assert_close(point_loss(late, truth, m), torch.tensor(3.0 / 30 + 3.0))
