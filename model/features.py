"""Scene → model inputs: the one feature builder.

Per scene it picks the agents (the ones to predict first, then the nearest others that are
present now), the lane vectors around them, and expresses every agent's visible history in
that agent's own frame at the current step (translated to its position, rotated by its
heading). Pairwise geometry (agent–agent, agent–lane) is computed inside the network from
scene-centred coordinates, so one scene's features are O(A·T + L), not O(A²).

A missing history step carries zeros *and* a cleared validity flag; the network replaces
fully missing patches by learned padding tokens and masks them, so zeros never pose as data.
Features are built from the scene as given: apply the observation mask first
(``model.observation``), and hidden steps cannot reach the model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from model.data.polyline import resample_polyline
from model.scene import NUM_FUTURE, NUM_HISTORY, LaneGraph, ObjectType, Scene, modelled_types

HISTORY_FEATURES = 10  # see _history_features


@dataclass(frozen=True)
class FeatureConfig:
    max_agents: int = 32  # agents per scene, the ones to predict always included
    agent_radius_m: float = 60.0  # other agents farther than this from the anchor are dropped
    lane_radius_m: float = 60.0  # lane vectors farther than this from the anchor are dropped
    max_lane_vectors: int = 192  # nearest first
    lane_vector_length_m: float = 5.0  # centrelines are cut into vectors about this long


@dataclass
class SceneFeatures:
    """One scene, numpy, unpadded. ``A`` agents (targets first), ``L`` lane vectors."""

    agent_rows: np.ndarray  # (A,) rows of scene.agents
    origin: np.ndarray  # (2,) float64 world position subtracted from every coordinate
    history: np.ndarray  # (A, 50, F) float32, agent frame
    history_valid: np.ndarray  # (A, 50) bool
    position: np.ndarray  # (A, 50, 2) float32, scene-centred, zeros where invalid
    heading: np.ndarray  # (A, 50) float32, zeros where invalid
    velocity: np.ndarray  # (A, 50, 2) float32, scene-centred world frame
    agent_type: np.ndarray  # (A,) int64
    lane_start: np.ndarray  # (L, 2) float32, scene-centred
    lane_vector: np.ndarray  # (L, 2) float32
    lane_flags: np.ndarray  # (L,) int64: lane_type * 2 + is_intersection
    future: np.ndarray | None = None  # (A, 60, 2) agent frame
    future_valid: np.ndarray | None = None  # (A, 60) bool


def select_agents(scene: Scene, targets: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """Targets first (in the given order), then the nearest others present now."""
    targets = np.asarray(targets, np.int64)
    now = scene.current_step
    present = np.flatnonzero(scene.agents.valid[:, now])
    anchor = _anchor(scene, targets)
    others = np.setdiff1d(present, targets)
    dist = np.linalg.norm(scene.agents.position[others, now] - anchor, axis=1)
    keep = dist <= config.agent_radius_m
    others, dist = others[keep], dist[keep]
    room = max(config.max_agents - len(targets), 0)
    others = others[np.argsort(dist, kind="stable")[:room]]
    return np.concatenate([targets, others]).astype(np.int64)


def _anchor(scene: Scene, targets: np.ndarray) -> np.ndarray:
    now = scene.current_step
    if scene.focal_index >= 0 and scene.agents.valid[scene.focal_index, now]:
        return scene.agents.position[scene.focal_index, now].astype(np.float64)
    if len(targets):
        return scene.agents.position[targets, now].astype(np.float64).mean(axis=0)
    present = scene.agents.valid[:, now]
    if present.any():
        return scene.agents.position[present, now].astype(np.float64).mean(axis=0)
    return np.zeros(2)


def build_features(
    scene: Scene,
    targets: np.ndarray,
    config: FeatureConfig,
    with_future: bool = True,
) -> SceneFeatures:
    """Features of ``scene`` for predicting ``targets`` (rows valid at the current step)."""
    targets = np.asarray(targets, np.int64)
    now = scene.current_step
    if len(targets) and not scene.agents.valid[targets, now].all():
        raise ValueError("every agent to predict must be valid at the current step")
    rows = select_agents(scene, targets, config)
    origin = _anchor(scene, targets)
    hist = slice(now - NUM_HISTORY + 1, now + 1)
    a = scene.agents
    valid = a.valid[rows, hist]
    position = np.where(valid[..., None], a.position[rows, hist] - origin, 0.0).astype(np.float32)
    heading = np.where(valid, a.heading[rows, hist], 0.0).astype(np.float32)
    velocity = np.where(valid[..., None], a.velocity[rows, hist], 0.0).astype(np.float32)
    pos_now, head_now = position[:, -1], heading[:, -1]
    history = _history_features(position, heading, velocity, valid, pos_now, head_now)

    lane_start, lane_vector, lane_flags = lane_vectors(
        scene.lanes, origin, config.lane_radius_m, config.max_lane_vectors,
        config.lane_vector_length_m,
    )  # fmt: skip
    feats = SceneFeatures(
        agent_rows=rows,
        origin=origin,
        history=history,
        history_valid=valid,
        position=position,
        heading=heading,
        velocity=velocity,
        agent_type=modelled_types(a.object_type[rows]),
        lane_start=(lane_start - origin).astype(np.float32),
        lane_vector=lane_vector.astype(np.float32),
        lane_flags=lane_flags,
    )
    if with_future and scene.num_steps >= now + 1 + NUM_FUTURE:
        fut = slice(now + 1, now + 1 + NUM_FUTURE)
        fvalid = a.valid[rows, fut]
        rel = a.position[rows, fut] - origin - pos_now[:, None]
        feats.future = np.where(fvalid[..., None], rotate(rel, -head_now[:, None]), 0.0).astype(
            np.float32
        )
        feats.future_valid = fvalid
    return feats


def to_agent_frame(points: np.ndarray, pos_now: np.ndarray, head_now: np.ndarray) -> np.ndarray:
    """(A, T, 2) scene-centred points → each agent's frame at the current step."""
    return rotate(points - pos_now[:, None], -head_now[:, None])


