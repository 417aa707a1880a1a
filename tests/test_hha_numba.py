"""The compiled gupta path (edge.depth.hha_numba / _kernels) against the numpy path it replaces.

The numpy/cv2 path is the oracle: same uint8 on the reference frames and on synthetic scenes
with holes, sky and image borders; gravity within 1e-12. Also: the fallback switch
(ARBORSEG_NO_NUMBA, backend=), windows of collinear samples (no normal in both paths), the
stage's workspace, and that numba is never imported by `import edge` or `--help`.
"""
import hashlib
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT
from edge.depth import hha_numba
from edge.depth.gravity import GravityEstimateError
from edge.depth.hha import compute_hha, estimate_gravity, hha
from edge.depth.normals import plane_normals
from edge.frame import Frame, FrameError, Intrinsics
from edge.synthetic import camera_pose, gravity_in_camera, render

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

needs_numba = pytest.mark.skipif(not hha_numba.numba_available(),
                                 reason="numba not importable or ARBORSEG_NO_NUMBA set: no compiled path to compare")
REF = ROOT / "tests" / "data" / "hha_reference"


def both(depth, intr, **kw):
    a = compute_hha(depth, intr, encoding="gupta", backend="numba", **kw)
    b = compute_hha(depth, intr, encoding="gupta", backend="numpy", **kw)
    return a, b


def tree_scene(w=160, h=120, pitch_deg=15.0):
    f = (w / 2) / math.tan(math.radians(35))
    intr = Intrinsics(f, f, (w - 1) / 2, (h - 1) / 2, w, h)
    pose = camera_pose(4.0, 0.7, 1.6, pitch=math.radians(pitch_deg))
    _, depth, _ = render(intr, pose)
    return intr, depth, gravity_in_camera(pose)


@needs_numba
@pytest.mark.parametrize("folder,scale,masked", [("nyu_640x480", 10000.0, False), ("nyu_640x480", 10000.0, True),
                                                  ("nyu_560x425", 1000.0, False), ("nyu_560x425", 1000.0, True)])
def test_reference_frames_identical_to_numpy_path(folder, scale, masked):
    import cv2

    d16 = cv2.imread(str(REF / folder / "depth.png"), cv2.IMREAD_UNCHANGED)
    raw = cv2.imread(str(REF / folder / "raw_depth.png"), cv2.IMREAD_UNCHANGED)
    d = dict(json.loads((REF / "intrinsics.json").read_text())["nyu_640x480"], width=d16.shape[1], height=d16.shape[0])
    intr = Intrinsics.from_dict(d)
    depth = d16.astype(np.float64) / scale
    missing = raw == 0 if masked else None
    a, b = both(depth, intr, missing=missing)
    assert a.gravity_estimated and b.gravity_estimated
    assert np.abs(a.gravity - b.gravity).max() < 1e-12
    for c in range(3):
        assert np.array_equal(a.image[..., c], b.image[..., c]), f"channel {c}: {np.mean(a.image[..., c] != b.image[..., c])}"
    g_np = estimate_gravity(depth, intr, missing=missing, backend="numpy")
    g_nb = estimate_gravity(depth, intr, missing=missing, backend="numba")
    assert np.abs(g_np - g_nb).max() < 1e-12 and np.abs(g_nb - a.gravity).max() == 0.0


@needs_numba
@pytest.mark.parametrize("pitch_deg", [10.0, 20.0])
def test_synthetic_scene_with_holes_identical_to_numpy_path(pitch_deg):
    intr, depth, g_true = tree_scene(pitch_deg=pitch_deg)
    rng = np.random.default_rng(int(pitch_deg))
    depth = depth.copy()
    depth[40:52, 20:31] = np.nan  # a hole
    depth[0:3, :] = 0.0  # zero depth (invalid) along the top border
    depth[rng.random(depth.shape) < 0.02] = np.nan  # dropouts
    missing = rng.random(depth.shape) < 0.05  # filled-in pixels, excluded from the normals
    assert np.isnan(depth).mean() > 0.2  # sky: many windows cut by the silhouette
    for kw in (dict(), dict(missing=missing), dict(gravity=g_true, camera_height=1.6),
               dict(gravity=g_true, missing=missing)):
        a, b = both(depth, intr, **kw)
        assert np.array_equal(a.image, b.image), kw
        assert np.abs(a.gravity - b.gravity).max() < 1e-12, kw
        assert a.gravity_estimated == b.gravity_estimated == ("gravity" not in kw)
    # the estimate is the reference scheme's: within 1 degree of the truth on this scene
    a, _ = both(depth, intr)
    assert math.degrees(math.acos(min(1.0, float(a.gravity @ g_true)))) < 1.0


@needs_numba
def test_float32_input_tiny_frames_and_windows_larger_than_the_image():
    """A floor seen by a camera pitched 30 degrees down, with dropouts (random depth would
    leave gravity ill-posed: even the plain reference scheme then depends on rounding)."""
    rng = np.random.default_rng(3)
    n_floor = np.array([0.0, math.cos(math.radians(30)), math.sin(math.radians(30))])  # camera frame
    for w, h in ((5, 7), (23, 9), (40, 30)):  # 5x7 and 23x9: smaller than the 21x21 window
        intr = Intrinsics(30.0, 31.0, (w - 1) / 2 + 0.3, (h - 1) / 2 - 0.2, w, h)
        u, v = np.meshgrid((np.arange(w) - intr.cx) / intr.fx, (np.arange(h) - intr.cy) / intr.fy)
        depth = (1.5 / (u * n_floor[0] + v * n_floor[1] + n_floor[2])).astype(np.float32)
        depth[rng.random((h, w)) < 0.2] = np.nan
        a, b = both(depth, intr, min_gravity_normals=5)
        assert np.array_equal(a.image, b.image), (w, h)
        assert np.abs(a.gravity - b.gravity).max() < 1e-12
        assert np.abs(a.gravity - n_floor).max() < 1e-6  # the floor's normal is "down"


