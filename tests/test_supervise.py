import threading
import time

import pytest

from edge.runner import Graph, GraphError, GraphOptions, GraphRunner
from edge.stage import StageContext
from edge.supervise import ReopeningSource, ReopenPolicy

from test_mailbox_runner import Collect

# its figures or timing windows hold only with nothing beside it: `make test` runs it alone
pytestmark = pytest.mark.alone


class FlakyCamera:
    """Stands in for a USB camera (no hardware here): dies, stalls, then works again."""

    ROLE = "source"
    live = True

    def __init__(self, make_frame, plan):
        self.make_frame = make_frame
        self.plan = plan  # per open(): list of actions: "frame", "die", "stall", "end"
        self.opens = 0
        self.seq = 0

    def open(self, ctx):
        if self.opens >= len(self.plan):
            raise OSError("no device")
        self.actions = list(self.plan[self.opens])
        self.opens += 1

    def read(self):
        if not self.actions:
            return None
        a = self.actions.pop(0)
        if a == "die":
            raise OSError("USB transfer failed")
        if a == "stall":
            time.sleep(30)
        if a == "end":
            return None
        self.seq += 1
        return self.make_frame(self.seq)

    def close(self):
        pass


def test_source_that_dies_or_stalls_is_reopened_and_frames_resume(frame_factory):
    cam = FlakyCamera(frame_factory, [["frame", "frame", "die"], ["frame", "stall"], ["frame", "frame", "frame", "end"]])
    counts = {}
    src = ReopeningSource(cam, ReopenPolicy(stall_s=0.3, backoff_initial_s=0.01))
    src.open(StageContext("cam", count=lambda k, n=1: counts.__setitem__(k, counts.get(k, 0) + n)))
    seqs = []
    t0 = time.monotonic()
    while (f := src.read()) is not None:
        seqs.append(f.seq)
    src.close()
    assert seqs == [1, 2, 3, 4, 5, 6]
    assert counts["reopens"] == 2 and counts["errors"] == 1 and counts["stalls"] == 1
    assert time.monotonic() - t0 < 5


def test_reopen_gives_up_after_max_attempts(frame_factory):
    cam = FlakyCamera(frame_factory, [["die"]])
    src = ReopeningSource(cam, ReopenPolicy(stall_s=0.3, backoff_initial_s=0.01, max_reopens=3))
    g = Graph(("cam", src), [], [("out", Collect())])
    with pytest.raises(GraphError, match="stage 'cam' failed: SourceGaveUp: gave up after 3 reopen attempts"):
        GraphRunner(g).run()


@pytest.mark.slow
def test_stop_interrupts_a_source_stuck_reopening(frame_factory):
    cam = FlakyCamera(frame_factory, [["frame", "die"]])
    src = ReopeningSource(cam, ReopenPolicy(stall_s=0.3, backoff_initial_s=0.05, backoff_max_s=0.2))
    sink = Collect()
    r = GraphRunner(Graph(("cam", src), [], [("out", sink)]))
    threading.Timer(0.8, r.request_stop).start()
    t0 = time.monotonic()
    s = r.run()
    assert time.monotonic() - t0 < 5 and sink.seqs == [1] and s["stages"]["cam"]["counters"]["reopens"] >= 2


def test_live_sources_are_wrapped_by_config():
    from edge.config import instantiate, load_config

    text = '[graph]\nsource = "scene"\nsinks = ["null"]\n[scene]\nlive = true\n'
    g = instantiate(load_config(text=text))
    assert isinstance(g.source[1], ReopeningSource)
    g = instantiate(load_config(text=text.replace("live = true", "live = false")))
    assert not isinstance(g.source[1], ReopeningSource)


def test_self_reconnecting_sources_are_not_wrapped_twice():
    from edge.config import instantiate, load_config

    g = instantiate(load_config(text='[graph]\nsource = "oakd"\nsinks = ["null"]\n'))
    assert type(g.source[1]).__name__ == "OakdSource"
    g = instantiate(load_config(text='[graph]\nsource = "kinect2"\nsinks = ["null"]\n'))
    assert isinstance(g.source[1], ReopeningSource)
