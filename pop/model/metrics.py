"""Argoverse 2 motion-forecasting metrics on arrays, for one agent or a batch.

Public API
----------
``MISS_THRESHOLD_M = 2.0``
``DEFAULT_KS = (1, 6)``
``metric_names(ks: Sequence[int] = DEFAULT_KS) -> tuple[str, ...]``
    ``("minADE1", "minFDE1", "MR1", "brier-minFDE1", "minADE6", ..., *CALIBRATION_NAMES)``.
``displacement_errors(trajectories, ground_truth, valid) -> tuple[np.ndarray, np.ndarray]``
    Per agent and mode: ADE over the valid future steps, FDE at the last valid step.
``top_k_modes(trajectories, probabilities, k) -> tuple[np.ndarray, np.ndarray]``
    The ``k`` most probable modes, probabilities renormalised to sum to 1.
``top_k_order(probabilities, k) -> np.ndarray``; ``take_modes(values, order) -> np.ndarray``
    The order ``top_k_modes`` keeps the modes in, and any other per-mode array (N, K, T, C)
    picked in it (e.g. a prediction's covariances, kept beside its trajectories).
``agent_metrics(trajectories, probabilities, ground_truth, valid, k,
                miss_threshold=MISS_THRESHOLD_M) -> dict[str, np.ndarray]``
    Per agent ``minADE``, ``minFDE``, ``MR``, ``brier-minFDE`` and ``best_mode``;
    NaN (``best_mode`` -1) for agents without a valid future step.
``CALIBRATION_K = 6``; ``ECE_NAME = "ECE6"``; ``CALIBRATION_NAMES = ("top1-is-best",
    "mode-entropy", "best-mode-nll", "ECE6")``; ``RELIABILITY_BINS = 10``.
``calibration_metrics(trajectories, probabilities, ground_truth, valid,
                      k=CALIBRATION_K) -> dict[str, np.ndarray]``
    Per agent ``top1-is-best``, ``mode-entropy`` and ``best-mode-nll`` of the top-``k``
    modes; NaN for agents without a valid future step.
``MetricAccumulator(ks=DEFAULT_KS, miss_threshold=MISS_THRESHOLD_M)``
    ``.add(trajectories, probabilities, ground_truth, valid) -> int``, ``.merge(other)``,
    ``.count``, ``.means() -> dict[str, float]`` (every name of ``metric_names(ks)``),
    ``.reliability() -> dict[str, Any]`` (the reliability diagram and its ECE).

Shapes: trajectories (N, K, T, 2), probabilities (N, K), ground truth (N, T, 2), validity
(N, T) bool; a single agent may drop the leading N. T is the future horizon (60 steps).

Definitions follow the AV2 challenge: the best of the top-K modes is the one with the
smallest FDE, and minADE/brier-minFDE are those of that same mode (not separate minima);
brier-minFDE = FDE_best + (1 - p_best)^2; a miss is FDE_best > 2.0 m (strictly). For K=1
the top-1 mode is the most probable one, so brier-minFDE1 == minFDE1 (its renormalised
probability is 1). A prediction with fewer than K modes is scored on the modes it has.
Where the ground truth is partially missing, ADE averages the valid steps only and FDE
is taken at the last valid step, so short futures still count; agents with no valid
future step are excluded from every metric.

Calibration (whether the mode probabilities mean what they say) is measured on the
top-``CALIBRATION_K`` modes, renormalised as for brier-minFDE6, against the same best mode
(smallest FDE, ties to the more probable): ``top1-is-best`` is 1.0 when the most probable
mode (on equal probabilities the predictor's first) is that best mode, ``mode-entropy``
is the entropy of the probabilities in nats (0 log 0 = 0), ``best-mode-nll`` is
``-log max(p_best, 1e-6)``. For the reliability diagram every (agent, mode) pair is one
sample: its probability, binned into ``RELIABILITY_BINS`` equal bins on [0, 1] (1.0 in the
last), and whether it was the best mode. The expected
calibration error is ``ECE6 = sum_b (n_b / N) |mean_p_b - freq_b|`` over the N pairs; it is
a property of the pooled bins, not a mean of per-agent values, so ``merge`` adds the bins.
A one-mode predictor is trivially calibrated (p = 1, always the best): 1, 0, 0 and 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

MISS_THRESHOLD_M = 2.0
DEFAULT_KS: tuple[int, ...] = (1, 6)
_BASE_NAMES = ("minADE", "minFDE", "MR", "brier-minFDE")
CALIBRATION_K = 6
# per-agent calibration values, averaged like the accuracy metrics
_AGENT_CALIBRATION_NAMES = ("top1-is-best", "mode-entropy", "best-mode-nll")
ECE_NAME = f"ECE{CALIBRATION_K}"  # of the pooled reliability bins, not a per-agent mean
CALIBRATION_NAMES: tuple[str, ...] = (*_AGENT_CALIBRATION_NAMES, ECE_NAME)
RELIABILITY_BINS = 10
_MIN_NLL_PROBABILITY = 1e-6


def metric_names(ks: Sequence[int] = DEFAULT_KS) -> tuple[str, ...]:
    """Every name ``MetricAccumulator(ks).means()`` reports: accuracy per K, then calibration
    (always at ``CALIBRATION_K``, whatever ``ks``)."""
    return (*(f"{name}{k}" for k in ks for name in _BASE_NAMES), *CALIBRATION_NAMES)


def _as_batch(
    trajectories: np.ndarray,
    probabilities: np.ndarray,
    ground_truth: np.ndarray,
    valid: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    traj = np.asarray(trajectories, np.float64)
    prob = np.asarray(probabilities, np.float64)
    gt = np.asarray(ground_truth, np.float64)
    ok = np.asarray(valid, bool)
    single = traj.ndim == 3
    if single:
        traj, prob, gt, ok = traj[None], prob[None], gt[None], ok[None]
    if traj.ndim != 4 or traj.shape[-1] != 2:
        raise ValueError(f"trajectories must be (N, K, T, 2), got {traj.shape}")
    n, k, t, _ = traj.shape
    if prob.shape != (n, k):
        raise ValueError(f"probabilities {prob.shape} do not match trajectories {traj.shape}")
    if gt.shape != (n, t, 2):
        raise ValueError(f"ground truth {gt.shape} does not match trajectories {traj.shape}")
    if ok.shape != (n, t):
        raise ValueError(f"validity {ok.shape} does not match ground truth {gt.shape}")
    if k == 0:
        raise ValueError("a prediction needs at least one mode")
    return traj, prob, gt, ok, single


def _last_valid_step(valid: np.ndarray) -> np.ndarray:
    """(N, T) → index of the last True per row (0 where none; callers mask those out)."""
    return valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)


def displacement_errors(
    trajectories: np.ndarray, ground_truth: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(ADE, FDE), each (N, K); NaN for agents without a valid future step."""
    traj = np.asarray(trajectories, np.float64)
    probs = np.ones(traj.shape[:-2])
    traj, _, gt, ok, single = _as_batch(traj, probs, ground_truth, valid)
    err = np.linalg.norm(traj - gt[:, None], axis=-1)  # (N, K, T)
    num_valid = ok.sum(axis=1)
    has_future = num_valid > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        ade = np.where(ok[:, None], err, 0.0).sum(axis=-1) / num_valid[:, None]
    last = _last_valid_step(ok)
    fde = np.take_along_axis(err, last[:, None, None], axis=-1)[..., 0]
    ade[~has_future] = np.nan
    fde[~has_future] = np.nan
    if single:
        return ade[0], fde[0]
    return ade, fde


