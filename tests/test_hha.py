"""HHA: conformance with the reference frames, geometry with known answers, bad input, stage, CLI."""
import json
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from conftest import ROOT, arborseg
from edge.depth.gravity import gravity_from_normals
from edge.depth.reference.gravity import gravity_from_normals_reference
from edge.depth.hha import HhaRanges, compute_hha, estimate_gravity, hha
from edge.frame import Frame, FrameError, Intrinsics
from edge.synthetic import Cylinder, camera_pose, gravity_in_camera, render

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

REF = ROOT / "tests" / "data" / "hha_reference"


def ref_intrinsics(w, h):
    d = dict(json.loads((REF / "intrinsics.json").read_text())["nyu_640x480"], width=w, height=h)
    return Intrinsics.from_dict(d)  # pixel_origin 1 -> 0-based cx - 1, cy - 1


def load_ref(folder, scale, ref_name):
    d = cv2.imread(str(REF / folder / "depth.png"), cv2.IMREAD_UNCHANGED)
    raw = cv2.imread(str(REF / folder / "raw_depth.png"), cv2.IMREAD_UNCHANGED)
    ref = cv2.cvtColor(cv2.imread(str(REF / folder / ref_name), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert d.dtype == np.uint16 and raw.dtype == np.uint16
    return d.astype(np.float64) / scale, raw, ref, ref_intrinsics(d.shape[1], d.shape[0])


def test_reference_640x480_without_mask_is_identical():
    depth, _, ref, intr = load_ref("nyu_640x480", 10000.0, "hha_reference_nomask.png")
    out = hha(depth, intr, encoding="gupta")
    assert out.shape == ref.shape == (480, 640, 3)
    for c in range(3):
        assert np.array_equal(out[..., c], ref[..., c]), f"channel {'RGB'[c]}: {np.mean(out[..., c] != ref[..., c]):.5f} differ"


def test_reference_560x425_with_mask_within_tolerance():
    depth, raw, ref, intr = load_ref("nyu_560x425", 1000.0, "hha_reference.png")
    res = compute_hha(depth, intr, encoding="gupta", missing=raw == 0)
    out = res.image.astype(int)
    assert np.array_equal(out[..., 0], ref[..., 0])
    assert np.abs(out[..., 1] - ref[..., 1]).max() <= 1
    angle_ok = np.abs(out[..., 2] - ref[..., 2]) <= 2
    assert angle_ok.mean() >= 0.997
    # the misses are where the 7x7 window holds only 1..10 valid samples (ill-conditioned fits)
    cnt = cv2.boxFilter((raw > 0).astype(np.float32), -1, (7, 7), normalize=False, borderType=cv2.BORDER_CONSTANT)
    well = (cnt == 0) | (cnt >= 11)
    assert angle_ok[well].all()
    # the sanity values of the notes: about 2.4 degrees of tilt
    assert 1.5 < math.degrees(math.acos(res.gravity[1])) < 3.0


@pytest.mark.slow
def test_cli_single_frame_writes_rgb_png_matching_reference(tmp_path):
    out = tmp_path / "hha.png"
    p = arborseg("hha", REF / "nyu_640x480" / "depth.png", "--depth-scale", 10000, "--intrinsics",
                 REF / "intrinsics.json", "--out", out, check=True)
    assert p.returncode == 0
    got = cv2.imread(str(out), cv2.IMREAD_COLOR)  # BGR on disk order -> angle first
    ref = cv2.imread(str(REF / "nyu_640x480" / "hha_reference_nomask.png"), cv2.IMREAD_COLOR)
    assert np.array_equal(got, ref)


# -- geometry on analytic scenes ---------------------------------------------------------------------

def small_intr(w=96, h=72, hfov=70.0):
    f = (w / 2) / math.tan(math.radians(hfov) / 2)
    return Intrinsics(f, f, (w - 1) / 2, (h - 1) / 2, w, h)


def plane_depth(intr, pose, wall_x=None):
    """Exact camera-z of the floor z = 0 and an optional wall x = wall_x (world), NaN elsewhere."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    dirs = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)], -1) @ pose[:3, :3].T
    o = pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dirs[..., 2] < 0, -o[2] / dirs[..., 2], np.inf)
        if wall_x is not None:
            tw = (wall_x - o[0]) / dirs[..., 0]
            t = np.minimum(t, np.where(tw > 0, tw, np.inf))
    t[t > 30] = np.inf
    pts = o + dirs * np.where(np.isfinite(t), t, 0)[..., None]
    return np.where(np.isfinite(t), t, np.nan).astype(np.float32), pts


def interior(mask, r=3):
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    return cv2.erode(mask.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def test_floor_plane_gives_angle_38_and_height_0():
    intr = small_intr()
    pose = camera_pose(5.0, 0.0, 1.5, pitch=math.radians(35))  # looking down at the floor (positive pitch tilts the view down)
    depth, _ = plane_depth(intr, pose)
    out = hha(depth, intr, encoding="gupta")  # gravity estimated from the floor alone
    floor = interior(np.isfinite(depth))
    assert floor.sum() > 1000
    assert np.all(out[..., 2][floor] == 38)
    assert np.all(out[..., 1][floor] == 0)


def test_vertical_wall_gives_angle_128_and_heights_exact_in_cm():
    intr = small_intr()
    pose = camera_pose(3.0, 0.0, 1.2, pitch=math.radians(-10))  # at x = 3 looking towards -x
    depth, pts = plane_depth(intr, pose, wall_x=0.5)
    g = gravity_in_camera(pose)
    out = hha(depth, intr, encoding="gupta", gravity=g, camera_height=1.2)
    wall = interior(np.isfinite(depth) & (np.abs(pts[..., 0] - 0.5) < 1e-6))
    assert wall.sum() > 1000
    assert np.all(out[..., 2][wall] == 128)
    true_cm = pts[..., 2] * 100
    sel = np.isfinite(depth) & (true_cm < 254) & (np.abs(true_cm % 1 - 0.5) > 0.01)
    assert sel.sum() > 2000
    assert np.array_equal(out[..., 1][sel], np.floor(true_cm[sel] + 0.5).astype(np.uint8))


@pytest.mark.parametrize("pitch_deg", [10, 15, 20])
def test_pitched_camera_gravity_estimated_within_1_degree(pitch_deg):
    intr = small_intr(160, 120)
    pose = camera_pose(4.0, 0.7, 1.6, pitch=math.radians(pitch_deg))
    _, depth, _ = render(intr, pose)
    g = estimate_gravity(depth, intr)
    gt = gravity_in_camera(pose)
    assert math.degrees(math.acos(min(1.0, float(g @ gt)))) < 1.0
    # and the camera's own "down" is off by the pitch, so the estimate did work
    assert math.degrees(math.acos(gt[1])) == pytest.approx(pitch_deg, abs=0.01)


def test_fast_gravity_matches_the_plain_reference_scheme():
    intr = small_intr(160, 120)
    _, depth, _ = render(intr, camera_pose(4.0, 0.7, 1.6, pitch=math.radians(15)))
    from edge.depth.normals import plane_normals

    z = np.nan_to_num(depth.astype(np.float64)) * 100
    n = plane_normals(z, z > 0, intr, 10).reshape(-1, 3)
    n = n[~np.isnan(n[:, 0])].T
    assert np.allclose(gravity_from_normals(n), gravity_from_normals_reference(n), atol=1e-12)


def test_fast_path_matches_straightforward_baseline():
    from edge.depth.reference.hha import hha_gupta_baseline

    intr = small_intr(128, 96)
    pose = camera_pose(3.5, 1.1, 1.4, pitch=math.radians(12))
    _, depth, _ = render(intr, pose)
    g = gravity_in_camera(pose)
    a = hha(depth, intr, encoding="gupta", gravity=g).astype(int)
    b = hha_gupta_baseline(depth, intr, gravity=g).astype(int)
    assert np.array_equal(a[..., :2], b[..., :2])
    # angles agree wherever the 7x7 fit is well-posed (0 or >= 11 samples; with 1-10 the fit is
    # ill-conditioned and any two implementations disagree)
    cnt = cv2.boxFilter(np.isfinite(depth).astype(np.float32), -1, (7, 7), normalize=False,
                        borderType=cv2.BORDER_CONSTANT)
    well = (cnt == 0) | (cnt >= 11)
    assert np.abs(a[..., 2] - b[..., 2])[well].max() <= 1
    assert np.mean(a[..., 2][well] == b[..., 2][well]) > 0.995


def test_normalized_and_ha_encodings():
    intr = small_intr()
    pose = camera_pose(3.0, 0.0, 1.2, pitch=math.radians(-10))
    depth, pts = plane_depth(intr, pose, wall_x=0.5)
    depth[:5, :5] = np.nan
    rng = HhaRanges(depth_min=1.0, depth_max=11.0, height_min=0.0, height_max=2.54, angle_min=0.0, angle_max=180.0)
    g = gravity_in_camera(pose)
    out = hha(depth, intr, encoding="normalized", gravity=g, camera_height=1.2, ranges=rng)
    assert out.shape == (72, 96, 3) and out.dtype == np.uint8
    valid = np.isfinite(depth)
    assert np.all(out[~valid] == 0) and np.all(out[valid] >= 1)
    # depth inverted: 1 m -> 255, 11 m -> 1, linear (254 levels over 10 m)
    expect = np.floor(1 + 254 * (11.0 - np.clip(depth[valid], 1, 11)) / 10 + 0.5)
    assert np.abs(out[..., 0][valid].astype(int) - expect).max() <= 1
    # height: 0..2.54 m -> 1..255, i.e. 1 level per cm
    hsel = valid & (pts[..., 2] < 2.5)
    assert np.abs(out[..., 1][hsel].astype(int) - (1 + np.floor(pts[..., 2][hsel] * 100 + 0.5))).max() <= 1
    ha = hha(depth, intr, encoding="ha", gravity=g, ranges=rng)
    assert ha.shape == (72, 96, 2)
    assert np.array_equal(ha[..., 0], out[..., 0]) and np.array_equal(ha[..., 1], out[..., 2])
    assert HhaRanges.from_dict(rng.to_dict()) == rng
    with pytest.raises(ValueError, match="depth_min"):
        HhaRanges(depth_min=5, depth_max=1)


# -- bad input -------------------------------------------------------------------------------------

def test_all_invalid_frame_gives_zeros_and_no_exception():
    intr = small_intr()
    for enc, ch in (("gupta", 3), ("normalized", 3), ("ha", 2)):
        res = compute_hha(np.full(intr.shape, np.nan, np.float32), intr, encoding=enc)
        assert res.all_invalid and res.image.shape == intr.shape + (ch,) and not res.image.any()


def test_wrong_dtype_shape_and_units_are_clear_errors():
    intr = small_intr()
    with pytest.raises(FrameError, match="expected float32 HxW metres, got uint16"):
        hha(np.ones(intr.shape, np.uint16), intr)
    with pytest.raises(FrameError, match="72x96"):
        hha(np.ones((10, 10), np.float32), intr)
    with pytest.raises(FrameError, match="millimetres"):
        hha(np.full(intr.shape, 2500.0, np.float32), intr, gravity=(0, 1, 0))
    with pytest.raises(FrameError, match="gravity"):
        hha(np.ones(intr.shape, np.float32), intr, gravity=(0, 0, 0))
    with pytest.raises(ValueError, match="encoding"):
        hha(np.ones(intr.shape, np.float32), intr, encoding="hsv")


class Counts:
    def __init__(self):
        self.c = {}

    def __call__(self, key, n=1):
        self.c[key] = self.c.get(key, 0) + n


def make_frame(intr, depth, gravity=None, seq=0):
    rgb = np.zeros(intr.shape + (3,), np.uint8)
    return Frame.create(seq=seq, source_id="t", intrinsics=intr, rgb=rgb, depth=depth.astype(np.float32), gravity=gravity)


def stage(**cfg):
    from edge.config import build_dataclass
    from edge.stage import StageContext
    from edge.stages.hha import HhaConfig, HhaStage

    counts = Counts()
    s = HhaStage(build_dataclass("hha", HhaConfig, cfg))
    s.open(StageContext("hha", count=counts))
    return s, counts


def test_stage_flags_all_invalid_and_falls_back_when_gravity_cannot_be_estimated():
    intr = small_intr(160, 120)
    pose = camera_pose(4.0, 0.7, 1.6, pitch=math.radians(15))
    _, depth, _ = render(intr, pose)
    s, counts = stage(encoding="gupta", gravity="estimate")
    f1 = s.process(make_frame(intr, depth))
    assert f1.hha.shape == (120, 160, 3) and counts.c.get("hha_gravity_estimated") == 1
    good_g = s.last_gravity.copy()
    f2 = s.process(make_frame(intr, np.full(intr.shape, np.nan), seq=1))
    assert "hha_all_invalid" in f2.flags and not f2.hha.any() and counts.c["hha_all_invalid"] == 1
    sparse = np.full(intr.shape, np.nan)
    sparse[60:62, 70:80] = 3.0  # 20 valid pixels: too few for a gravity estimate
    f3 = s.process(make_frame(intr, sparse, seq=2))
    assert counts.c["hha_gravity_fallback"] == 1 and "hha_gravity_fallback" in f3.flags
    assert np.allclose(s.last_gravity, good_g)  # the last good gravity was used and kept
    assert f3.hha[61, 75].any()


def test_stage_uses_frame_gravity_and_clean_depth():
    intr = small_intr()
    pose = camera_pose(3.0, 0.0, 1.2, pitch=math.radians(-10))
    depth, _ = plane_depth(intr, pose, wall_x=0.5)
    s, counts = stage(encoding="normalized")
    f = make_frame(intr, depth, gravity=gravity_in_camera(pose))
    out = s.process(f)
    assert "hha_gravity_estimated" not in counts.c
    direct = hha(depth, intr, encoding="normalized", gravity=gravity_in_camera(pose))
    assert np.array_equal(out.hha, direct)
    cleaned = f.derive(depth_clean=np.full(intr.shape, np.nan, np.float32))
    assert not s.process(cleaned).hha.any()  # depth_clean wins over depth


def test_config_graph_with_cleanup_and_hha_validates():
    from edge.config import ConfigError, load_config

    text = '[graph]\nsource = "scene"\nstages = ["cleanup", "hha"]\nsinks = ["null"]\n[hha]\nencoding = "ha"\n'
    cfg = load_config(text=text)
    assert cfg.spec("hha").config.encoding == "ha"
    with pytest.raises(ConfigError, match="hha.encoding"):
        load_config(text=text.replace('"ha"', '"rgb"'))
    with pytest.raises(ConfigError, match="cleanup.median_size"):
        load_config(text=text + "[cleanup]\nmedian_size = 4\n")


@pytest.mark.slow
def test_cli_batch_over_a_recording_and_bad_arguments(tmp_path):
    out = tmp_path / "out"
    p = arborseg("hha", ROOT / "data" / "demo", "--out", out, "--encoding", "normalized", "--jobs", "2", check=True)
    files = sorted(out.glob("*.png"))
    assert len(files) == 48 and "48 of 48 frames" in p.stderr
    img = cv2.imread(str(files[0]), cv2.IMREAD_UNCHANGED)
    assert img.shape == (212, 256, 3) and img.dtype == np.uint8 and img.any()
    bad = arborseg("hha", ROOT / "data" / "demo" / "depth" / "000000.png", "--out", tmp_path / "x.png")
    assert bad.returncode == 2 and "--depth-scale" in bad.stderr
    bad = arborseg("hha", ROOT / "data" / "demo" / "depth" / "000000.png", "--depth-scale", 1, "--fx", 180,
                   "--fy", 180, "--cx", 127.5, "--cy", 105.5, "--out", tmp_path / "x.png")
    assert bad.returncode == 2 and "millimetres" in bad.stderr


@pytest.mark.parametrize("option", ["--intrinsics", "--ranges"])
def test_cli_names_the_option_of_a_file_it_cannot_use(tmp_path, option):
    """A folder, a missing file or JSON of the wrong shape: one line naming the option and the file."""
    import argparse

    from edge.cli.hha_cmd import UsageError, _intrinsics, _ranges

    def call(path):
        if option == "--ranges":
            return _ranges(str(path))
        return _intrinsics(argparse.Namespace(intrinsics=str(path), pixel_origin=None), 256, 212)

    (tmp_path / "a.json").write_text("[1, 2]")
    (tmp_path / "b.json").write_bytes(b"\xff\xfe\x00")
    for path, words in ((tmp_path, "is a directory"), (tmp_path / "c.json", "file not found"),
                        (tmp_path / "a.json", "expected a JSON object"), (tmp_path / "b.json", "")):
        with pytest.raises(UsageError) as err:
            call(path)
        msg = str(err.value)
        assert msg.startswith(f"{option} {path}: ") and words in msg and "\n" not in msg, msg
    p = arborseg("hha", ROOT / "data" / "demo" / "depth" / "000000.png", "--depth-scale", 1000, option, tmp_path,
                 "--out", tmp_path / "x.png")
    assert p.returncode == 2 and f"{option} {tmp_path}: is a directory" in p.stderr and "Traceback" not in p.stderr


def test_hha_modules_stay_light():
    code = ("import sys, edge.depth.hha, edge.stages.hha, edge.stages.cleanup, edge.cli.hha_cmd; "
            "print(any(m in sys.modules for m in ('torch', 'training', 'sim_sources')))")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.stdout.strip() == "False", p.stderr


# -- HHA at a smaller working size (resolution = model | WxH) -----------------------------------------

@pytest.mark.parametrize("small", [(48, 36), (40, 30)])  # integer ratio 2; 2.4 (approximate intrinsics)
def test_decimated_depth_keeps_its_rays(small):
    from edge.depth.resample import decimate, sample_index

    intr = small_intr(96, 72)
    pose = camera_pose(3.0, 0.0, 1.2, pitch=math.radians(-10))
    depth, pts = plane_depth(intr, pose, wall_x=0.5)
    d_s, i_s = decimate(depth, intr, *small)
    assert d_s.shape == (small[1], small[0]) and i_s.shape == d_s.shape
    rows, cols = sample_index(small[1], 72), sample_index(small[0], 96)
    assert np.array_equal(d_s, depth[np.ix_(rows, cols)], equal_nan=True)  # samples, never averages
    # the small camera's ray through (k, l) is the full camera's ray through the sampled pixel
    k, l = np.meshgrid(np.arange(small[0]), np.arange(small[1]))
    x_s, y_s = (k - i_s.cx) / i_s.fx, (l - i_s.cy) / i_s.fy
    x_f, y_f = (cols[k] - intr.cx) / intr.fx, (rows[l] - intr.cy) / intr.fy
    err_px = max(np.abs(x_s - x_f).max() * intr.fx, np.abs(y_s - y_f).max() * intr.fy)
    if 96 % small[0] == 0:
        assert err_px < 1e-9
    else:
        assert err_px <= 0.5
    with pytest.raises(ValueError, match="within"):
        decimate(depth, intr, 200, 10)


def test_stage_resolution_computes_hha_small_and_replicates_it_to_frame_size():
    from edge.depth.resample import decimate
    from edge.infer.tensors import to_input

    intr = small_intr(96, 72)
    pose = camera_pose(3.0, 0.0, 1.2, pitch=math.radians(-10))
    depth, _ = plane_depth(intr, pose, wall_x=0.5)
    g = gravity_in_camera(pose)
    s, _ = stage(encoding="normalized", resolution="48x36")
    out = s.process(make_frame(intr, depth, gravity=g))
    assert out.hha.shape == (72, 96, 3)
    d_s, i_s = decimate(depth, intr, 48, 36)
    small = hha(d_s, i_s, encoding="normalized", gravity=g)
    # what the infer stage feeds the network (nearest to 48x36) is exactly the small HHA
    fed = to_input(out.hha, 48, 36, [0, 0, 0], [1, 1, 1], nearest=True, scale=1.0)[0].transpose(1, 2, 0)
    assert np.array_equal(fed.astype(np.uint8), small)
    assert np.array_equal(out.hha[::2, ::2], small)
    # and it differs from HHA at frame size (a 7x7 window there spans half the angle)
    full = hha(depth, intr, encoding="normalized", gravity=g)
    assert not np.array_equal(full[::2, ::2], small)


def test_stage_resolution_config_errors():
    from edge.config import ConfigError, build_dataclass
    from edge.stages.hha import HhaConfig

    with pytest.raises((ConfigError, ValueError), match="resolution.*needs bundle"):
        build_dataclass("hha", HhaConfig, {"resolution": "model"}).validate()
    with pytest.raises((ConfigError, ValueError), match="resolution.*WxH"):
        build_dataclass("hha", HhaConfig, {"resolution": "big"}).validate()
    s, _ = stage(resolution="200x100")
    intr = small_intr(96, 72)
    with pytest.raises(ValueError, match="larger than the 96x72 frame"):
        s.process(make_frame(intr, np.full(intr.shape, 2.0)))


def test_stage_resolution_model_keeps_frames_smaller_than_the_network_input():
    from edge.depth.hha import hha

    s, _ = stage(bundle=str(ROOT / "models" / "default"), resolution="model")  # the default model: 256x212
    intr = small_intr(96, 72)
    pose = camera_pose(3.0, 0.0, 1.2, pitch=math.radians(-10))
    depth, _ = plane_depth(intr, pose, wall_x=0.5)
    g = gravity_in_camera(pose)
    out = s.process(make_frame(intr, depth, gravity=g))
    assert np.array_equal(out.hha, hha(depth, intr, encoding=s.encoding, gravity=g, ranges=s.rng))


def test_stage_resolution_model_over_n_is_a_fraction_of_the_network_input():
    from edge.config import ConfigError, build_dataclass
    from edge.depth.resample import decimate
    from edge.stages.hha import HhaConfig

    bundle = str(ROOT / "models" / "default")  # input 256x212
    s, _ = stage(bundle=bundle, resolution="model/2")
    assert s.work_size == (128, 106)
    intr = small_intr(256, 212)
    pose = camera_pose(3.0, 0.0, 1.2, pitch=math.radians(-10))
    depth, _ = plane_depth(intr, pose, wall_x=0.5)
    g = gravity_in_camera(pose)
    out = s.process(make_frame(intr, depth, gravity=g))
    d_s, i_s = decimate(depth, intr, 128, 106)
    small = hha(d_s, i_s, encoding=s.encoding, gravity=g, ranges=s.rng)
    assert out.hha.shape == (212, 256, 3)
    # each small pixel fills one whole 2x2 block, so a 4x4 average of the network sees 2x2 of them
    for dy in (0, 1):
        for dx in (0, 1):
            assert np.array_equal(out.hha[dy::2, dx::2], small)
    for bad in ("model/0", "model/x", "model/", "model2"):
        with pytest.raises((ConfigError, ValueError), match=r"resolution: expected (model/N|frame, model, model/N or WxH)"):
            build_dataclass("hha", HhaConfig, {"resolution": bad, "bundle": bundle}).validate()
    with pytest.raises((ConfigError, ValueError), match="resolution: 'model/2' needs bundle"):
        build_dataclass("hha", HhaConfig, {"resolution": "model/2"}).validate()


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_a_single_plane_does_not_determine_gravity(backend):
    """Looking straight down at the ground, or face-on at a wall: every normal is the same, and the
    scheme would return whatever it started from. That estimate is refused."""
    from edge.depth.gravity import GravityUnsupported

    intr = small_intr(160, 120)
    rng = np.random.default_rng(0)
    plane = np.full(intr.shape, 2.5) + rng.normal(0, 0.003, intr.shape)
    with pytest.raises(GravityUnsupported, match="does not determine 'up'"):
        estimate_gravity(plane, intr, backend=backend)
    # a pitched view of ground and trunks is supported (and right, see above)
    _, depth, _ = render(intr, camera_pose(4.0, 0.7, 1.6, pitch=math.radians(15)))
    estimate_gravity(depth, intr, backend=backend)


def test_the_stage_flags_an_unsupported_estimate_and_keeps_the_last_good_gravity():
    intr = small_intr(160, 120)
    s, counts = stage(encoding="normalized", gravity="estimate")
    _, depth, _ = render(intr, camera_pose(4.0, 0.7, 1.6, pitch=math.radians(15)))
    s.process(make_frame(intr, depth))
    good = s.last_gravity.copy()
    wall = np.full(intr.shape, 2.5) + np.random.default_rng(1).normal(0, 0.003, intr.shape)
    f = s.process(make_frame(intr, wall, seq=1))
    assert "hha_gravity_unsupported" in f.flags and counts.c["hha_gravity_unsupported"] == 1
    assert np.allclose(s.last_gravity, good)


@pytest.mark.parametrize("encoding", ["normalized", "gupta"])
def test_stage_pays_its_first_calls_at_open_not_on_the_first_frame(encoding):
    """After open() the first frame imports nothing (an import there, such as numba's half second,
    lands on a live stream's first frames); the float32 encoding (the shipped model's) never
    imports numba."""
    code = f"""
import math, sys
from edge.config import build_dataclass
from edge.frame import Frame, Intrinsics
from edge.stage import StageContext
from edge.stages.hha import HhaConfig, HhaStage
from edge.synthetic import camera_pose, render
intr = Intrinsics(100.0, 100.0, 79.5, 59.5, 160, 120)
rgb, depth, _ = render(intr, camera_pose(4.0, 0.7, 1.6, pitch=math.radians(15)))
frame = Frame.create(seq=0, source_id="t", intrinsics=intr, rgb=rgb, depth=depth.astype("float32"))
s = HhaStage(build_dataclass("hha", HhaConfig, {{"encoding": "{encoding}"}}))
s.open(StageContext("hha"))
before = set(sys.modules)
out = s.process(frame)
print(out.hha.any(), sorted(set(sys.modules) - before), "numba" in sys.modules)
"""
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.split()[:2] == ["True", "[]"], p.stdout
    assert p.stdout.split()[2] == ("True" if encoding == "gupta" else "False")
