"""The fast paths of HHA and cleanup agree with the exact / plain ones to stated tolerances.

- float32 path (normalized, ha) vs the exact float64 path: uint8 outputs within 1 level on every
  pixel and identical on >= 99.9 %; angle in degrees within 0.1 on well-supported pixels (7x7 window
  with 0 or >= 11 valid samples, where the fit is well-conditioned); heights within 0.01 cm.
- float32 subsampled gravity estimate: within 0.3 degrees of the exact estimate, within 1 of the truth.
- gupta is untouched by the float32 path and its uint8 rounding is MATLAB's (half away from zero).
"""
import math

import cv2
import numpy as np
import pytest

from edge.depth import hha_float32 as F
from edge.depth.hha import compute_hha, estimate_gravity, hha
from edge.depth.hha_float64 import geometry, round_half_away_u8
from edge.frame import Intrinsics
from edge.synthetic import camera_pose, gravity_in_camera, render

# its figures or timing windows hold only with nothing beside it: `make test` runs it alone
pytestmark = pytest.mark.alone


def scene(pitch_deg=15, w=160, h=120):
    f = (w / 2) / math.tan(math.radians(35))
    intr = Intrinsics(f, f, (w - 1) / 2, (h - 1) / 2, w, h)
    pose = camera_pose(4.0, 0.7, 1.6, pitch=math.radians(pitch_deg))
    _, depth, _ = render(intr, pose)
    return intr, depth.astype(np.float32), gravity_in_camera(pose), pose


def well_supported(valid):
    cnt = cv2.boxFilter(valid.astype(np.float32), -1, (7, 7), normalize=False, borderType=cv2.BORDER_CONSTANT)
    return (cnt == 0) | (cnt >= 11)


@pytest.mark.parametrize("pitch_deg", [10, 20])
@pytest.mark.parametrize("with_mask", [False, True])
def test_float32_encodings_agree_with_exact_path(pitch_deg, with_mask):
    intr, depth, g, _ = scene(pitch_deg)
    missing = np.random.default_rng(pitch_deg).random(depth.shape) < 0.03 if with_mask else None
    assert np.isnan(depth).mean() > 0.1  # sky: plenty of partial windows at the silhouettes
    for enc in ("normalized", "ha"):
        fast = hha(depth, intr, encoding=enc, gravity=g, camera_height=1.6, missing=missing).astype(int)
        exact = hha(depth, intr, encoding=enc, gravity=g, camera_height=1.6, missing=missing, exact=True).astype(int)
        assert fast.shape == exact.shape
        diff = np.abs(fast - exact)
        assert diff.max() <= 1, enc
        assert (diff == 0).mean() >= 0.999, enc
        # invalid (and missing) pixels are 0 in both
        invalid = ~np.isfinite(depth) if missing is None else ~np.isfinite(depth) | missing
        assert not fast[invalid].any() and fast[~invalid].min() >= 1


def test_float32_angle_and_height_in_physical_units():
    intr, depth, g, _ = scene(15)
    filled = np.isfinite(depth) & (depth > 0)
    valid = filled & (np.random.default_rng(1).random(depth.shape) >= 0.03)
    geo = geometry(depth, intr, gravity=g, missing=~valid & filled)
    ang = F.angle_deg_f32(depth, valid, filled, intr, g)
    well = well_supported(valid)
    assert well.mean() > 0.95
    assert np.abs(ang - geo.angle_deg)[well].max() < 0.1
    # windows without any sample: 180 degrees, as the exact path (and MATLAB) give
    empty = cv2.boxFilter(valid.astype(np.float32), -1, (7, 7), normalize=False, borderType=cv2.BORDER_CONSTANT) == 0
    assert empty.sum() > 1000 and np.all(ang[empty] == 180.0) and np.all(geo.angle_deg[empty] == 180.0)
    # height above the lowest point (the reference's rule) and above the ground
    h_low, floor = F.height_cm_f32(depth, intr, g, None, filled)
    assert floor == pytest.approx(geo.floor_cm, abs=1e-3)
    assert np.abs(h_low - geo.height_cm)[filled].max() < 0.01
    h_cam, none = F.height_cm_f32(depth, intr, g, 1.6, filled)
    geo_cam = geometry(depth, intr, gravity=g, camera_height=1.6)
    assert none is None and np.abs(h_cam - geo_cam.height_cm)[filled].max() < 0.01


