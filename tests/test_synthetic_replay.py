"""Source 'synthetic': the bundled sim recording with ground truth and Kinect v2 noise on the fly."""
import json

import numpy as np
import pytest

from edge.config import load_config
from edge.recording import RecordingReader
from edge.stage import StageContext
from tests.conftest import ROOT, arborseg

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

DEMO = ROOT / "data" / "demo"


def _source(**cfg):
    from edge.stages.synthetic_replay import SyntheticConfig, SyntheticReplaySource

    s = SyntheticReplaySource(SyntheticConfig(path=str(DEMO), **cfg))
    s.open(StageContext(name="synthetic"))
    return s


def _frames(src, n):
    out = []
    for _ in range(n):
        out.append(src.read())
    src.close()
    return out


def test_demo_is_a_sim_recording():
    r = RecordingReader(DEMO)
    assert r.meta["species"] == "sassafras" and r.meta["producer"]["name"] == "arborseg sim_sources"
    assert (r.intrinsics.width, r.intrinsics.height) == (256, 212)
    assert 24 <= len(r) <= 60
    assert sum(p.stat().st_size for p in DEMO.rglob("*") if p.is_file()) <= 5_000_000
    f = r.load(0).frame
    assert f.gt_labels is not None and f.gravity is not None and f.camera_height is not None and f.pose is not None


def test_replay_streams_ground_truth_and_adds_noise():
    clean = RecordingReader(DEMO)
    frames = _frames(_source(noise_seed=3), 4)
    for k, f in enumerate(frames):
        ref = clean.load(k).frame
        np.testing.assert_array_equal(f.gt_labels, ref.gt_labels)
        np.testing.assert_array_equal(f.rgb, ref.rgb)
        np.testing.assert_allclose(f.gravity, ref.gravity)
        both = np.isfinite(f.depth) & np.isfinite(ref.depth)
        assert both.mean() > 0.1
        diff = f.depth[both] - ref.depth[both]
        assert (diff != 0).mean() > 0.5  # noise on most pixels
        # mostly millimetres (the axial model); lateral shifts and flying pixels make the rare big ones
        assert np.median(np.abs(diff)) < 0.01
        # beyond the 4.5 m range: no return
        assert np.isnan(f.depth[np.nan_to_num(ref.depth, nan=0) > 4.6]).all()


def test_replay_noise_is_deterministic_and_switchable():
    a = _frames(_source(noise_seed=1), 2)
    b = _frames(_source(noise_seed=1), 2)
    c = _frames(_source(noise_seed=2), 2)
    off = _frames(_source(noise=False), 2)
    clean = RecordingReader(DEMO)
    for x, y, z, o, k in zip(a, b, c, off, range(2)):
        np.testing.assert_array_equal(x.depth, y.depth)
        assert not np.array_equal(np.nan_to_num(x.depth), np.nan_to_num(z.depth))
        np.testing.assert_array_equal(o.depth, clean.load(k).frame.depth)


def test_synthetic_kind_in_a_graph_config(tmp_path):
    text = f'''
[graph]
source = "synthetic"
sinks = ["recorder"]
mode = "sequential"
[synthetic]
path = "{DEMO}"
lateral = false
[recorder]
out = "{tmp_path / 'out'}"
'''
    cfg = load_config(text=text)
    assert cfg.spec("synthetic").config.lateral is False
    with pytest.raises(Exception, match="synthetic.max_range_m"):
        load_config(text=text.replace("lateral = false", "max_range_m = 0.1"))
    cfgfile = tmp_path / "g.toml"
    cfgfile.write_text(text)
    p = arborseg("run", "--config", cfgfile, "--frames", "5", "--json", check=True, timeout=120)
    summary = json.loads(p.stdout)
    assert summary["stages"]["synthetic"]["frames"] == 5
    out = RecordingReader(tmp_path / "out")
    assert len(out) == 5
    np.testing.assert_array_equal(out.load(0).frame.gt_labels, RecordingReader(DEMO).load(0).frame.gt_labels)


@pytest.mark.slow
def test_looped_replay_repeats_its_noise_unless_told_otherwise():
    from edge.stages.synthetic_replay import SyntheticConfig, SyntheticReplaySource

    n = len(RecordingReader(DEMO))
    s = SyntheticReplaySource(SyntheticConfig(path=str(DEMO), loop=True, noise_seed=4))
    s.open(StageContext(name="synthetic"))
    frames = [s.read() for _ in range(n + 2)]
    s.close()
    assert frames[n].seq == n  # the second pass goes on counting
    np.testing.assert_array_equal(frames[n].depth, frames[0].depth)
    np.testing.assert_array_equal(frames[n + 1].depth, frames[1].depth)
    fresh = SyntheticReplaySource(SyntheticConfig(path=str(DEMO), loop=True, noise_seed=4, repeat_noise=False))
    fresh.open(StageContext(name="synthetic"))
    again = [fresh.read() for _ in range(n + 1)]
    fresh.close()
    np.testing.assert_array_equal(again[0].depth, frames[0].depth)  # the first pass is the same either way
    assert not np.array_equal(np.nan_to_num(again[n].depth), np.nan_to_num(again[0].depth))


def test_a_looped_replay_decodes_each_recorded_frame_once():
    from edge.stages.recorded import RecordedConfig, RecordedSource

    n = len(RecordingReader(DEMO))
    s = RecordedSource(RecordedConfig(path=str(DEMO), loop=True))
    s.open(StageContext(name="recorded"))
    calls = []
    load = s.reader.load
    s.reader.load = lambda i: calls.append(i) or load(i)
    frames = [s.read() for _ in range(2 * n + 3)]
    assert sorted(calls) == list(range(n))  # the second and third passes come from memory
    np.testing.assert_array_equal(frames[n + 2].rgb, frames[2].rgb)
    assert [f.seq for f in frames[n - 1:n + 1]] == [n - 1, n]
    s.close()
