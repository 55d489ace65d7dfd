"""The Panda hand's geometry as the server simulates it (``GetServerInfo``'s ``hand``, since
proto 0.2.0): the one home of these numbers is the server's core (``hcg_core::hand``); the
client reads them from there (``Client.hand()``) instead of keeping a copy.

Every length is in metres, every point and extent in the hand frame ``ee`` (origin at the
flange, z toward the fingers, y along finger motion, x completing a right-handed frame), the
frame of actions, plans and ``world_from_ee`` poses."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from hcg.v1 import sim_pb2 as pb

Vec3 = tuple[float, float, float]


def _vec3(msg: pb.HandGeometry, name: str) -> Vec3:
    values = tuple(float(v) for v in getattr(msg, name))
    if len(values) != 3:
        raise ValueError(f"HandGeometry.{name} must hold 3 numbers (x, y, z), got {len(values)}")
    return values  # type: ignore[return-value]


@dataclass(frozen=True)
class HandGeometry:
    """The Panda hand, hand frame ``ee``, metres (the proto's ``HandGeometry``)."""

    # The grasp point (TCP) between the finger pads, on the hand's z axis: (x, y, z).
    tcp_in_hand_m: Vec3
    # Each finger's travel when the gripper is open: the pads' inner faces are then at
    # y = +-finger_open_m.
    finger_open_m: float
    # z of the finger roots (the fingers' joint origin, the palm's face between them).
    finger_root_z_m: float
    # z of the fingertips.
    finger_tip_z_m: float
    # Half extents of one finger (pad and finger body) as a box: x thickness, y from the pad's
    # inner face outward, z root to tip.
    finger_half_extents_m: Vec3
    # The palm (the hand body between the flange and the finger roots) as a box: half extents
    # (x, y, z) and its centre's z on the hand's z axis.
    palm_half_extents_m: Vec3
    palm_centre_z_m: float
    # The wrist camera's position (x, y, z), and its tilt about the hand's y axis toward the
    # grasp axis (degrees).
    camera_in_hand_m: Vec3
    camera_tilt_deg: float

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            if not all(math.isfinite(v) for v in values):
                raise ValueError(f"HandGeometry.{f.name} must be finite, got {value!r}")

    @classmethod
    def from_proto(cls, msg: pb.HandGeometry) -> HandGeometry:
        """The geometry a server sent (``GetServerInfoResponse.hand``); ValueError when a
        point or extent does not hold 3 numbers or a value is not finite."""
        return cls(
            tcp_in_hand_m=_vec3(msg, "tcp_in_hand_m"),
            finger_open_m=float(msg.finger_open_m),
            finger_root_z_m=float(msg.finger_root_z_m),
            finger_tip_z_m=float(msg.finger_tip_z_m),
            finger_half_extents_m=_vec3(msg, "finger_half_extents_m"),
            palm_half_extents_m=_vec3(msg, "palm_half_extents_m"),
            palm_centre_z_m=float(msg.palm_centre_z_m),
            camera_in_hand_m=_vec3(msg, "camera_in_hand_m"),
            camera_tilt_deg=float(msg.camera_tilt_deg),
        )

    def tcp_homogeneous(self) -> np.ndarray:
        """The TCP as a homogeneous point (4,) float64, for ``world_from_ee @ tcp``."""
        return np.array([*self.tcp_in_hand_m, 1.0])
