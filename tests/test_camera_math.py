"""Pure camera maths: device clock mapping, gravity low-pass and mounting, reconnect gaps, depth units."""
import math

import numpy as np
import pytest

from edge.cameras.clock import DeviceClock, synced_capture_ns, timedelta_ns
from edge.cameras.gravity import GravityFilter, gravity_from_mounting
from edge.cameras.reconnect import missed_frames
from edge.cameras.units import depth_mm_to_m

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel


def test_timedelta_ns_is_exact():
    from datetime import timedelta

    assert timedelta_ns(timedelta(days=1, seconds=2, microseconds=3)) == 86_402_000_003_000


def test_device_clock_recovers_offset_from_least_delayed_frame():
    clock = DeviceClock(tick_ns=100_000)  # 0.1 ms ticks
    offset = 5_000_000_000
    delays = [9e6, 3e6, 12e6, 2e6, 7e6]  # transfer delays, ns
    out = []
    for k, d in enumerate(delays):
        ticks = 1000 + 333 * k
        out.append(clock.to_host(ticks, int(ticks * 100_000 + offset + d)))
    truth = [(1000 + 333 * k) * 100_000 + offset for k in range(5)]
    err = [o - t for o, t in zip(out, truth)]
    # the estimate only improves: after the 2 ms frame every error is at most 2 ms (+ drift allowance)
    assert err[0] == 9e6 and err[1] == 3e6 and err[2] <= 3e6 + 10_000 and err[3] == 2e6 and err[4] <= 2e6 + 10_000


def test_device_clock_unwraps_and_detects_restart():
    clock = DeviceClock(tick_ns=100_000, wrap_ticks=2**32)
    host = 10**12
    a = clock.to_host(2**32 - 100, host)
    b = clock.to_host(233, host + 33_300_000)  # wrapped: 333 ticks later
    assert b - a == 33_300_000 and clock.resets == 0
    c = clock.to_host(50, host + 10**9)  # jumped back without wrapping: the device restarted
    assert clock.resets == 1 and c == host + 10**9


def test_device_clock_never_after_receipt():
    clock = DeviceClock()
    assert clock.to_host(1_000, 5_000) == 5_000
    assert clock.to_host(1_010, 4_000) <= 4_000  # a host clock step cannot put capture after receipt


def test_synced_capture_accepts_recent_host_stamps_only():
    assert synced_capture_ns(900, 1000) == 900
    assert synced_capture_ns(1100, 1000) is None  # in the future: not our clock
    assert synced_capture_ns(0, 10 * 10**9) is None  # far in the past: a replay or an unsynced device


def camera_axes_in_world(pitch_deg, roll_deg):
    """Columns x (right), y (down), z (forward) of a camera facing world +x, pitched up, then rolled."""
    p, r = math.radians(pitch_deg), math.radians(roll_deg)
    fwd = np.array([math.cos(p), 0.0, math.sin(p)])  # world z up
    right0 = np.array([0.0, -1.0, 0.0])
    down0 = np.cross(fwd, right0)
    # roll about the optical axis: positive lowers the right side
    right = math.cos(r) * right0 + math.sin(r) * down0
    down = np.cross(fwd, right)
    return np.stack([right, down, fwd], axis=1)


def test_gravity_from_mounting_matches_geometry():
    for pitch in (-30.0, 0.0, 15.0, 40.0):
        for roll in (-10.0, 0.0, 25.0):
            axes = camera_axes_in_world(pitch, roll)
            truth = axes.T @ np.array([0.0, 0.0, -1.0])  # world down in camera coordinates
            assert np.allclose(gravity_from_mounting(pitch, roll), truth, atol=1e-12)
    assert np.allclose(gravity_from_mounting(0.0, 0.0), [0, 1, 0])
    assert gravity_from_mounting(20.0, 0.0)[2] < 0  # looking up: gravity points behind the image plane


def test_gravity_filter_low_passes_and_rotates():
    r = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    gf = GravityFilter(tau_s=0.5, rotation=r)
    assert gf.gravity is None
    rest = np.array([-9.81, 0.0, 0.0])  # up is IMU -x = camera -y
    for k in range(200):  # 2 s at 100 Hz at rest
        gf.update(rest, k * 10_000_000)
    assert np.allclose(gf.gravity, [0, 1, 0])
    # a 0.1 s jolt sideways barely moves the estimate; alpha = 1 - exp(-dt/tau)
    for k in range(200, 210):
        gf.update(rest + np.array([0.0, 0.0, 20.0]), k * 10_000_000)
    g = gf.gravity
    expected_z_force = 20.0 * (1 - math.exp(-0.1 / 0.5))
    assert np.allclose(np.linalg.norm(g), 1.0)
    angle = math.degrees(math.acos(np.clip(g @ [0, 1, 0], -1, 1)))
    assert angle == pytest.approx(math.degrees(math.atan2(expected_z_force, 9.81)), abs=0.3)
    assert angle < 25


def test_gravity_filter_rejects_a_non_rotation():
    with pytest.raises(ValueError, match="rotation"):
        GravityFilter(rotation=np.diag([1.0, 1.0, 2.0]))


def test_missed_frames():
    assert missed_frames(1_000_000_000, 30.0) == 29  # 1 s gap between two delivered frames
    assert missed_frames(33_000_000, 30.0) == 0
    assert missed_frames(0, 30.0) == 0


def test_depth_mm_to_m():
    mm = np.array([[0, 499, 500], [4500, 8001, 65535]], np.uint16)
    m = depth_mm_to_m(mm, 0.5, 8.0)
    assert m.dtype == np.float32
    assert np.isnan(m[0, 0]) and np.isnan(m[0, 1]) and m[0, 2] == np.float32(0.5) and m[1, 0] == np.float32(4.5)
    assert np.isnan(m[1, 1]) and np.isnan(m[1, 2])
    f = depth_mm_to_m(np.array([[np.inf, np.nan, 1234.0]], np.float32))
    assert np.isnan(f[0, 0]) and np.isnan(f[0, 1]) and f[0, 2] == pytest.approx(1.234)
    with pytest.raises(ValueError, match="uint16 or float32"):
        depth_mm_to_m(np.zeros((2, 2), np.int32))
