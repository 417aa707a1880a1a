"""Kinect v2 noise model (edge.depth.kinect_noise): pure numpy, no runner."""
import math

import numpy as np
import pytest

from edge.depth.kinect_noise import (KinectNoiseConfig, axial_sigma_m, incidence_cos, kinect_noise,
                                     lateral_sigma_px)
from edge.frame import Intrinsics

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

INTR = Intrinsics(fx=182.75, fy=182.75, cx=127.5, cy=105.5, width=256, height=212)
AXIAL_ONLY = KinectNoiseConfig(axial=True, lateral=False, edges=False, grazing=False, range_limits=False)


def fankhauser_mm(z, theta):
    return 1.5 - 0.5 * z + 0.3 * z ** 2 + 0.1 * z ** 1.5 * theta ** 2 / (math.pi / 2 - theta) ** 2


def test_axial_sigma_formula_values():
    # hand-computed from the published coefficients: 1.3 mm at 1 m, 4.3 mm at 4 m (theta = 0)
    assert axial_sigma_m(1.0) == pytest.approx(1.3e-3)
    assert axial_sigma_m(4.0) == pytest.approx(4.3e-3)
    th = math.radians(70)
    assert axial_sigma_m(2.0, th) == pytest.approx(fankhauser_mm(2.0, th) * 1e-3)
    assert axial_sigma_m(2.0, th) * 1e3 == pytest.approx(5.16, abs=0.01)


@pytest.mark.parametrize("z", [1.0, 4.0])
def test_measured_sigma_on_a_plane_matches_formula(z):
    depth = np.full(INTR.shape, z, np.float32)
    noisy = kinect_noise(depth, INTR, np.random.default_rng(7), config=AXIAL_ONLY, cos_theta=np.ones(INTR.shape))
    err = (noisy.astype(np.float64) - z)
    assert abs(err.mean()) < 0.1 * fankhauser_mm(z, 0) * 1e-3
    assert err.std() == pytest.approx(fankhauser_mm(z, 0.0) * 1e-3, rel=0.10)


def test_measured_sigma_grows_with_incidence_angle():
    z, th = 2.0, math.radians(60)
    depth = np.full(INTR.shape, z, np.float32)
    cos = np.full(INTR.shape, math.cos(th))
    noisy = kinect_noise(depth, INTR, np.random.default_rng(1), config=AXIAL_ONLY, cos_theta=cos)
    assert (noisy - z).std() == pytest.approx(fankhauser_mm(z, th) * 1e-3, rel=0.10)


def test_deterministic_per_seed_and_seed_matters():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.6, 4.0, INTR.shape).astype(np.float32)
    a = kinect_noise(depth, INTR, np.random.default_rng(5))
    b = kinect_noise(depth, INTR, np.random.default_rng(5))
    c = kinect_noise(depth, INTR, np.random.default_rng(6))
    assert a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(np.nan_to_num(a), np.nan_to_num(c))


def test_each_effect_switches_off():
    depth = np.full(INTR.shape, 2.0, np.float32)
    off = KinectNoiseConfig(axial=False, lateral=False, edges=False, grazing=False, range_limits=False)
    out = kinect_noise(depth, INTR, np.random.default_rng(0), config=off)
    np.testing.assert_array_equal(out, depth)


def test_range_limits_drop_far_and_near():
    depth = np.full(INTR.shape, 2.0, np.float32)
    depth[:, :50] = 6.0  # beyond 4.5 m
    depth[:, -20:] = 0.3  # nearer than 0.5 m
    cfg = KinectNoiseConfig(axial=False, lateral=False, edges=False, grazing=False, range_limits=True)
    out = kinect_noise(depth, INTR, np.random.default_rng(0), config=cfg)
    assert np.isnan(out[:, :50]).all() and np.isnan(out[:, -20:]).all()
    assert np.isfinite(out[:, 60:-30]).all()


def test_grazing_angles_are_dropped():
    depth = np.full(INTR.shape, 2.0, np.float32)
    cos = np.ones(INTR.shape)
    cos[:100] = math.cos(math.radians(85))
    cfg = KinectNoiseConfig(axial=False, lateral=False, edges=False, grazing=True, range_limits=False)
    out = kinect_noise(depth, INTR, np.random.default_rng(0), config=cfg, cos_theta=cos)
    assert np.isnan(out[:100]).all() and np.isfinite(out[100:]).all()


def test_depth_edges_lose_pixels_behind_a_near_object():
    # a near post (1 m) in front of a wall (3 m): IR shadow and flying pixels only along its sides
    depth = np.full(INTR.shape, 3.0, np.float32)
    depth[:, 100:110] = 1.0
    cfg = KinectNoiseConfig(axial=False, lateral=False, edges=True, grazing=False, range_limits=False,
                            shadow_drop_p=1.0, flying_p=1.0)
    out = kinect_noise(depth, INTR, np.random.default_rng(0), config=cfg)
    lost = np.isnan(out)
    # shadow on the wall right of the post: width = baseline * fx * (1/1 - 1/3) = 2.4 px -> 2 columns
    assert lost[:, 110:112].all()
    assert not lost[:, :99].any() and not lost[:, 114:].any()
    # flying pixels on the post's border take depths between post and wall
    border = out[:, 100]
    assert ((border > 1.0) & (border < 3.0)).all()
    np.testing.assert_array_equal(out[:, 102:108], 1.0)


def test_lateral_noise_scales_with_depth():
    assert lateral_sigma_px(1.0, 365.0) == pytest.approx(1.6e-3 * 365.0)
    assert lateral_sigma_px(4.0, 365.0) == pytest.approx(lateral_sigma_px(1.0, 365.0) / 4)
    # a vertical step edge gets jagged: some pixels take the other side's depth
    depth = np.full(INTR.shape, 0.6, np.float32)
    depth[:, 128:] = 0.9
    cfg = KinectNoiseConfig(axial=False, lateral=True, edges=False, grazing=False, range_limits=False,
                            lateral_sigma_mm=3.0)
    out = kinect_noise(depth, INTR, np.random.default_rng(0), config=cfg)
    changed = out != depth
    assert changed[:, 126:130].any()
    assert not changed[:, :120].any() and not changed[:, 136:].any()


def test_incidence_cos_of_a_tilted_plane():
    # plane z = 2 + 0.5 * x (camera frame): normal (-0.5, 0, 1) / |.|; the central ray is (0, 0, 1)
    u = (np.arange(INTR.width) - INTR.cx) / INTR.fx
    z = 2.0 / (1 - 0.5 * u)
    depth = np.broadcast_to(z[None, :], INTR.shape).astype(np.float32)
    c = incidence_cos(depth, INTR)
    for v, uu in ((106, 128), (30, 40), (180, 220)):
        ray = np.array([(uu - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, 1.0])
        expect = abs(ray @ np.array([-0.5, 0.0, 1.0])) / np.linalg.norm(ray) / math.sqrt(1.25)
        assert c[v, uu] == pytest.approx(expect, rel=1e-3)


def test_bad_shape_names_expected():
    with pytest.raises(ValueError, match="212x256"):
        kinect_noise(np.zeros((10, 10), np.float32), INTR, np.random.default_rng(0))