def rotate(vectors: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate (..., 2) vectors counter-clockwise by ``angle`` (broadcast over ...)."""
    c, s = np.cos(angle), np.sin(angle)
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


def _history_features(
    position: np.ndarray,
    heading: np.ndarray,
    velocity: np.ndarray,
    valid: np.ndarray,
    pos_now: np.ndarray,
    head_now: np.ndarray,
) -> np.ndarray:
    """Per step, in the agent's frame: position (2, in units of 10 m), motion vector from the
    previous step (2, metres; zero unless both steps are visible), velocity (2, units of
    10 m/s), heading as cos/sin (2), visible flag, motion-valid flag. The units keep every
    input near 1 in magnitude."""
    local = to_agent_frame(position, pos_now, head_now)
    motion_valid = np.zeros_like(valid)
    motion_valid[:, 1:] = valid[:, 1:] & valid[:, :-1]
    motion = np.zeros_like(local)
    motion[:, 1:] = local[:, 1:] - local[:, :-1]
    motion[~motion_valid] = 0.0
    vel = rotate(velocity, -head_now[:, None])
    rel_heading = heading - head_now[:, None]
    feats = np.concatenate(
        [local / 10.0, motion, vel / 10.0, np.cos(rel_heading)[..., None],
         np.sin(rel_heading)[..., None],
         valid[..., None], motion_valid[..., None]],
        axis=-1,
    ).astype(np.float32)  # fmt: skip
    feats[~valid] = 0.0
    return feats


def lane_vectors(
    lanes: LaneGraph, center: np.ndarray, radius: float, max_vectors: int, length: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centrelines near ``center`` cut into vectors of about ``length`` metres, nearest first.

    Returns world-frame starts (L, 2), vectors (L, 2) and flags (L,) =
    lane_type * 2 + is_intersection.
    """
    near = lanes.lanes_within(center, radius)
    starts, vecs, flags = [], [], []
    for i in near:
        line = lanes.centerline(int(i)).astype(np.float64)
        if len(line) < 2:
            continue
        total = float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
        if total < 1e-3:
            continue
        pts = resample_polyline(line, max(2, int(np.ceil(total / length)) + 1))
        starts.append(pts[:-1])
        vecs.append(np.diff(pts, axis=0))
        lane_flag = int(lanes.lane_type[i]) * 2 + int(lanes.is_intersection[i])
        flags.append(np.full(len(pts) - 1, lane_flag, np.int64))
    if not starts:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int64)
    start, vec, flag = np.concatenate(starts), np.concatenate(vecs), np.concatenate(flags)
    mid = start + 0.5 * vec
    dist = np.linalg.norm(mid - center, axis=1)
    order = np.argsort(dist, kind="stable")
    order = order[dist[order] <= radius][:max_vectors]
    return start[order], vec[order], flag[order]


NUM_AGENT_TYPES = len(ObjectType)
NUM_LANE_FLAGS = 8  # 4 lane types x intersection flag


