import threading
import time

import pytest

from edge.mailbox import EOS, Mailbox
from edge.metrics import format_table
from edge.runner import Graph, GraphError, GraphOptions, GraphRunner
from edge.stages.null import NullSink

# its figures or timing windows hold only with nothing beside it: `make test` runs it alone
pytestmark = pytest.mark.alone


def test_latest_drops_the_oldest_and_counts():
    mb = Mailbox("e", capacity=2, policy="latest")
    for i in range(5):
        assert mb.put(i)
    assert mb.drops == 3
    assert [mb.get(), mb.get()] == [3, 4]


def test_block_is_lossless_and_ordered():
    mb = Mailbox("e", capacity=2, policy="block")
    got = []

    def consumer():
        while (x := mb.get()) is not EOS:
            got.append(x)
            time.sleep(0.001)

    t = threading.Thread(target=consumer)
    t.start()
    for i in range(200):
        mb.put(i)
    mb.put(EOS)
    t.join(5)
    assert got == list(range(200)) and mb.drops == 0


def test_block_put_gives_up_when_stopped():
    mb = Mailbox("e", capacity=1, policy="block")
    mb.put(1)
    stop = threading.Event()
    stopped_at = []
    threading.Timer(0.1, lambda: (stopped_at.append(time.monotonic()), stop.set())).start()
    assert mb.put(2, stop=stop, poll_s=0.05) is False
    # it gives up at its next look at the stop flag: within a few polls of the stop, however late the timer ran
    assert time.monotonic() - stopped_at[0] < 20 * 0.05


class ListSource:
    ROLE = "source"

    def __init__(self, frames, live=False, delay=0.0):
        self.frames, self.live, self.delay = list(frames), live, delay

    def open(self, ctx):
        self.i = 0

    def read(self):
        if self.i >= len(self.frames):
            return None
        if self.delay:
            time.sleep(self.delay)
        self.i += 1
        return self.frames[self.i - 1]

    def close(self):
        self.closed = True


class Slow:
    ROLE = "stage"

    def __init__(self, s):
        self.s = s

    def open(self, ctx):
        pass

    def process(self, f):
        time.sleep(self.s)
        return f

    def close(self):
        pass


class Boom(Slow):
    def __init__(self, at):
        self.at = at

    def process(self, f):
        if f.seq == self.at:
            raise RuntimeError("kaboom")
        return f


class Collect(NullSink):
    def __init__(self):
        super().__init__()
        self.seqs = []
        self.flushed = 0

    def consume(self, f):
        self.seqs.append(f.seq)

    def flush(self):
        self.flushed += 1


@pytest.mark.parametrize("mode", ["threaded", "sequential"])
def test_replay_graph_is_lossless_and_ordered(frame_factory, mode):
    frames = [frame_factory(i) for i in range(50)]
    sink = Collect()
    g = Graph(("src", ListSource(frames)), [("a", Slow(0)), ("b", Slow(0.001))], [("out", sink)])
    s = GraphRunner(g, GraphOptions(mode=mode, queue_size=2)).run()
    assert sink.seqs == list(range(50))
    assert s["frames"] == 50 and s["drops"] == 0 and sink.flushed >= 1
    assert s["stages"]["b"]["frames"] == 50 and s["stages"]["b"]["p50_ms"] >= 1.0


def test_runner_built_in_code_checks_its_options_as_the_config_reader_does(frame_factory):
    from edge.config import ConfigError, load_config

    g = Graph(("src", ListSource([frame_factory(0)])), [], [("out", Collect())])
    with pytest.raises(ValueError) as got:
        GraphRunner(g, GraphOptions(mode="fast", chain="two"))
    assert str(got.value) == ("graph.mode: expected 'threaded' or 'sequential', got 'fast'; "
                              "graph.chain: expected 'threads' or 'one', got 'two'")
    with pytest.raises(ConfigError) as cfg:
        load_config(None, ['graph.mode="fast"', 'graph.chain="two"'])
    assert str(got.value).split("; ") == [m for m in cfg.value.messages if m.startswith(("graph.mode", "graph.chain"))]


def test_live_source_drops_at_the_slow_stage_and_counts(frame_factory):
    frames = [frame_factory(i) for i in range(40)]
    sink = Collect()
    g = Graph(("cam", ListSource(frames, live=True, delay=0.001)), [("slow", Slow(0.02))], [("out", sink)])
    s = GraphRunner(g, GraphOptions(queue_size=1)).run()
    assert s["drops"] > 0
    assert len(sink.seqs) + s["drops"] == 40
    assert sink.seqs == sorted(sink.seqs) and sink.seqs[-1] == 39  # newest frame always gets through


