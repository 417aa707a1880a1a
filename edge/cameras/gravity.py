"""Gravity in the camera frame (x right, y down, z forward): a unit vector pointing down.

An accelerometer at rest measures the specific force, which points *up*; gravity (down)
is its negation. A moving drone adds its own accelerations, so the estimate is the
accelerometer low-pass filtered with a time constant of about a second or less.
"""
from __future__ import annotations

import math

import numpy as np


def gravity_from_mounting(pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """Gravity for a camera mounted at a fixed attitude (no IMU, e.g. Kinect v2 on a pole).

    pitch > 0: the camera looks up; roll > 0: the camera's right side (x) is lower.
    Level camera: (0, 1, 0).
    """
    p, r = math.radians(pitch_deg), math.radians(roll_deg)
    return np.array([math.sin(r) * math.cos(p), math.cos(r) * math.cos(p), -math.sin(p)])


def rotation_is_valid(r: np.ndarray, tol: float = 1e-3) -> bool:
    r = np.asarray(r, dtype=np.float64)
    return r.shape == (3, 3) and bool(np.allclose(r @ r.T, np.eye(3), atol=tol)) and abs(np.linalg.det(r) - 1) < tol


class GravityFilter:
    """First-order low-pass on accelerometer samples, time-aware (irregular sample rates).

    ``rotation`` maps IMU-frame vectors into the camera frame (3x3); identity if None.
    """

    def __init__(self, tau_s: float = 0.5, rotation: np.ndarray | None = None) -> None:
        if tau_s < 0:
            raise ValueError(f"gravity_tau_s: must be >= 0, got {tau_s}")
        r = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        if not rotation_is_valid(r):
            raise ValueError(f"imu rotation: expected a 3x3 rotation matrix, got {np.asarray(rotation).tolist()}")
        self.tau_ns = tau_s * 1e9
        self.rotation = r
        self._filtered: np.ndarray | None = None
        self._t_ns: int | None = None
        self.samples = 0

    def update(self, accel_imu: np.ndarray | tuple[float, float, float], t_ns: int) -> None:
        a = np.asarray(accel_imu, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(a)):
            return
        self.samples += 1
        if self._filtered is None or self._t_ns is None or self.tau_ns == 0:
            self._filtered, self._t_ns = a.copy(), int(t_ns)
            return
        dt = max(0, int(t_ns) - self._t_ns)
        alpha = 1.0 - math.exp(-dt / self.tau_ns)
        self._filtered += alpha * (a - self._filtered)
        self._t_ns = max(self._t_ns, int(t_ns))

    @property
    def gravity(self) -> np.ndarray | None:
        """Unit vector down in the camera frame, or None before the first usable sample."""
        if self._filtered is None:
            return None
        n = float(np.linalg.norm(self._filtered))
        if n < 1e-6:
            return None
        return self.rotation @ (-self._filtered / n)
