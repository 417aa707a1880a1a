"""The MAVLink messages the hint sink sends, as builders for ``MavlinkLink.send``.

Each function returns ``build(mav) -> message``: the link encodes it with its own MAVLink
object (its system/component ids, its signing), so the values here never depend on a
connection. Enum values are the common dialect's (pymavlink's ``mavutil.mavlink``).
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

from .leafgrid import TUNNEL_MAX

MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_DISTANCE_SENSOR_LASER = 0
MAV_SENSOR_ROTATION_NONE = 0

Builder = Callable[[Any], Any]


def heartbeat() -> Builder:
    """An onboard companion computer, no autopilot of its own, active."""
    return lambda mav: mav.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE)


def obstacle_distance(m) -> Builder:
    """OBSTACLE_DISTANCE from an edge.mavlink.obstacle.ObstacleDistance."""
    return lambda mav: mav.obstacle_distance_encode(m.time_usec, m.sensor_type, m.distances, m.increment,
                                                    m.min_distance, m.max_distance, m.increment_f,
                                                    m.angle_offset, m.frame)


def distance_sensor(t_ms: int, min_cm: int, max_cm: int, distance_cm: int, hfov_rad: float,
                    vfov_rad: float) -> Builder:
    """DISTANCE_SENSOR looking forward (rotation none), from the laser-like depth camera."""
    return lambda mav: mav.distance_sensor_encode(t_ms & 0xFFFFFFFF, min_cm, max_cm, distance_cm,
                                                  MAV_DISTANCE_SENSOR_LASER, 0, MAV_SENSOR_ROTATION_NONE, 255,
                                                  hfov_rad, vfov_rad)


def named_value_float(t_ms: int, name: bytes, value: float) -> Builder:
    if len(name) > 10:
        raise ValueError(f"NAMED_VALUE_FLOAT name {name!r}: at most 10 bytes")
    return lambda mav: mav.named_value_float_encode(t_ms & 0xFFFFFFFF, name, value)


def tunnel(target_system: int, target_component: int, payload_type: int, payload: Sequence[int]) -> Builder:
    """TUNNEL with ``payload`` zero-padded to the message's fixed 128 bytes."""
    if len(payload) > TUNNEL_MAX:
        raise ValueError(f"TUNNEL payload of {len(payload)} bytes: at most {TUNNEL_MAX}")
    padded = list(payload) + [0] * (TUNNEL_MAX - len(payload))
    n = len(payload)
    return lambda mav: mav.tunnel_encode(target_system, target_component, payload_type, n, padded)
