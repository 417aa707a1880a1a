import dataclasses

import pytest

from edge.config import ConfigError, apply_overrides, load_config, parse_value

from conftest import arborseg

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

GOOD = """
[graph]
source = "recorded"
sinks = ["recorder", "copy"]

[recorded]
path = "data/demo"
loop = true

[recorder]
out = "out/x"

[copy]
kind = "recorder"
out = "out/y"
png_level = 3
"""


def test_good_config_and_defaults():
    cfg = load_config(text=GOOD)
    assert cfg.graph.sinks == ["recorder", "copy"] and cfg.graph.mode == "threaded"
    assert cfg.spec("recorded").config.loop is True and cfg.spec("recorded").config.rate == "fast"
    assert cfg.spec("copy").kind == "recorder" and cfg.spec("copy").config.png_level == 3


@pytest.mark.parametrize(
    "text, msg",
    [
        (GOOD.replace('out = "out/x"', 'outt = "out/x"'), r"^recorder.outt: unknown key \(known keys: .*out"),
        (GOOD.replace("loop = true", 'loop = "yes"'), r"^recorded.loop: expected true or false, got str 'yes'"),
        (GOOD.replace("png_level = 3", "png_level = 2.5"), r"^copy.png_level: expected an integer, got float"),
        (GOOD.replace("png_level = 3", "png_level = 12"), r"^copy.png_level: expected 0..9"),
        (GOOD + "\n[mystery]\nx = 1\n", r"^mystery: unknown stage kind 'mystery'"),
        (GOOD.replace('source = "recorded"', 'source = "recorder"'), r"^graph.source: 'recorder' .* is a sink, not a source"),
        (GOOD.replace("[graph]", "[graph]\nmode = 'fast'"), r"^graph.mode: expected 'threaded' or 'sequential'"),
        (GOOD.replace("[graph]", "[graph]\nqueue = 3"), r"^graph.queue: unknown key"),
        ("[graph\n", r"not valid TOML"),
    ],
)
def test_config_errors_name_the_key(text, msg):
    with pytest.raises(ConfigError, match=msg):
        load_config(text=text)


def test_overrides():
    cfg = load_config(text=GOOD, overrides=["recorded.loop=false", "copy.png_level=5", "recorder.out=123", 'graph.sinks=["copy"]'])
    assert cfg.spec("recorded").config.loop is False
    assert cfg.spec("copy").config.png_level == 5
    assert cfg.spec("recorder").config.out == "123"
    assert cfg.graph.sinks == ["copy"]
    with pytest.raises(ConfigError, match=r"--set 'nodot=1': the key must be stage.key"):
        apply_overrides({}, ["nodot=1"])
    with pytest.raises(ConfigError, match="recorded.speed: expected a number, got str"):
        load_config(text=GOOD, overrides=["recorded.speed=fast"])
    assert parse_value("[1, 2]") == [1, 2] and parse_value("hello world") == "hello world"


def test_embedded_default_is_valid():
    """The default graph is the full live pipeline on the bundled recording and the bundled model."""
    cfg = load_config()
    g = cfg.graph
    assert (g.source, g.stages, g.sinks) == ("synthetic", ["cleanup", "hha", "infer"], ["zenoh", "mavlink", "overlay", "recorder"])
    assert cfg.spec("zenoh").config.listen == ["tcp/127.0.0.1:7447"]
    assert cfg.spec("mavlink").config.url == "udpout:127.0.0.1:14550"
    assert cfg.spec("hha").config.bundle == cfg.spec("infer").config.bundle == "models/default"