def top_k_order(probabilities: np.ndarray, k: int) -> np.ndarray:
    """(..., k) indices of the ``k`` most probable modes, most probable first (stable)."""
    return np.argsort(-np.clip(probabilities, 0.0, None), axis=-1, kind="stable")[..., :k]


def take_modes(values: np.ndarray, order: np.ndarray) -> np.ndarray:
    """``values`` (..., K, T, C) at the modes of ``order`` (..., k): (..., k, T, C)."""
    values = np.asarray(values)
    # whole (T, C) rows by fancy index: take_along_axis would broadcast the index to every value
    rows = order.reshape(-1, order.shape[-1])
    picked = values.reshape(-1, *values.shape[-3:])[np.arange(len(rows))[:, None], rows]
    return picked.reshape(*order.shape, *values.shape[-2:])


def top_k_modes(
    trajectories: np.ndarray, probabilities: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` most probable modes (all if fewer), most probable first, renormalised.

    The sort is stable, so equally probable modes keep the predictor's order.
    """
    if k < 1:
        raise ValueError(f"k must be at least 1, got {k}")
    prob = np.clip(np.asarray(probabilities, np.float64), 0.0, None)
    order = top_k_order(prob, k)
    prob = np.take_along_axis(prob, order, axis=-1)
    traj = take_modes(trajectories, order)
    total = prob.sum(axis=-1, keepdims=True)
    # all-zero probabilities carry no ranking information: treat the kept modes as equal
    uniform = np.full_like(prob, 1.0 / prob.shape[-1])
    with np.errstate(invalid="ignore", divide="ignore"):
        prob = np.where(total > 0, prob / total, uniform)
    return traj, prob


def agent_metrics(
    trajectories: np.ndarray,
    probabilities: np.ndarray,
    ground_truth: np.ndarray,
    valid: np.ndarray,
    k: int,
    miss_threshold: float = MISS_THRESHOLD_M,
) -> dict[str, np.ndarray]:
    """Per-agent metrics of the top-``k`` modes, keyed without the K suffix.

    Returns (N,) arrays (0-d for a single agent): ``minADE``, ``minFDE``, ``MR`` (1.0 for
    a miss), ``brier-minFDE`` (NaN where the agent has no valid future) and ``best_mode``
    (index into the original modes, -1 where excluded).
    """
    traj, prob, gt, ok, single = _as_batch(trajectories, probabilities, ground_truth, valid)
    order = top_k_order(prob, k)
    top_traj, top_prob = top_k_modes(traj, prob, k)
    ade, fde = displacement_errors(top_traj, gt, ok)
    has_future = np.asarray(ok.any(axis=1))
    # argmin returns the first minimum: on an FDE tie the more probable mode wins
    best = np.argmin(np.where(has_future[:, None], fde, 0.0), axis=1)
    rows = np.arange(len(best))
    min_fde = fde[rows, best]
    out = {
        "minADE": ade[rows, best],
        "minFDE": min_fde,
        "MR": np.where(has_future, (min_fde > miss_threshold).astype(np.float64), np.nan),
        "brier-minFDE": min_fde + (1.0 - top_prob[rows, best]) ** 2,
        "best_mode": np.where(has_future, order[rows, best], -1),
    }
    if single:
        return {name: value[0] for name, value in out.items()}
    return out


def _calibration(
    traj: np.ndarray, prob: np.ndarray, gt: np.ndarray, ok: np.ndarray, k: int
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Per-agent calibration values, and per (agent, top-k mode) pair the renormalised
    probability and whether that mode is the best one; batched inputs (see _as_batch)."""
    _, top_prob = top_k_modes(traj, prob, k)
    best = np.asarray(agent_metrics(traj, prob, gt, ok, k)["best_mode"])  # original index
    order = top_k_order(prob, k)
    has_future = best >= 0
    is_best = (order == best[:, None]) & has_future[:, None]
    rows = np.arange(len(best))
    best_rank = np.argmax(is_best, axis=1)  # position of the best mode in the top-k order
    with np.errstate(divide="ignore", invalid="ignore"):
        entropy = -np.where(top_prob > 0, top_prob * np.log(top_prob), 0.0).sum(axis=1)
    p_best = top_prob[rows, best_rank]
    nan = np.nan
    values = {
        "top1-is-best": np.where(has_future, (best_rank == 0).astype(np.float64), nan),
        "mode-entropy": np.where(has_future, entropy, nan),
        "best-mode-nll": np.where(
            has_future, -np.log(np.maximum(p_best, _MIN_NLL_PROBABILITY)), nan
        ),
    }
    return values, top_prob, is_best


def calibration_metrics(
    trajectories: np.ndarray,
    probabilities: np.ndarray,
    ground_truth: np.ndarray,
    valid: np.ndarray,
    k: int = CALIBRATION_K,
) -> dict[str, np.ndarray]:
    """Per agent ``top1-is-best``, ``mode-entropy`` and ``best-mode-nll`` of the top-``k``
    modes: (N,) arrays (0-d for a single agent), NaN where the agent has no valid future."""
    traj, prob, gt, ok, single = _as_batch(trajectories, probabilities, ground_truth, valid)
    values, _, _ = _calibration(traj, prob, gt, ok, k)
    if single:
        return {name: value[0] for name, value in values.items()}
    return values


class MetricAccumulator:
    """Sums per-agent metrics over batches; ``means()`` averages over counted agents.

    Agents without a valid future step are skipped, not counted. The reliability bins
    (per bin: pairs, summed probability, pairs that were the best mode) are kept as sums
    too, so accumulators of disjoint data merge into the accumulator of all of it.
    """

    def __init__(
        self, ks: Sequence[int] = DEFAULT_KS, miss_threshold: float = MISS_THRESHOLD_M
    ) -> None:
        self.ks = tuple(int(k) for k in ks)
        self.miss_threshold = float(miss_threshold)
        self.names = metric_names(self.ks)
        self.sums: dict[str, float] = {name: 0.0 for name in self.names if name != ECE_NAME}
        self.count = 0
        self.bin_count = np.zeros(RELIABILITY_BINS, np.int64)
        self.bin_probability = np.zeros(RELIABILITY_BINS, np.float64)
        self.bin_best = np.zeros(RELIABILITY_BINS, np.int64)

    def add(
        self,
        trajectories: np.ndarray,
        probabilities: np.ndarray,
        ground_truth: np.ndarray,
        valid: np.ndarray,
    ) -> int:
        """Add one agent or a batch; returns how many agents were counted."""
        traj, prob, gt, ok, _ = _as_batch(trajectories, probabilities, ground_truth, valid)
        counted = ok.any(axis=1)
        if not counted.any():
            return 0
        traj, prob, gt, ok = traj[counted], prob[counted], gt[counted], ok[counted]
        for k in self.ks:
            values = agent_metrics(traj, prob, gt, ok, k, self.miss_threshold)
            for name in _BASE_NAMES:
                self.sums[f"{name}{k}"] += float(values[name].sum())
        calibration, top_prob, is_best = _calibration(traj, prob, gt, ok, CALIBRATION_K)
        for name, value in calibration.items():
            self.sums[name] += float(value.sum())
        # a one-mode prediction has no padding; fewer than k modes give fewer pairs
        bins = np.minimum((top_prob * RELIABILITY_BINS).astype(np.int64), RELIABILITY_BINS - 1)
        self.bin_count += np.bincount(bins.ravel(), minlength=RELIABILITY_BINS)
        self.bin_probability += np.bincount(
            bins.ravel(), weights=top_prob.ravel(), minlength=RELIABILITY_BINS
        )
        self.bin_best += np.bincount(bins[is_best], minlength=RELIABILITY_BINS)
        added = int(counted.sum())
        self.count += added
        return added

    def merge(self, other: MetricAccumulator) -> None:
        if other.ks != self.ks or other.miss_threshold != self.miss_threshold:
            raise ValueError("cannot merge accumulators with different K or miss threshold")
        for name in self.sums:
            self.sums[name] += other.sums[name]
        self.count += other.count
        self.bin_count += other.bin_count
        self.bin_probability += other.bin_probability
        self.bin_best += other.bin_best

    def ece(self) -> float:
        """Expected calibration error over the pooled (agent, mode) pairs (NaN if none)."""
        pairs = int(self.bin_count.sum())
        if pairs == 0:
            return float("nan")
        # (n_b / N) |sum_p_b / n_b - best_b / n_b| = |sum_p_b - best_b| / N
        return float(np.abs(self.bin_probability - self.bin_best).sum() / pairs)

    def reliability(self) -> dict[str, Any]:
        """The reliability diagram: per bin of predicted probability (``edges``, 11 values
        for 10 bins) the ``count`` of (agent, mode) pairs, their ``mean_probability`` and the
        empirical ``frequency`` of being the best mode (NaN in empty bins), plus ``ece``."""
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_p = self.bin_probability / self.bin_count
            frequency = self.bin_best / self.bin_count
        return {
            "edges": [i / RELIABILITY_BINS for i in range(RELIABILITY_BINS + 1)],
            "count": self.bin_count.tolist(),
            "mean_probability": mean_p.tolist(),
            "frequency": frequency.tolist(),
            "ece": self.ece(),
        }

    def means(self) -> dict[str, float]:
        """Mean of every metric over the counted agents, and ``ECE6`` over their pairs
        (NaN when none was counted); keyed and ordered as ``self.names``."""
        if self.count == 0:
            return dict.fromkeys(self.names, float("nan"))
        means = {name: total / self.count for name, total in self.sums.items()}
        means[ECE_NAME] = self.ece()
        return {name: means[name] for name in self.names}
