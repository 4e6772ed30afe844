"""Vehicle types for the SUMO runs: IDM car following with a spread of driver and vehicle
parameters, drawn per run from its seed so that runs differ in their driver populations."""

from __future__ import annotations

from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import numpy as np

from model.scene import ObjectType

# No vehicle is allowed faster than this: at 0.1 s steps it keeps every real step under
# 3 m, the jump threshold the windows are checked with (29 m/s = 104 km/h).
MAX_SPEED = 29.0


@dataclass(frozen=True)
class VehicleClass:
    name: str
    vclass: str  # SUMO vClass
    object_type: ObjectType
    share: float  # share of the fleet
    length: tuple[float, float]  # uniform range, metres
    width: float
    accel: tuple[float, float]  # m/s^2
    decel: tuple[float, float]  # comfortable deceleration, m/s^2
    tau: tuple[float, float]  # desired time headway, s
    min_gap: tuple[float, float]  # m
    speed_factor: tuple[float, float]  # mean, deviation of the normal speedFactor
    max_speed: float


FLEET: tuple[VehicleClass, ...] = (
    VehicleClass("car", "passenger", ObjectType.VEHICLE, 0.62, (4.2, 4.9), 1.8,
                 (1.8, 2.6), (2.8, 3.8), (0.9, 1.5), (1.5, 2.5), (1.0, 0.1), MAX_SPEED),
    VehicleClass("sporty", "passenger", ObjectType.VEHICLE, 0.13, (4.2, 4.7), 1.8,
                 (2.6, 3.4), (3.5, 4.5), (0.6, 1.0), (1.0, 2.0), (1.12, 0.08), MAX_SPEED),
    VehicleClass("cautious", "passenger", ObjectType.VEHICLE, 0.10, (4.0, 4.8), 1.8,
                 (1.2, 1.8), (2.2, 3.0), (1.4, 2.0), (2.0, 3.0), (0.9, 0.06), MAX_SPEED),
    VehicleClass("van", "delivery", ObjectType.VEHICLE, 0.08, (5.0, 6.5), 2.0,
                 (1.4, 2.0), (2.5, 3.5), (1.1, 1.6), (2.0, 3.0), (0.95, 0.08), 27.0),
    VehicleClass("truck", "truck", ObjectType.VEHICLE, 0.05, (8.0, 12.0), 2.5,
                 (0.8, 1.3), (2.0, 3.0), (1.4, 2.0), (2.5, 3.5), (0.9, 0.05), 24.0),
    VehicleClass("bus", "bus", ObjectType.BUS, 0.02, (12.0, 13.5), 2.55,
                 (0.9, 1.3), (2.0, 3.0), (1.4, 2.0), (2.5, 3.5), (0.9, 0.05), 22.0),
)  # fmt: skip

VARIANTS_PER_CLASS = 3


@dataclass(frozen=True)
class VehicleType:
    type_id: str
    object_type: ObjectType
    length: float


def vtype_additional(seed: int) -> tuple[str, dict[str, VehicleType]]:
    """The additional-file XML of a ``DEFAULT_VEHTYPE`` distribution, and its types by id.

    ``DEFAULT_VEHTYPE`` applies to every vehicle without an explicit type, so the routes
    from randomTrips (written with ``--vclass`` only, never ``--vehicle-class``, which would
    bypass it) draw their types from this fleet.
    """
    rng = np.random.default_rng(seed)
    lines = ["<additional>", '  <vTypeDistribution id="DEFAULT_VEHTYPE">']
    types: dict[str, VehicleType] = {}
    for cls in FLEET:
        for k in range(VARIANTS_PER_CLASS):
            tid = f"{cls.name}{k}"
            length = float(rng.uniform(*cls.length))
            mean, dev = cls.speed_factor
            attrs = {
                "id": tid,
                "vClass": cls.vclass,
                "carFollowModel": "IDM",
                "accel": f"{rng.uniform(*cls.accel):.2f}",
                "decel": f"{rng.uniform(*cls.decel):.2f}",
                "emergencyDecel": "9",
                "tau": f"{rng.uniform(*cls.tau):.2f}",
                "minGap": f"{rng.uniform(*cls.min_gap):.2f}",
                "delta": "4",
                "speedFactor": f"normc({mean},{dev},{mean - 3 * dev:.2f},{mean + 3 * dev:.2f})",
                "length": f"{length:.2f}",
                "width": f"{cls.width}",
                "maxSpeed": f"{cls.max_speed}",
                "lcStrategic": f"{rng.uniform(0.7, 1.3):.2f}",
                "lcSpeedGain": f"{rng.uniform(0.5, 2.0):.2f}",
                "lcCooperative": f"{rng.uniform(0.5, 1.0):.2f}",
                "probability": f"{cls.share / VARIANTS_PER_CLASS:.4f}",
            }
            body = " ".join(f"{key}={quoteattr(value)}" for key, value in attrs.items())
            lines.append(f"    <vType {body}/>")
            types[tid] = VehicleType(tid, cls.object_type, round(length, 2))
    lines += ["  </vTypeDistribution>", "</additional>", ""]
    return "\n".join(lines), types
