"""The live service as the closed loop's :class:`~pop.sim.protocol.FramePredictor`:
one ``StreamPredict`` stream per episode (the episode is the session, so the service
accumulates each vehicle's track from the moment the sensor first sees it), the network's
lanes registered once per process as a map. Each frame's agents go packed (a one-value
``Track`` each, every field measured: :func:`frame_agents`).

This module is the only bridge between the simulator and the SDK; the rest of
``pop/sim`` knows nothing of gRPC.
"""

from __future__ import annotations

import hashlib
import json
import uuid
from collections.abc import Sequence

from pop.client.grpc import DEFAULT_TARGET, GrpcPredictionClient, StreamSession
from pop.client.types import Agent, Lane, NotFound, Point
from pop.sim.protocol import PredictedMode, SeenAgent

MAX_MODES = 6  # ask for every mode; the planner keeps its top-K


class ServicePredictor:
    """Predictions of ``model`` (hivt or pop) from the service at ``target``."""

    def __init__(self, model: str, target: str = DEFAULT_TARGET, timeout: float = 30.0) -> None:
        self.name = model
        self.model = model
        self.target = target
        self.timeout = timeout
        self.client: GrpcPredictionClient | None = None
        self.session: StreamSession | None = None
        self._maps: dict[int, str] = {}  # id() of a network's lane list → its map_id
        self.round_trip_ms: list[float] = []
        self.server_ms: list[float] = []

    def open(self, scenario_id: str, lanes: list[dict]) -> None:
        if self.client is None:
            self.client = GrpcPredictionClient(self.target, timeout=self.timeout)
            self.client.wait_ready(timeout=self.timeout)
        key = id(lanes)
        if key not in self._maps:
            # named by content, so that every run on a network reuses one registered map
            # (a replica holds at most POP_MAX_MAPS) instead of leaving one behind per run
            digest = hashlib.sha256(json.dumps(lanes, sort_keys=True).encode()).hexdigest()
            map_id = f"sim-{digest[:16]}"
            try:
                self.client.get_map(map_id)
            except NotFound:
                self.client.put_map(map_id, [Lane(**lane) for lane in lanes])
            self._maps[key] = map_id
        self.session = self.client.stream(
            f"sim-{scenario_id}-{self.model}-{uuid.uuid4().hex[:8]}",
            model=self.model,
            map_id=self._maps[key],
            num_modes=MAX_MODES,
        )

    def predict(self, t: float, agents: Sequence[SeenAgent]) -> dict[str, list[PredictedMode]]:
        assert self.session is not None, "open() first"
        frame = self.session.predict(frame_agents(t, agents), t)
        self.round_trip_ms.append(frame.round_trip_ms)
        self.server_ms.append(frame.server_ms)
        return {
            p.agent_id: [PredictedMode(m.probability, m.trajectory) for m in p.modes]
            for p in frame.result.predictions
        }

    def close(self) -> None:
        """Ends the episode's stream; the connection and the registered maps stay for the
        next episode of this process."""
        if self.session is not None:
            self.session.close()
            self.session = None


def frame_agents(t: float, agents: Sequence[SeenAgent]) -> list[Agent]:
    """The agents of one frame at ``t``: one point each, with every field the sensor gives,
    so that the SDK sends each as a packed track."""
    return [
        Agent(
            id=a.id,
            type=a.type,
            history=(Point(t=t, x=a.x, y=a.y, heading=a.heading, vx=a.vx, vy=a.vy),),
            predict=a.predict,
        )
        for a in agents
    ]