@pytest.mark.parametrize("mode", ["threaded", "sequential"])
def test_stage_exception_stops_graph_and_names_stage(frame_factory, mode, caplog):
    frames = [frame_factory(i) for i in range(1000)]
    src = ListSource(frames)
    sink = Collect()
    g = Graph(("src", src), [("ok", Slow(0)), ("hha", Boom(at=5))], [("out", sink)])
    with pytest.raises(GraphError, match="stage 'hha' failed: RuntimeError: kaboom") as ei:
        GraphRunner(g, GraphOptions(mode=mode)).run()
    assert ei.value.stage == "hha"
    # the failure ended the graph by itself: no drain was cut short, no thread left behind
    cut = [r.message for r in caplog.records if "drain took longer" in r.message or "abandoned" in r.message]
    assert cut == []
    assert src.i < 1000 and getattr(src, "closed", False)
    assert sink.seqs == list(range(5))


@pytest.mark.slow
def test_stop_request_drains_and_flushes(frame_factory):
    frames = [frame_factory(i % 5) for i in range(10_000)]
    sink = Collect()
    g = Graph(("src", ListSource(frames, delay=0.001)), [], [("out", sink)])
    r = GraphRunner(g)
    threading.Timer(0.3, r.request_stop).start()
    s = r.run()
    assert 0 < s["frames"] < 10_000 and sink.flushed == 1 and len(sink.seqs) == s["frames"]


def test_open_failure_names_stage_and_closes_opened(frame_factory):
    class BadOpen(Slow):
        def open(self, ctx):
            raise OSError("no device")

    sink = Collect()
    closed = []
    sink.close = lambda: closed.append("out")
    g = Graph(("src", ListSource([])), [("infer", BadOpen(0))], [("out", sink)])
    with pytest.raises(GraphError, match="stage 'infer' failed: OSError: no device"):
        GraphRunner(g).run()
    assert closed == ["out"]


def test_limits(frame_factory):
    frames = [frame_factory(i) for i in range(100)]
    sink = Collect()
    s = GraphRunner(Graph(("src", ListSource(frames)), [], [("out", sink)]), GraphOptions(max_frames=7)).run()
    assert sink.seqs == list(range(7)) and s["frames"] == 7


def test_stage_counters_reach_the_summary(frame_factory):
    class Counting(Slow):
        def open(self, ctx):
            self.ctx = ctx

        def process(self, f):
            self.ctx.count("fallback", 2)
            return f

    g = Graph(("src", ListSource([frame_factory(i) for i in range(3)])), [("c", Counting(0))], [("out", Collect())])
    s = GraphRunner(g, GraphOptions(mode="sequential")).run()
    assert s["stages"]["c"]["counters"] == {"fallback": 6}


class Spin(Slow):
    """Burns CPU for ``s`` seconds of its thread's CPU time."""

    def process(self, f):
        end = time.thread_time() + self.s
        while time.thread_time() < end:
            pass
        return f


@pytest.mark.parametrize("mode", ["threaded", "sequential"])
def test_runner_reports_cpu_time_of_each_stage_apart_from_wall_time(frame_factory, mode):
    frames = [frame_factory(i) for i in range(8)]
    g = Graph(("src", ListSource(frames)), [("sleeps", Slow(0.02)), ("spins", Spin(0.01))], [("out", Collect())])
    st = GraphRunner(g, GraphOptions(mode=mode, queue_size=2)).run()["stages"]
    # waiting costs wall time but no CPU; working costs both
    assert st["sleeps"]["p50_ms"] >= 20.0 and st["sleeps"]["cpu_p50_ms"] < 0.25 * st["sleeps"]["p50_ms"]
    assert st["spins"]["cpu_p50_ms"] >= 10.0 and st["spins"]["p50_ms"] >= st["spins"]["cpu_p50_ms"] - 0.5
    assert st["out"]["cpu_p50_ms"] is not None and st["src"]["cpu_p50_ms"] is None


@pytest.mark.slow
def test_runner_does_not_spin_while_the_graph_drains(frame_factory):
    """Once the source has ended the main thread waits for the stages without burning a core
    (a busy loop there held the GIL and stalled the draining stages)."""
    frames = [frame_factory(i) for i in range(3)]
    g = Graph(("src", ListSource(frames)), [("slow", Slow(0.25))], [("out", Collect())])
    c0 = time.process_time()
    s = GraphRunner(g, GraphOptions(mode="threaded", queue_size=4)).run()
    cpu = time.process_time() - c0
    assert s["frames"] == 3 and s["elapsed_s"] >= 0.75
    # a loop that spins holds a core for the whole drain (CPU ~ wall); waiting costs a small fraction of it
    assert cpu < 0.3 * s["elapsed_s"], f"the runner used {cpu:.2f} s of CPU while its stages slept for {s['elapsed_s']:.2f} s"


