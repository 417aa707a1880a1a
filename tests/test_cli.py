import json
import os
import signal
import subprocess
import sys
import time

import pytest

from edge.recording import RecordingReader

from conftest import PY, ROOT, arborseg

# binds no fixed port, and measures no time but in its benchmark (`alone`): `make test` runs it beside another
# module (pytest-xdist)
pytestmark = pytest.mark.parallel

NO_TORCH = r"""
import sys
sys.modules['torch'] = None          # any 'import torch' now raises ImportError
sys.modules['training'] = None
sys.modules['sim_sources'] = None
import edge, edge.frame, edge.runner, edge.config, edge.mailbox, edge.recording, edge.synthetic
import edge.stages.recorded, edge.stages.recorder, edge.stages.scene, edge.bench.pipeline
from edge.cli.main import main
sys.argv = ['arborseg'] + sys.argv[1:]
try:
    main(sys.argv[1:])
except SystemExit as e:
    assert e.code in (0, None), e.code
print('OK')
"""


@pytest.mark.slow
def test_import_edge_and_run_help_load_no_torch():
    for argv in (["run", "--help"], ["--help"], ["validate", "--help"]):
        p = subprocess.run([PY, "-c", NO_TORCH, *argv], capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert p.returncode == 0, p.stderr
        assert p.stdout.strip().endswith("OK")


@pytest.mark.slow
def test_every_verb_has_help():
    for verb in ("run", "record", "validate", "bench", "demo"):
        p = arborseg(verb, "--help")
        assert p.returncode == 0 and "usage: arborseg " + verb in p.stdout, (verb, p.stderr)
    p = arborseg("--version")
    assert p.returncode == 0 and p.stdout.startswith("arborseg ")


# The foundation graph: replay -> recorder (the default graph adds the model and the network sinks).
REPLAY = ["--set", "graph.source=recorded", "--set", "graph.stages=[]", "--set", 'graph.sinks=["recorder"]']


@pytest.mark.slow
def test_run_json_summary(tmp_path):
    p = arborseg("run", "--json", *REPLAY, "--set", f'recorder.out="{tmp_path / "o"}"', "--set", "graph.mode=sequential")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    n = len(RecordingReader(ROOT / "data/demo"))
    assert s["frames"] == n and s["drops"] == 0
    assert s["stages"]["recorder"]["frames"] == n and s["stages"]["recorder"]["p50_ms"] > 0
    assert len(RecordingReader(tmp_path / "o")) == n


def test_frames_limit_and_stats_table(tmp_path):
    p = arborseg("run", "--frames", "5", *REPLAY, "--set", f'recorder.out="{tmp_path / "o"}"')
    assert p.returncode == 0, p.stderr
    assert "recorder" in p.stdout and "total: 5 frames" in p.stdout
    assert len(RecordingReader(tmp_path / "o")) == 5


def test_sigterm_flushes_the_recorder_and_exits_zero(tmp_path):
    out = tmp_path / "o"
    proc = subprocess.Popen(
        [PY, "-m", "edge.cli.main", "run", "--json", *REPLAY, "--set", "recorded.loop=true", "--set", "recorded.rate=realtime",
         "--set", "recorded.speed=3.0", "--set", f'recorder.out="{out}"'],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if (out / "frames.jsonl").exists() and (out / "frames.jsonl").read_text().count("\n") >= 5:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 0, stderr
    s = json.loads(stdout)
    r = RecordingReader(out)
    assert not r.torn_tail and len(r) == s["stages"]["recorder"]["frames"] >= 5
    assert len(list(r)) == len(r) and not r.bad
    leftovers = [n for d in ("rgb", "depth", "labels") for n in os.listdir(out / d) if n.endswith(".tmp")]
    assert leftovers == []


@pytest.mark.slow
def test_failing_stage_exits_nonzero_naming_it(tmp_path):
    bad = tmp_path / "bad"
    p = arborseg("record", "--source", "scene", "--set", "scene.frames=4", "--set", "scene.width=32",
                 "--set", "scene.height=24", "--out", bad, "--quiet")
    assert p.returncode == 0, p.stderr
    (bad / "rgb" / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\nbroken")
    p = arborseg("run", *REPLAY, "--set", f'recorded.path="{bad}"', "--set", f'recorder.out="{tmp_path / "o"}"')
    assert p.returncode == 1
    assert "stage 'recorded' failed" in p.stderr and "rgb/000002.png: truncated PNG" in p.stderr
    p = arborseg("run", "--json", *REPLAY, "--set", f'recorded.path="{bad}"', "--set", "recorded.skip_bad=true",
                 "--set", f'recorder.out="{tmp_path / "o2"}"')
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["frames"] == 3 and s["stages"]["recorded"]["counters"] == {"bad_frames": 1}


def test_config_error_exit_status(tmp_path):
    p = arborseg("run", "--set", "recorder.bogus=1")
    assert p.returncode == 2 and "recorder.bogus: unknown key" in p.stderr


@pytest.mark.alone
@pytest.mark.slow
def test_bench_pipeline_json():
    """The headline is the shipped graph (synthetic replay, recorder included), not a lighter one."""
    p = arborseg("bench", "pipeline", "--json", "--seconds", "5", "--memory-seconds", "2", "--size", "96x80",
                 "--frames", "40", "--unique", "2", "--host-seconds", "0.4", timeout=300)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    for k in ("name", "median_ms", "p99_ms", "fps"):
        assert k in r
    m = r["main_graph"]
    assert r["name"] == "pipeline" and r["graph"].startswith("shipped") and r["fps"] == m["published_fps"] > 0
    assert r["median_ms"] == m["capture_to_publish_p50_ms"] and r["frames"] == m["frames_published"]
    # the lossless recorder wrote every frame the chain finished; frames are dropped only at the chain's entry
    assert m["recorded_on_disk"] == m["recorder_frames"] == m["chain_frames"] > 0
    assert set(m["drops_by_edge"]) <= {"synthetic->cleanup"}
    assert m["source_frames"] == m["chain_frames"] + m["drops"]
    # an independent listener received the hints, every one by ArduPilot's rules and fresh
    assert m["obstacle_distance_received"] > 0 and m["rule_violations"] == 0 and m["hint_age_max_ms"] <= 500
    # the graph's CPU per chain frame and its share of the cores; the listeners' beside it
    assert m["graph_cpu_ms_per_frame"] > 0 and 0 < m["graph_cpu_cores"] <= (os.cpu_count() or 2) * 1.05
    assert m["listeners_cpu_cores"] > 0
    assert m["tree_accuracy"] > 0.8
    assert r["memory_camera"]["graph"].startswith("lighter") and r["memory_camera"]["frames_published"] > 0
    assert r["replay_recorder"]["frames"] == 40 and r["runner_overhead_threaded_median_ms"] >= 0
    # the host's own tail, measured before the graphs
    for phase in ("alone", "others_busy"):
        h = r["host"][phase]
        assert h["n"] > 10 and h["tail_ratio"] == pytest.approx(h["wall_p99_ms"] / h["wall_median_ms"])


def test_plugin_benches_are_listed_under_bench():
    p = arborseg("bench", "--help")
    assert p.returncode == 0 and "sim" in p.stdout and "pipeline" in p.stdout
    p = arborseg("bench", "sim", "--help")
    assert p.returncode == 0 and "--species" in p.stdout
