import cv2
import numpy as np

from edge.classes import SIX
from edge.stage import StageContext
from edge.stages.overlay import OverlayConfig, OverlaySink
from edge.zenoh.render import overlay


def test_overlay_sink_writes_rate_limited_panels(tmp_path, frame_factory):
    sink = OverlaySink(OverlayConfig(out=str(tmp_path / "o"), period_s=0.1, format="png", keep=2))
    counts = {}
    sink.open(StageContext("overlay", count=lambda k, n=1: counts.__setitem__(k, counts.get(k, 0) + n)))
    for i in range(10):
        f = frame_factory(i)
        f = f.derive(labels=np.roll(f.gt_labels, 1, axis=1))
        f.t_capture_ns = int(i * 0.04e9)  # 25 fps -> an image every 3rd frame (0.12 s)
        sink.consume(f)
    files = sorted(p.name for p in (tmp_path / "o").iterdir())
    assert files == ["000006.png", "000009.png"]  # 0, 3, 6, 9 written; keep=2 removed the oldest
    assert counts["images"] == 4
    img = cv2.cvtColor(cv2.imread(str(tmp_path / "o" / "000009.png")), cv2.COLOR_BGR2RGB)
    f = frame_factory(9)
    expect = np.concatenate([overlay(f.rgb, np.roll(f.gt_labels, 1, axis=1), SIX, 0.5), overlay(f.rgb, f.gt_labels, SIX, 0.5)], 1)
    assert img.shape == (48, 128, 3) and np.array_equal(img, expect)