@pytest.mark.parametrize("pitch_deg,w,h", [(10, 160, 120), (20, 160, 120), (15, 320, 240)])
def test_float32_gravity_estimate_close_to_exact_and_truth(pitch_deg, w, h):
    intr, depth, g_true, _ = scene(pitch_deg, w, h)
    valid = np.isfinite(depth) & (depth > 0)
    assert F.gravity_stride(w) == w // 160  # subsampled 2x at 320 px
    g_fast = F.estimate_gravity_f32(depth, valid, intr, 500)
    g_exact = estimate_gravity(depth, intr)
    assert math.degrees(math.acos(min(1.0, float(g_fast @ g_exact)))) < 0.3
    assert math.degrees(math.acos(min(1.0, float(g_fast @ g_true)))) < 1.0
    # and the normalized encoding without a given gravity uses it and says so
    res = compute_hha(depth, intr, encoding="normalized")
    assert res.gravity_estimated and np.allclose(res.gravity, g_fast)


def test_float32_path_bad_input_and_all_invalid():
    intr, depth, g, _ = scene(15, 64, 48)
    res = compute_hha(np.full(intr.shape, np.nan, np.float32), intr, encoding="normalized", gravity=g)
    assert res.all_invalid and res.image.shape == (48, 64, 3) and not res.image.any()
    from edge.depth.gravity import GravityEstimateError

    sparse = np.full(intr.shape, np.nan, np.float32)
    sparse[20:22, 20:30] = 3.0
    with pytest.raises(GravityEstimateError):
        compute_hha(sparse, intr, encoding="ha")
    from edge.frame import FrameError

    with pytest.raises(FrameError, match="millimetres"):
        hha(depth * 1000, intr, encoding="normalized", gravity=g)


def test_round_half_away_matches_a_plain_implementation():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-300, 600, 20000), np.arange(-10, 300, 0.5),
                        [np.nan, np.inf, -np.inf, 0.49999999999999994, -0.5, 62.5, 254.5, 255.5, 1e300, -1e300]])
    x = x.reshape(1, -1)
    with np.errstate(invalid="ignore"):
        y = np.array([float(math.copysign(math.floor(abs(v) + 0.5), v)) if math.isfinite(v) and abs(v) < 1e9
                      else v for v in x[0]])  # plain half-away rounding, value by value
        y[np.abs(x[0] - np.trunc(x[0])) < 0.5] = np.trunc(x[0])[np.abs(x[0] - np.trunc(x[0])) < 0.5]
        expect = np.clip(np.nan_to_num(y, nan=0.0), 0, 255).astype(np.uint8)[None, :]
    got = round_half_away_u8(x)
    assert np.array_equal(got, expect)
    tail = got[0, -10:].tolist()  # nan, inf, -inf, 0.4999..., -0.5, 62.5, 254.5, 255.5, 1e300, -1e300
    assert tail == [0, 255, 0, 0, 0, 63, 255, 255, 255, 0]  # 62.5 -> 63 as MATLAB (rint gives 62)


def test_invalidate_with_zero_minimum_still_rejects_zero_and_negatives():
    from edge.depth.cleanup import invalidate

    d = np.array([[0.0, -0.0, -1.0, 1e-30, 0.5, 20.0, 20.5, np.nan, np.inf]], np.float32)
    out = invalidate(d, 0.0, 20.0)
    assert np.array_equal(np.isnan(out), [[True, True, True, False, False, False, True, True, True]])


@pytest.mark.slow
def test_bench_hha_and_cleanup_report_fields_and_agreement():
    import json

    from conftest import arborseg

    p = arborseg("bench", "hha", "--size", "128x96", "--repeat", 2, "--baseline-repeat", 1, "--json", check=True)
    r = json.loads(p.stdout)
    for key in ("median_ms", "p99_ms", "fps", "cpu_median_ms", "normalized_given_median_ms",
                "normalized_given_cpu_median_ms", "baseline_given_median_ms", "speedup_given_vs_baseline"):
        assert r[key] > 0, key
    assert r["name"] == "hha" and r["size"] == "128x96" and len(r["load_average"]) == 3
    assert r["agreement_with_baseline"] > 0.95
    p = arborseg("bench", "cleanup", "--size", "96x72", "--repeat", 3, "--json", check=True)
    r = json.loads(p.stdout)
    assert r["name"] == "cleanup" and r["cpu_median_ms"] > 0 and r["agreement_with_baseline"] == 1.0