@pytest.mark.slow
def test_validate_cli(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text(GOOD)
    p = arborseg("validate", good)
    assert p.returncode == 0 and "ok: recorded -> [recorder, copy]" in p.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text(GOOD.replace("loop = true", "lop = true"))
    p = arborseg("validate", bad)
    assert p.returncode == 2 and "recorded.lop: unknown key" in p.stderr
    p = arborseg("validate", tmp_path / "nope.toml")
    assert p.returncode == 2 and "nope.toml: config file not found" in p.stderr


def test_every_kind_declares_its_role_config_and_frame_fields():
    from edge.registry import KINDS, resolve
    from edge.stage import declared

    for kind in KINDS:
        cls = resolve(kind)
        d = declared(cls)
        assert d.role in ("source", "stage", "sink") and dataclasses.is_dataclass(d.config_class), kind
        has_reads = hasattr(cls, "READS") or hasattr(cls, "reads")
        has_writes = hasattr(cls, "WRITES") or hasattr(cls, "writes")
        if d.role == "source":
            assert has_writes and {"rgb", "depth"} <= set(d.writes(d.config_class())), kind
        elif d.role == "stage":
            assert has_reads and has_writes, kind
        else:
            assert has_reads, kind
        if kind != "infer":  # its needs depend on the bundle it names
            assert isinstance(d.reads(d.config_class()), tuple)


@pytest.mark.parametrize("overrides,needle", [
    (['graph.stages=["cleanup", "infer"]'], "graph.stages[1]: 'infer' (kind infer) reads frame.hha, which neither "
                                             "the source 'synthetic' nor a stage before it writes (written by: hha)"),
    (['graph.stages=["cleanup"]'], "graph.sinks[0]: 'zenoh' (kind zenoh) reads frame.labels"),
    (['graph.source="oakd"', 'graph.stages=[]', 'graph.sinks=["overlay"]'], "reads frame.labels or frame.gt_labels"),
    (['graph.source="oakd"', 'graph.stages=[]', 'graph.sinks=["mavlink"]', "mavlink.use_gt_labels=false"],
     "graph.sinks[0]: 'mavlink' (kind mavlink) reads frame.labels"),
])
def test_a_stage_that_reads_what_nothing_before_it_writes_is_a_config_error(overrides, needle):
    with pytest.raises(ConfigError) as e:
        load_config(None, overrides)
    assert needle in str(e.value)


def test_the_declared_fields_of_the_default_graph_chain_up():
    cfg = load_config(None)
    assert cfg.graph.stages == ["cleanup", "hha", "infer"]
    # a replay with ground truth can feed the overlay without a network
    load_config(None, ['graph.stages=[]', 'graph.sinks=["overlay", "recorder"]'])


def test_every_mistake_of_a_file_is_reported_at_once(tmp_path):
    bad = tmp_path / "three.toml"
    bad.write_text("""
[graph]
source = "recorded"
sinks = ["recorder"]
queue_size = 0

[recorded]
path = "data/demo"
loop = "yes"
max_gap_s = "soon"

[recorder]
out = "out/x"
png_levl = 3
""")
    with pytest.raises(ConfigError) as info:
        load_config(bad)
    assert len(info.value.messages) == 4, info.value.messages
    p = arborseg("validate", bad)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 4 and all(line.startswith("arborseg: error: ") for line in lines), p.stderr
    text = p.stderr
    assert "graph.queue_size: expected 1..1000, got 0" in text
    assert "recorded.loop: expected true or false" in text
    assert "recorded.max_gap_s: expected" in text
    assert "recorder.png_levl: unknown key" in text
    # one mistake is still one line
    one = tmp_path / "one.toml"
    one.write_text(GOOD.replace('png_level = 3', 'png_level = "3"'))
    p = arborseg("validate", one)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "copy.png_level" in p.stderr


def test_declared_facts_describe_only_fields_the_kind_writes():
    from edge.registry import KINDS, resolve
    from edge.stage import declared

    seen = 0
    for kind in KINDS:
        d = declared(resolve(kind))
        cfg = d.config_class()
        facts = d.facts(cfg)
        if not facts:
            continue
        assert set(facts) <= set(d.writes(cfg)), kind
        assert all(isinstance(v, dict) and "stage" not in v for v in facts.values()), kind
        seen += 1
    assert seen >= 1  # the hha stage declares what frame.hha holds


def test_declared_fills_in_what_a_kind_leaves_out():
    from edge.stage import NEWEST, declared

    class Bare:
        pass

    d = declared(Bare)
    assert (d.role, d.config_class, d.live, d.replay, d.reconnects_itself, d.input, d.background) == (
        None, None, False, False, False, None, False)
    assert d.reads(None) == () and d.writes(None) == () and d.facts(None) == {}
    assert d.check_inputs(None, {"hha": {"stage": "hha"}}) is None and d.interrupt() is None

    class Camera:
        ROLE = "source"
        WRITES = ["rgb", "depth"]

        def __init__(self, live):
            self.live, self.interrupted = live, False

        def interrupt(self):
            self.interrupted = True

    cam = Camera(live=True)
    d = declared(cam)
    assert d.role == "source" and d.live and d.writes(None) == ("rgb", "depth")
    d.interrupt()
    assert cam.interrupted
    assert declared(Camera).live is False  # set per instance, from its settings

    class Hints:
        input = NEWEST
        background = True

        @staticmethod
        def reads(config):
            return ["depth", ("labels", "gt_labels")] if config else ["labels"]

    assert declared(Hints).reads(True) == ("depth", ("labels", "gt_labels")) and declared(Hints).reads(False) == ("labels",)
    assert declared(Hints()).input is NEWEST and declared(Hints()).background is True


@pytest.mark.parametrize("live,policy", [(False, "block"), (True, "latest")])
def test_a_reopened_source_keeps_the_liveness_the_runner_reads(live, policy):
    from edge.runner import Graph, GraphRunner
    from edge.stages.null import NullConfig, NullSink
    from edge.supervise import ReopeningSource

    class Source:
        ROLE = "source"

        def __init__(self):
            if live:
                self.live = True

    graph = Graph(source=("src", ReopeningSource(Source())), sinks=[("out", NullSink(NullConfig()))])
    assert GraphRunner(graph).policy == policy
