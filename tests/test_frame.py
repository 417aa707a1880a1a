import numpy as np
import pytest

from edge.frame import Frame, FrameError, Intrinsics

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel


def test_source_arrays_are_read_only(frame_factory):
    f = frame_factory()
    for a in (f.rgb, f.depth, f.gt_labels, f.gravity):
        with pytest.raises(ValueError):
            a[(0,) * a.ndim] = 1


def test_derive_keeps_header_and_copies_marks(frame_factory):
    f = frame_factory(seq=7)
    f.marks["src"] = (1, 2)
    hha = np.zeros(f.shape + (3,), np.uint8)
    g = f.derive(hha=hha, flags={"x"})
    assert (g.seq, g.t_capture_ns, g.t_wall_ns, g.intrinsics) == (7, f.t_capture_ns, f.t_wall_ns, f.intrinsics)
    assert g.hha is not None and not g.hha.flags.writeable
    assert f.hha is None  # the original is untouched
    g.marks["hha"] = (3, 4)
    assert "hha" not in f.marks
    assert g.flags == {"x"}


def test_derive_refuses_source_fields_and_wrong_shapes(frame_factory):
    f = frame_factory()
    with pytest.raises(FrameError, match="rgb"):
        f.derive(rgb=f.rgb)
    with pytest.raises(FrameError, match="hha: expected an array of 48x64"):
        f.derive(hha=np.zeros((10, 10, 3), np.uint8))


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(rgb=np.zeros((48, 64, 3), np.float32)), "rgb: expected uint8 HxWx3, got float32"),
        (dict(depth=np.zeros((48, 64), np.uint16)), "depth: expected float32 HxW metres, got uint16"),
        (dict(depth=np.zeros((40, 64), np.float32)), "depth: expected 48x64"),
        (dict(gravity=(0, 0, 0)), "gravity"),
        (dict(pose=np.eye(3)), "pose: expected a 4x4"),
    ],
)
def test_bad_source_arrays_are_clear_errors(small_intrinsics, kw, msg):
    base = dict(seq=0, source_id="t", intrinsics=small_intrinsics, rgb=np.zeros((48, 64, 3), np.uint8),
                depth=np.zeros((48, 64), np.float32))
    base.update(kw)
    with pytest.raises(FrameError, match=msg):
        Frame.create(**base)


def test_the_frame_and_the_depth_math_word_a_bad_input_alike(small_intrinsics):
    from edge.depth import shared

    base = dict(seq=0, source_id="t", intrinsics=small_intrinsics, rgb=np.zeros((48, 64, 3), np.uint8),
                depth=np.zeros((48, 64), np.float32))
    messages = []
    for bad in [dict(gravity=(0, 0, 0)), dict(gravity=(1, np.nan, 0)), dict(depth=np.zeros((48, 64), np.uint16))]:
        with pytest.raises(FrameError) as frame_err:
            Frame.create(**dict(base, **bad))
        with pytest.raises(FrameError) as depth_err:
            if "gravity" in bad:
                shared.check_gravity(bad["gravity"])
            else:
                shared.check_depth(bad["depth"], small_intrinsics)
        assert str(frame_err.value) == str(depth_err.value)
        messages.append(str(frame_err.value))
    assert messages[0] == "gravity: expected a non-zero 3-vector in the camera frame, got (0, 0, 0)"
    assert messages[2] == ("depth: expected float32 HxW metres, got uint16 array of shape (48, 64) "
                           "(integer sensor units? divide by the depth scale first)")
    # the frame carries float32 only; the depth math also takes float64
    with pytest.raises(FrameError, match="got float64"):
        Frame.create(**dict(base, depth=np.zeros((48, 64), np.float64)))
    assert shared.check_depth(np.ones((48, 64)), small_intrinsics).dtype == np.float64
    with pytest.raises(FrameError, match=r"depth: expected 48x64 \(HxW\) to match the intrinsics, got 40x64"):
        shared.check_depth(np.ones((40, 64), np.float32), small_intrinsics)


def test_gravity_is_normalised(frame_factory, small_intrinsics):
    f = Frame.create(seq=0, source_id="t", intrinsics=small_intrinsics, rgb=np.zeros((48, 64, 3), np.uint8),
                     depth=np.zeros((48, 64), np.float32), gravity=(0, 2, 0))
    assert f.gravity.tolist() == [0.0, 1.0, 0.0]


def test_intrinsics_pixel_origin_and_scaling():
    i = Intrinsics.from_dict({"fx": 500, "fy": 500, "cx": 320.5, "cy": 240.5, "width": 640, "height": 480, "pixel_origin": 1})
    assert (i.cx, i.cy) == (319.5, 239.5)
    s = i.scaled(320, 240)
    assert (s.fx, s.cx, s.cy, s.width) == (250, 159.5, 119.5, 320)
    with pytest.raises(FrameError, match="missing key"):
        Intrinsics.from_dict({"fx": 1})