def test_latency_parts_split_the_total_exactly(frame_factory):
    from edge.metrics import latency_anatomy, latency_parts

    f = frame_factory(0)
    f.t_capture_ns = 1_000_000
    f.marks.update({"cleanup": (3_000_000, 7_000_000), "infer": (9_000_000, 29_000_000)})
    f.cpu_ns.update({"cleanup": 3_500_000, "infer": 19_000_000})
    names, vals = latency_parts(f, ["cleanup", "infer"], 30_000_000, 40_000_000, 8_000_000)
    assert names == ("wait cleanup", "cleanup", "cleanup cpu", "wait infer", "infer", "infer cpu",
                     "wait sink", "sink", "sink cpu")
    assert vals == (2_000_000, 4_000_000, 3_500_000, 2_000_000, 20_000_000, 19_000_000,
                    1_000_000, 10_000_000, 8_000_000)
    wall = [v for n, v in zip(names, vals) if not n.endswith(" cpu")]
    assert sum(wall) == 40_000_000 - f.t_capture_ns
    # 200 frames: the two slowest (1 %) are the ones whose infer call took long
    parts = [vals] * 198 + [tuple(v * 3 for v in vals), tuple(v * 5 for v in vals)]
    totals = [39_000_000] * 198 + [117_000_000, 195_000_000]
    an = latency_anatomy(names, parts, totals)
    assert an["slowest_frames"] == 2 and an["slowest_total_ms"] == 156.0
    assert an["median_ms"]["infer"] == 20.0 and an["slowest_ms"]["infer"] == 80.0


def test_runner_shows_where_the_slowest_frames_waited(frame_factory):
    class StallsOnce(Slow):
        def __init__(self):
            pass

        def process(self, f):
            if f.seq == 5:
                time.sleep(0.2)  # a stall without CPU, as when a core is taken
            return f

    class Camera(ListSource):
        def read(self):
            f = super().read()
            if f is not None:
                f.t_capture_ns = time.monotonic_ns()  # stamped when delivered, as a camera does
            return f

    frames = [frame_factory(i) for i in range(40)]
    g = Graph(("src", Camera(frames, delay=0.01)), [("a", Slow(0.0)), ("stalls", StallsOnce())],
              [("out", Collect())])
    runner = GraphRunner(g, GraphOptions(mode="threaded", queue_size=64))
    s = runner.run()
    an = s["stages"]["out"]["latency_anatomy"]
    assert an["frames"] == 40 and an["slowest_frames"] == 1 and an["slowest_total_ms"] >= 180.0
    slow = an["slowest_ms"]
    # frame 5 itself (in the call) or the one behind it (queued for the call): either way it is
    # the stalling stage, not the others, and it burnt no CPU there
    stall = slow["wait stalls"] + slow["stalls"]
    assert stall >= 180.0 and slow["stalls cpu"] < 0.1 * stall
    assert slow["a"] < 0.25 * stall and an["median_ms"]["stalls"] < 0.1 * stall
    line = next(x for x in format_table(s).splitlines() if x.startswith("slowest 1 of 40 frames at out"))
    assert "stalls " in line and "wait stalls" in line
    # the live status line's summary leaves it out (it costs ms per sink over a full window)
    light = runner.metrics.summary(anatomy=False)["stages"]["out"]
    assert "latency_anatomy" not in light and light["e2e_p99_ms"] == s["stages"]["out"]["e2e_p99_ms"]


class SlowToOpen(Slow):
    def open(self, ctx):
        time.sleep(self.s)

    def process(self, f):
        return f


@pytest.mark.parametrize("mode", ["sequential", "threaded"])
def test_fps_counts_streaming_time_not_the_time_to_open(frame_factory, mode):
    """A stage that takes 0.6 s to open (a model loading, a warm-up) is open_s, not part of the
    streaming time that elapsed_s and fps are computed over."""
    frames = [frame_factory(i) for i in range(5)]
    g = Graph(("src", ListSource(frames)), [("loading", SlowToOpen(0.6))], [("out", Collect())])
    s = GraphRunner(g, GraphOptions(mode=mode)).run()
    assert s["frames"] == 5
    assert s["open_s"] >= 0.6
    assert s["elapsed_s"] < 0.6, s["elapsed_s"]
    assert s["fps"] > 5 / 0.6
