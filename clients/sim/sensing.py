"""What the ego's sensor sees: road users within range *and* in line of sight.

The line of sight is the one the training data's observer casts (issue 10,
:mod:`model.data.perception.visibility`): one ray per 0.3° from the ego's centre, stopped
by the first box it enters, so a car behind a truck or a queue is hidden until enough of it
shows, and an agent can appear close by, not only at the range's edge.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from model.data.perception.visibility import Boxes, SensorConfig, visible

SENSOR_RADIUS_M = 50.0  # what the ego sees, and so what the predictor gets
SENSOR = SensorConfig(range_m=SENSOR_RADIUS_M, frame_step=1)
NEAR_APPEARANCE_M = 30.0  # an agent first seen closer than this "appeared" (issue 17)


@dataclass(frozen=True)
class Body:
    """A road user's box: centre, heading (radians from +x), length and width (m)."""

    id: str
    x: float
    y: float
    heading: float
    length: float
    width: float


def sensed(
    ego: tuple[float, float],
    bodies: Sequence[Body],
    occlusion: bool = True,
    sensor: SensorConfig = SENSOR,
) -> set[str]:
    """The ids of ``bodies`` the sensor at ``ego`` sees: within ``sensor.range_m`` of it,
    and (with ``occlusion``) hit first by at least ``sensor.min_rays`` rays. Every body is a
    possible occluder, the ego's own box (it contains the sensor) excepted."""
    ex, ey = ego
    near = [b for b in bodies if math.hypot(b.x - ex, b.y - ey) <= sensor.range_m]
    if not occlusion or not near:
        return {b.id for b in near}
    boxes = Boxes(
        frame=np.zeros(len(bodies), np.int64),
        centre=np.array([[b.x, b.y] for b in bodies], np.float64),
        heading=np.array([b.heading for b in bodies], np.float64),
        half_length=np.array([b.length / 2 for b in bodies], np.float64),
        half_width=np.array([b.width / 2 for b in bodies], np.float64),
    )
    seen = visible(np.array([[ex, ey]], np.float64), boxes, sensor)
    inside = {b.id for b in near}
    return {b.id for b, s in zip(bodies, seen, strict=True) if s and b.id in inside}