@needs_numba
def test_collinear_samples_give_no_normal_in_both_paths():
    """One valid row between holes: every 7x7 window that sees only that row has collinear
    samples, so no plane and no normal (angle 180 -> 218), as an empty window."""
    w, h = 40, 30
    intr = Intrinsics(50.0, 50.0, 19.5, 14.5, w, h)
    depth = np.full((h, w), np.nan)
    depth[15, :] = 3.0
    depth[:6, :] = 2.0 + 0.01 * np.arange(w)  # a proper surface elsewhere
    z = np.where(np.isfinite(depth), depth, 0.0)
    n = plane_normals(z, z > 0, intr, 3)
    assert np.isnan(n[12:19, :]).all()  # windows seeing row 15 only
    assert not np.isnan(n[2, 5:35]).any()
    for res in both(depth, intr, gravity=[0.0, 1.0, 0.0]):
        assert (res.image[12:19, :, 2] == 218).all()
        assert (res.image[2, 5:35, 2] < 218).all()


@needs_numba
def test_all_invalid_and_too_sparse_behave_as_numpy_path():
    intr, depth, g = tree_scene(64, 48)
    for backend in ("numba", "numpy"):
        r = compute_hha(np.full(intr.shape, np.nan), intr, encoding="gupta", backend=backend)
        assert r.all_invalid and not r.image.any() and r.image.shape == (48, 64, 3)
        sparse = np.full(intr.shape, np.nan)
        sparse[20:22, 10:20] = 3.0
        with pytest.raises(GravityEstimateError, match="gravity: only 20 valid depth pixels"):
            compute_hha(sparse, intr, encoding="gupta", backend=backend)
        with pytest.raises(FrameError, match="missing: expected a bool mask of 48x64"):
            compute_hha(depth, intr, encoding="gupta", backend=backend, missing=np.zeros((4, 4), bool))


@needs_numba
def test_workspace_reuse_across_shapes_gives_fresh_results():
    ws = hha_numba.Workspace()
    scenes = [tree_scene(96, 72, 12.0), tree_scene(64, 48, 18.0), tree_scene(96, 72, 16.0)]
    for intr, depth, _ in scenes + scenes[::-1]:
        with_ws = hha(depth, intr, encoding="gupta", workspace=ws)
        assert np.array_equal(with_ws, hha(depth, intr, encoding="gupta", backend="numpy"))
    # the image handed out is never a workspace buffer
    intr, depth, _ = scenes[0]
    first = hha(depth, intr, encoding="gupta", workspace=ws)
    keep = first.copy()
    hha(scenes[2][1], intr, encoding="gupta", workspace=ws)
    assert np.array_equal(first, keep)


@needs_numba
def test_backend_argument_and_environment_switch():
    from edge.bench.hha import scene_depth

    intr, depth, _, _ = scene_depth(64, 48)
    with pytest.raises(ValueError, match="backend: expected one of auto, numba, numpy"):
        hha(depth, intr, encoding="gupta", backend="cuda")
    code = ("import sys, hashlib; from edge.bench.hha import scene_depth; "
            "from edge.depth.hha import hha; from edge.depth.hha_numba import numba_available, use_numba; "
            "intr, depth, _, _ = scene_depth(64, 48); out = hha(depth, intr, encoding='gupta'); "
            "print(numba_available(), 'numba' in sys.modules, hashlib.sha256(out.tobytes()).hexdigest()); "
            "use_numba('numba')")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, ARBORSEG_NO_NUMBA="1"))
    avail, imported, digest = p.stdout.split()
    assert avail == "False" and imported == "False"  # the fallback never touched numba
    assert digest == hashlib.sha256(hha(depth, intr, encoding="gupta", backend="numba").tobytes()).hexdigest()
    assert p.returncode == 1 and "backend: 'numba' requested but ARBORSEG_NO_NUMBA=1 is set" in p.stderr


def test_numba_stays_out_of_light_imports_and_help():
    code = ("import sys, edge, edge.depth.hha, edge.depth.hha_numba, edge.stages.hha, edge.cli.hha_cmd, edge.registry\n"
            "from edge.cli.main import main\n"
            "for argv in (['run', '--help'], ['hha', '--help']):\n"
            "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
            "print('IMPORTED' if 'numba' in sys.modules else 'LIGHT')")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.stdout.strip().splitlines()[-1] == "LIGHT", p.stdout + p.stderr


@needs_numba
def test_stage_with_gupta_holds_a_workspace_and_matches_hha():
    from edge.config import build_dataclass
    from edge.stage import StageContext
    from edge.stages.hha import HhaConfig, HhaStage

    s = HhaStage(build_dataclass("hha", HhaConfig, {"encoding": "gupta", "gravity": "estimate"}))
    s.open(StageContext("hha", count=lambda key, n=1: None))
    assert isinstance(s.workspace, hha_numba.Workspace)
    for seq, (intr, depth, _) in enumerate([tree_scene(96, 72, 12.0), tree_scene(80, 60, 17.0)]):
        d32 = depth.astype(np.float32)
        f = Frame.create(seq=seq, source_id="t", intrinsics=intr, rgb=np.zeros(intr.shape + (3,), np.uint8), depth=d32)
        out = s.process(f).hha
        assert np.array_equal(out, hha(d32, intr, encoding="gupta", backend="numpy"))
