"""AV2 metrics against hand-computed examples."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model.metrics import (
    MetricAccumulator,
    agent_metrics,
    displacement_errors,
    metric_names,
    top_k_modes,
)

T = 60


def _line() -> np.ndarray:
    """Ground truth: 1 m per step along +x."""
    return np.stack([np.arange(1.0, T + 1), np.zeros(T)], axis=-1)


def _offset(gt: np.ndarray, dy: float | np.ndarray) -> np.ndarray:
    out = gt.copy()
    out[:, 1] += dy
    return out


def _all_valid() -> np.ndarray:
    return np.ones(T, bool)


def test_constant_offsets_give_exact_ade_fde() -> None:
    gt = _line()
    modes = np.stack([_offset(gt, 1.0), _offset(gt, 3.0)])
    ade, fde = displacement_errors(modes, gt, _all_valid())
    assert ade.tolist() == [1.0, 3.0]
    assert fde.tolist() == [1.0, 3.0]


def test_most_probable_mode_is_not_the_best() -> None:
    gt = _line()
    modes = np.stack([_offset(gt, 1.0), _offset(gt, 3.0)])
    probs = np.array([0.25, 0.75])
    top1 = agent_metrics(modes, probs, gt, _all_valid(), k=1)
    assert float(top1["minADE"]) == 3.0
    assert float(top1["minFDE"]) == 3.0
    assert float(top1["MR"]) == 1.0
    assert float(top1["brier-minFDE"]) == 3.0  # renormalised top-1 probability is 1
    top6 = agent_metrics(modes, probs, gt, _all_valid(), k=6)
    assert float(top6["minADE"]) == 1.0
    assert float(top6["minFDE"]) == 1.0
    assert float(top6["MR"]) == 0.0
    assert float(top6["brier-minFDE"]) == pytest.approx(1.0 + 0.5625)  # (1 - 0.25)^2
    assert int(top6["best_mode"]) == 0


def test_ade_is_that_of_the_best_fde_mode() -> None:
    gt = _line()
    late_jump = np.zeros(T)
    late_jump[-1] = 3.0  # tiny ADE (0.05), large FDE (3)
    modes = np.stack([_offset(gt, late_jump), _offset(gt, 1.0)])
    out = agent_metrics(modes, np.array([0.5, 0.5]), gt, _all_valid(), k=6)
    assert float(out["minFDE"]) == 1.0
    assert float(out["minADE"]) == 1.0  # not the 0.05 of the other mode


def test_miss_threshold_is_strict() -> None:
    gt = _line()
    on = agent_metrics(_offset(gt, 2.0)[None], np.ones(1), gt, _all_valid(), k=6)
    off = agent_metrics(_offset(gt, 2.01)[None], np.ones(1), gt, _all_valid(), k=6)
    assert float(on["minFDE"]) == 2.0
    assert float(on["MR"]) == 0.0
    assert float(off["MR"]) == 1.0


def test_partial_validity_uses_last_valid_step() -> None:
    gt = _line()
    dy = np.where(np.arange(T) < 40, 1.0, 5.0)
    dy[10:20] = 9.0  # inside a gap of the ground truth: must not count
    valid = np.zeros(T, bool)
    valid[:10] = True
    valid[20:40] = True
    mode = _offset(gt, dy)[None]
    ade, fde = displacement_errors(mode, gt, valid)
    assert ade.tolist() == [1.0]
    assert fde.tolist() == [1.0]  # step 39, not 59
    out = agent_metrics(mode, np.ones(1), gt, valid, k=1)
    assert float(out["minFDE"]) == 1.0


def test_agents_without_future_are_excluded() -> None:
    gt = np.stack([_line(), _line()])
    modes = np.stack([_offset(gt[0], 1.0)[None], _offset(gt[1], 7.0)[None]])
    valid = np.stack([_all_valid(), np.zeros(T, bool)])
    out = agent_metrics(modes, np.ones((2, 1)), gt, valid, k=6)
    assert out["minFDE"][0] == 1.0
    assert all(math.isnan(float(out[name][1])) for name in ("minADE", "minFDE", "MR"))
    assert out["best_mode"][1] == -1

    acc = MetricAccumulator()
    assert acc.add(modes, np.ones((2, 1)), gt, valid) == 1
    assert acc.count == 1
    means = acc.means()
    assert means["minADE6"] == 1.0 and means["minFDE1"] == 1.0 and means["MR6"] == 0.0
    assert acc.add(modes[1], np.ones(1), gt[1], valid[1]) == 0
    assert acc.count == 1


def test_top_k_is_by_probability_and_renormalised() -> None:
    gt = _line()
    probs = np.array([0.3, 0.2, 0.15, 0.1, 0.1, 0.1, 0.05])
    dys = [5.0, 6.0, 7.0, 8.0, 4.0, 9.0, 0.0]  # the exact mode is the least probable
    modes = np.stack([_offset(gt, d) for d in dys])
    traj, p = top_k_modes(modes, probs, 6)
    assert p.sum() == pytest.approx(1.0)
    assert p[0] == pytest.approx(0.3 / 0.95)
    assert traj.shape == (6, T, 2)
    out = agent_metrics(modes, probs, gt, _all_valid(), k=6)
    assert float(out["minFDE"]) == 4.0
    assert int(out["best_mode"]) == 4
    assert float(out["brier-minFDE"]) == pytest.approx(4.0 + (1 - 0.1 / 0.95) ** 2)
    assert float(agent_metrics(modes, probs, gt, _all_valid(), k=7)["minFDE"]) == 0.0


def test_fewer_modes_than_k_and_ties() -> None:
    gt = _line()
    one = agent_metrics(_offset(gt, 1.5)[None], np.ones(1), gt, _all_valid(), k=6)
    assert float(one["minADE"]) == 1.5 and float(one["brier-minFDE"]) == 1.5
    # equal FDE: the more probable mode is the best one (lower brier)
    tie = np.stack([_offset(gt, 1.0), _offset(gt, -1.0)])
    out = agent_metrics(tie, np.array([0.4, 0.6]), gt, _all_valid(), k=6)
    assert int(out["best_mode"]) == 1
    assert float(out["brier-minFDE"]) == pytest.approx(1.0 + 0.4**2)


def test_accumulator_means_and_merge() -> None:
    gt = _line()
    a, b = MetricAccumulator(), MetricAccumulator()
    a.add(_offset(gt, 1.0)[None], np.ones(1), gt, _all_valid())
    b.add(_offset(gt, 3.0)[None], np.ones(1), gt, _all_valid())
    a.merge(b)
    assert a.count == 2
    means = a.means()
    assert set(means) == set(metric_names())
    assert means["minADE1"] == 2.0 and means["minFDE6"] == 2.0 and means["MR6"] == 0.5
    assert all(math.isnan(v) for v in MetricAccumulator().means().values())


def test_shape_errors_are_reported() -> None:
    gt = _line()
    with pytest.raises(ValueError, match="probabilities"):
        agent_metrics(gt[None, None], np.ones((1, 2)), gt[None], _all_valid()[None], k=6)
