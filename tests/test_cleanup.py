"""Depth cleanup steps, their switches, registration, the stage, and bad input."""
import numpy as np
import pytest

from edge.depth.cleanup import (CleanupConfig, clean_depth, fill_small_holes, invalidate, median_filter,
                                register_depth, remove_flying_pixels)
from edge.depth.reference.cleanup import clean_depth_baseline
from edge.frame import FrameError, Intrinsics

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel


def flat(v=3.0, shape=(40, 50)):
    return np.full(shape, v, np.float32)


def test_invalid_values_become_nan():
    d = np.array([[0.0, np.nan, np.inf, 0.1, 1.0, 25.0, -2.0, 19.9]], np.float32)
    out = invalidate(d, 0.2, 20.0)
    assert np.array_equal(np.isnan(out), [[True, True, True, True, False, True, True, False]])
    assert out[0, 4] == 1.0 and out[0, 7] == np.float32(19.9)


def test_flying_pixel_between_twig_and_background_is_removed_twig_kept():
    d = flat(8.0)
    d[:, 20] = 2.0  # a one-pixel-wide vertical twig in front of a far background
    d[:, 21] = 5.0  # a mixed pixel between the twig (2 m) and the background (8 m)
    out = remove_flying_pixels(d, 0.05, 0.03)
    assert np.isnan(out[:, 21]).all()
    assert (out[:, 20] == 2.0).all() and (out[:, 19] == 8.0).all() and (out[:, 22] == 8.0).all()
    assert np.isnan(out).sum() == 40


def test_median_fills_a_small_hole_and_removes_a_speck():
    d = flat(3.0)
    d[10, 10] = np.nan
    d[20, 30] = 6.0
    out = median_filter(d, 5)
    assert out[10, 10] == 3.0 and out[20, 30] == 3.0
    big = flat(3.0)
    big[5:20, 5:20] = np.nan  # more than half of any window inside it is invalid: stays a hole
    assert np.isnan(median_filter(big, 5)[12, 12])
    d7 = flat(3.0)
    d7[:, 25:] = 4.0
    d7[10, 10] = 9.0
    m7 = median_filter(d7, 7)
    assert m7[10, 10] == 3.0 and m7[10, 24] == 3.0 and m7[10, 25] == 4.0  # the edge stays put


def test_hole_fill_respects_size_and_edges():
    d = flat(3.0)
    d[10:12, 10:12] = np.nan  # 4 px
    d[25:35, 25:35] = np.nan  # 100 px
    out = fill_small_holes(d, max_px=16, radius=3, rel=0.05)
    assert np.allclose(out[10:12, 10:12], 3.0)
    assert np.isnan(out[25:35, 25:35]).all()
    e = flat(3.0)
    e[:, 20:] = 6.0
    e[10, 19:21] = np.nan  # a hole on a depth edge: not filled
    assert np.isnan(fill_small_holes(e, 16, 3, 0.05)[10, 19:21]).all()


def test_each_step_can_be_switched_off():
    d = flat(3.0)
    d[10, 10] = np.nan
    d[20, 30] = 6.0
    off = CleanupConfig(flying=False, median_size=0, hole_max_px=0)
    out = clean_depth(d, off)
    assert np.isnan(out[10, 10]) and out[20, 30] == 6.0
    assert clean_depth(d, CleanupConfig(flying=False, median_size=0))[10, 10] == 3.0
    assert clean_depth(d, CleanupConfig(flying=False, hole_max_px=0))[20, 30] == 3.0


def test_fast_equals_straightforward_baseline():
    rng = np.random.default_rng(3)
    d = (3 + rng.normal(0, 0.01, (60, 80))).astype(np.float32)
    d[:, 40:] += 4
    d[rng.random(d.shape) < 0.05] = np.nan
    d[:, 39] = 5.0
    for cfg in (CleanupConfig(), CleanupConfig(median_size=3), CleanupConfig(median_size=7, hole_max_px=0)):
        a, b = clean_depth(d, cfg), clean_depth_baseline(d, cfg)
        assert np.array_equal(np.isnan(a), np.isnan(b))
        assert np.allclose(a[~np.isnan(a)], b[~np.isnan(b)], rtol=0, atol=1e-6)


