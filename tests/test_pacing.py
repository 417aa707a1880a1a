"""Replay pacing (edge.pacing.ReplayPacer): a paced replay delivers frames as a camera would.

The assertions are lower bounds on when each frame is released, counted from the first: a frame is
never released before its due time, so they hold on a loaded machine too (a late wake-up moves one
release later, never an earlier one; two neighbours may then be less than a period apart).
"""
import threading
import time

import numpy as np

from edge.pacing import GAP_PERIOD_S, ReplayPacer
from edge.recording import RecordingReader
from edge.stage import StageContext
from tests.conftest import ROOT

DEMO = ROOT / "data" / "demo"
STEP_NS = 50_000_000  # long enough that a late wake-up on a busy host does not eat a whole step


def _pacer(speed=1.0, counts=None):
    counts = {} if counts is None else counts
    return ReplayPacer(speed, 1.0, lambda k, n=1: counts.__setitem__(k, counts.get(k, 0) + n), threading.Event())


def _released(pacer, passes, frames_per_pass):
    """Host times (s) at which each frame's wait returned, passes over stamps STEP_NS apart."""
    out = []
    for _ in range(passes):
        pacer.restart()
        for k in range(frames_per_pass):
            pacer.wait(10**9 + k * STEP_NS)
            out.append(time.monotonic())
    return np.array(out)


def test_the_frame_period_is_the_recordings_mean_step_over_speed():
    p = _pacer()
    assert p.period_ns() == int(GAP_PERIOD_S * 1e9)  # no step seen yet
    _released(p, 1, 4)
    assert p.period_ns() == STEP_NS
    q = _pacer(speed=2.0)
    _released(q, 1, 3)
    assert q.period_ns() == STEP_NS // 2


def test_a_new_pass_is_due_one_frame_period_after_the_last_frame():
    counts = {}
    t = _released(_pacer(counts=counts), passes=3, frames_per_pass=4)
    # frame k, the first frames of the second and third passes (k = 4, 8) included, comes k frame
    # periods after the first at the earliest; a pass restarted at once would be a period early there
    since = t - t[0]
    assert (since >= np.arange(len(t)) * STEP_NS / 1e9 - 1e-3).all(), since
    assert counts == {}  # a new pass is not a timestamp gap


def test_a_jump_in_the_stamps_is_replaced_by_one_frame_period_and_counted():
    counts = {}
    p = _pacer(counts=counts)
    times = []
    for stamp in (0, STEP_NS, 2 * STEP_NS, 10**15, 10**15 + STEP_NS):
        p.wait(stamp)
        times.append(time.monotonic())
    since = np.asarray(times) - times[0]
    assert counts == {"timestamp_gaps": 1}
    # the jump of 10**15 ns counts as one frame period: frame k is due k periods after the first
    assert (since >= np.arange(5) * STEP_NS / 1e9 - 1e-3).all() and since[-1] < 1.0, since


def test_a_looped_realtime_replay_keeps_its_rate_across_the_wrap():
    from edge.stages.recorded import RecordedConfig, RecordedSource

    n = len(RecordingReader(DEMO))
    speed = 2.0  # a 48-frame pass of the 30 Hz recording in 0.8 s
    s = RecordedSource(RecordedConfig(path=str(DEMO), loop=True, rate="realtime", speed=speed))
    s.open(StageContext(name="recorded"))
    for _ in range(n):  # the first pass decodes every frame and may fall behind
        s.read()
    times = []
    for _ in range(n + 6):  # the second pass from memory, then the wrap into the third
        s.read()
        times.append(time.monotonic())
    s.close()
    period = 1 / 30 / speed
    since = np.asarray(times) - times[0]
    # the first frame of the third pass is due n periods after the first of the second (a pass
    # restarted at once released it with the second pass's last frame, a period early)
    assert since[n] >= n * period * 0.99 - 2e-3, f"{since[n] * 1e3:.1f} ms, due at {n * period * 1e3:.1f} ms"
    # no more frames than the recorded rate allows: n + 5 periods
    assert since[-1] >= (n + 5) * period * 0.99 - 2e-3
