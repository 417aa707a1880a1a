import cv2
import numpy as np
import pytest

from edge.classes import SIX
from edge.stage import StageContext
from edge.stages.overlay import OverlayConfig, OverlaySink
from edge.drawing import overlay

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel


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
    # the two overlays under their captions, the class legend below them
    from edge.drawing import CAPTION_PX, LEGEND_ROW_PX, legend_layout

    layout = legend_layout(SIX, 128)
    rows = 1 + max(r for _, _, r in layout)
    assert img.shape == (CAPTION_PX + 48 + rows * LEGEND_ROW_PX, 128, 3)
    assert np.array_equal(img[CAPTION_PX:CAPTION_PX + 48], expect)
    caption = img[:CAPTION_PX]
    assert caption.max() > 200 and np.median(caption) < 60  # light text on a dark bar
    assert caption[:, :64].max() > 200 and caption[:, 64:].max() > 200  # both panels named
    legend = img[CAPTION_PX + 48:]
    assert len(layout) == len(SIX.names) and rows >= 2  # six names do not fit on one 128 px row
    for cid, x, row in layout:
        y = row * LEGEND_ROW_PX + LEGEND_ROW_PX // 2
        assert legend[y, x + 5].tolist() == list(SIX.palette[cid]), SIX.names[cid]