def test_hole_fill_equals_whole_frame_filters():
    from edge.depth.reference.cleanup import fill_small_holes_baseline

    rng = np.random.default_rng(7)
    d = (2 + rng.normal(0, 0.01, (70, 90))).astype(np.float32)
    d[:, 45:] += 3  # an edge: holes across it stay holes
    d[rng.random(d.shape) < 0.08] = np.nan  # specks, at the border too
    d[30:33, 10:14] = np.nan  # 12 px: filled
    d[50:56, 60:66] = np.nan  # 36 px: too big
    d[10:13, 44:47] = np.nan  # across the edge
    for max_px, radius, rel in ((16, 3, 0.05), (4, 1, 0.05), (40, 2, 2.0)):
        a, b = fill_small_holes(d, max_px, radius, rel), fill_small_holes_baseline(d, max_px, radius, rel)
        assert np.array_equal(np.isnan(a), np.isnan(b))
        assert np.array_equal(a[~np.isnan(a)], b[~np.isnan(b)])
        assert np.isnan(a).sum() < np.isnan(d).sum()  # something was filled
    out = fill_small_holes(d, 16, 3, 0.05)
    assert np.isfinite(out[30:33, 10:14]).all() and np.isnan(out[50:56, 60:66]).all()
    assert np.isnan(out[11, 45])


def test_registration_identity_and_shift():
    intr = Intrinsics(100.0, 100.0, 24.5, 19.5, 50, 40)
    d = flat(2.0)
    d[5, 5] = np.nan
    same = register_depth(d, intr, intr, np.eye(4))
    assert np.array_equal(np.isnan(same), np.isnan(d)) and np.allclose(same[~np.isnan(d)], 2.0)
    t = np.eye(4)
    t[0, 3] = -0.1  # colour camera 10 cm to the right: points move 100 * 0.1 / 2 = 5 px left
    out = register_depth(d, intr, intr, t)
    assert np.isnan(out[:, 45:]).all() and np.allclose(out[:, :44][~np.isnan(out[:, :44])], 2.0)
    assert np.isnan(out[5, 0]) and out[5, 1] == 2.0  # the hole moved 5 px left
    # occlusion: a nearer point wins where two land on one colour pixel
    d2 = flat(4.0)
    d2[:, 10:14] = 2.0
    occ = register_depth(d2, intr, intr, t)
    assert (occ[:, 5:9] == 2.0).all()


def test_bad_input_is_a_clear_error():
    with pytest.raises(FrameError, match="expected float32 HxW metres, got uint16"):
        clean_depth(np.zeros((4, 4), np.uint16))
    with pytest.raises(FrameError, match="4x4 rigid"):
        register_depth(flat(), Intrinsics(1, 1, 0, 0, 50, 40), Intrinsics(1, 1, 0, 0, 50, 40), np.eye(3))
    with pytest.raises(ValueError, match="median_size"):
        CleanupConfig(median_size=4).validate()


def test_stage_writes_depth_clean():
    from edge.frame import Frame
    from edge.stage import StageContext
    from edge.stages.cleanup import CleanupStage

    intr = Intrinsics(100.0, 100.0, 24.5, 19.5, 50, 40)
    d = flat(3.0)
    d[10, 10] = 0.0
    f = Frame.create(seq=0, source_id="t", intrinsics=intr, rgb=np.zeros((40, 50, 3), np.uint8),
                     depth=np.where(d > 0, d, np.nan).astype(np.float32))
    s = CleanupStage(CleanupConfig())
    s.open(StageContext("cleanup"))
    out = s.process(f)
    assert out.depth_clean.dtype == np.float32 and out.depth_clean[10, 10] == 3.0 and np.isnan(out.depth[10, 10])