@dataclass
class Batch:
    """Padded tensors for B scenes; ``agent_mask``/``lane_mask`` mark real elements."""

    history: torch.Tensor  # (B, A, 50, F)
    history_valid: torch.Tensor  # (B, A, 50) bool
    position: torch.Tensor  # (B, A, 50, 2)
    heading: torch.Tensor  # (B, A, 50)
    velocity: torch.Tensor  # (B, A, 50, 2)
    agent_type: torch.Tensor  # (B, A) long
    agent_mask: torch.Tensor  # (B, A) bool
    lane_start: torch.Tensor  # (B, L, 2)
    lane_vector: torch.Tensor  # (B, L, 2)
    lane_flags: torch.Tensor  # (B, L) long
    lane_mask: torch.Tensor  # (B, L) bool
    future: torch.Tensor | None = None  # (B, A, 60, 2)
    future_valid: torch.Tensor | None = None  # (B, A, 60) bool
    # reconstruction targets: true history in the agent frame, and the hidden-but-recorded steps
    recon_target: torch.Tensor | None = None  # (B, A, 50, 2)
    recon_mask: torch.Tensor | None = None  # (B, A, 50) bool

    @property
    def num_scenes(self) -> int:
        return self.history.shape[0]


def collate(
    features: list[SceneFeatures], recon: list[tuple[np.ndarray, np.ndarray]] | None = None
) -> Batch:
    """Pad scenes to the largest agent and lane counts of the batch."""
    b = len(features)
    a = max(max((len(f.agent_rows) for f in features), default=0), 1)
    lanes = max(max((len(f.lane_start) for f in features), default=0), 1)

    def pad(name: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        out: np.ndarray = np.zeros((b, *shape), dtype)
        for i, f in enumerate(features):
            value = getattr(f, name)
            n = len(value)
            if n:
                out[i, :n] = value
        return out

    agent_mask = np.zeros((b, a), bool)
    lane_mask = np.zeros((b, lanes), bool)
    for i, f in enumerate(features):
        agent_mask[i, : len(f.agent_rows)] = True
        lane_mask[i, : len(f.lane_start)] = True
    batch = Batch(
        history=torch.from_numpy(pad("history", (a, NUM_HISTORY, HISTORY_FEATURES), np.float32)),
        history_valid=torch.from_numpy(pad("history_valid", (a, NUM_HISTORY), bool)),
        position=torch.from_numpy(pad("position", (a, NUM_HISTORY, 2), np.float32)),
        heading=torch.from_numpy(pad("heading", (a, NUM_HISTORY), np.float32)),
        velocity=torch.from_numpy(pad("velocity", (a, NUM_HISTORY, 2), np.float32)),
        agent_type=torch.from_numpy(pad("agent_type", (a,), np.int64)),
        agent_mask=torch.from_numpy(agent_mask),
        lane_start=torch.from_numpy(pad("lane_start", (lanes, 2), np.float32)),
        lane_vector=torch.from_numpy(pad("lane_vector", (lanes, 2), np.float32)),
        lane_flags=torch.from_numpy(pad("lane_flags", (lanes,), np.int64)),
        lane_mask=torch.from_numpy(lane_mask),
    )  # fmt: skip
    if all(f.future is not None for f in features):
        batch.future = torch.from_numpy(pad("future", (a, NUM_FUTURE, 2), np.float32))
        batch.future_valid = torch.from_numpy(pad("future_valid", (a, NUM_FUTURE), bool))
    if recon is not None:
        target = np.zeros((b, a, NUM_HISTORY, 2), np.float32)
        mask = np.zeros((b, a, NUM_HISTORY), bool)
        for i, (t, m) in enumerate(recon):
            target[i, : len(t)] = t
            mask[i, : len(m)] = m
        batch.recon_target = torch.from_numpy(target)
        batch.recon_mask = torch.from_numpy(mask)
    return batch


def reconstruction_targets(
    original: Scene, observed: Scene, features: SceneFeatures
) -> tuple[np.ndarray, np.ndarray]:
    """The true history of the selected agents in their frames (from the unmasked scene),
    and which steps were recorded but hidden by the mask: the only supervised steps."""
    now = original.current_step
    hist = slice(now - NUM_HISTORY + 1, now + 1)
    rows = features.agent_rows
    recorded = original.agents.valid[rows, hist]
    hidden = recorded & ~observed.agents.valid[rows, hist]
    true = original.agents.position[rows, hist] - features.origin
    pos_now = features.position[:, -1]
    head_now = features.heading[:, -1]
    local = to_agent_frame(true, pos_now, head_now)
    return np.where(hidden[..., None], local, 0.0).astype(np.float32), hidden
