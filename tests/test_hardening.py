"""Bad input and faults: each a one-line error naming the file, key or shape (exit 2 for config
errors), or a counted skip; never a traceback, a hang, a silent wrong output or a lost frame."""
import json
import signal
import subprocess
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import PY, ROOT, arborseg
from test_faults import record_scene

from edge.recording import RecordingReader

# measures no time but in its `timed` tests; runs the default config, whose zenoh listens on its fixed port, so it shares a
# worker with the other modules that do (`default-config`): `make test` runs it beside another module (pytest-xdist)
pytestmark = [pytest.mark.parallel, pytest.mark.xdist_group("default-config")]


def _one_line_error(p, needle, rc=2):
    assert p.returncode == rc, (p.returncode, p.stdout, p.stderr)
    assert "Traceback" not in p.stderr, p.stderr
    errors = [l for l in p.stderr.splitlines() if l.startswith(("arborseg: error:", "arborseg run: error:"))]
    assert len(errors) == 1 and needle in errors[0], p.stderr


# -- the ground station never goes deaf -------------------------------------------------------
def _station():
    from edge.groundstation.station import GroundStation
    from edge.zenoh.session import SessionSettings

    st_ = GroundStation(SessionSettings(mode="peer", connect=["tcp/127.0.0.1:1"]))
    st_.info = {}  # no publisher to ask
    return st_


def _good_labels_item(seq=1):
    from edge.groundstation.station import Received
    from edge.zenoh import schema

    labels = np.full((4, 6), 5, np.uint8)
    att = schema.Attachment(seq=seq, t_capture_ns=time.time_ns(), width=6, height=4, classes="tree6/v1",
                            model="m", stream=schema.LABELS)
    return Received(schema.key("robot1", "cam0", schema.LABELS), schema.encode_labels(labels), att.to_bytes(),
                    time.time_ns())


def _run_worker(station, items):
    import threading

    for it in items:
        station._q.put(it)
    t = threading.Thread(target=station._work, daemon=True)
    t.start()
    deadline = time.monotonic() + 10
    while not station._q.empty() and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.1)
    alive = t.is_alive()
    station._stop.set()
    t.join(2)
    return alive


def test_hostile_samples_are_counted_and_the_station_keeps_decoding():
    from edge.groundstation.station import Received
    from edge.zenoh import schema

    key = schema.key("robot1", "cam0", schema.LABELS)
    stats_key = schema.key("robot1", "cam0", schema.STATS)
    good = json.loads(_good_labels_item().attachment)
    deep = "[" * 100000 + "]" * 100000
    items = [
        Received(key, b"x", json.dumps(dict(good, seq=1e999)).replace("Infinity", "1e999").encode(), 0),
        Received(key, b"x", deep.encode(), 0),
        Received(stats_key, deep.encode(), json.dumps(dict(good, stream="stats")).encode(), 0),
        Received(key, b"x", json.dumps(dict(good, width=10**12)).encode(), 0),
        Received(key, b"\x89PNG garbage", json.dumps(good).encode(), 0),
        _good_labels_item(7),
    ]
    station = _station()
    assert _run_worker(station, items)
    assert station.bad_samples == 5 and station.failed is None
    assert station.fractions["leaf"] == 1.0  # the good sample after the bad ones was decoded


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(stream=st.sampled_from(["labels", "masked_depth", "overlay", "stats"]),
       attachment=st.one_of(st.none(), st.binary(max_size=200),
                            st.recursive(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(),
                                                   st.text(max_size=8)),
                                         lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=4),
                                         max_leaves=20).map(lambda v: json.dumps(v).encode())),
       payload=st.binary(max_size=300))
@pytest.mark.slow
def test_fuzzed_samples_never_stop_the_decoder(stream, attachment, payload):
    from edge.groundstation.station import Received
    from edge.zenoh import schema

    station = _station()
    bad = Received(schema.key("robot1", "cam0", stream), payload, attachment, 0)
    assert _run_worker(station, [bad, _good_labels_item()])
    assert station.failed is None and station.fractions is not None


def test_a_dead_decode_thread_takes_the_process_down():
    station = _station()

    def die(item):
        raise SystemExit("simulated")

    station.handle = die
    _run_worker(station, [_good_labels_item()])
    assert station.failed is not None and "decode thread died" in station.failed


# -- bundles --------------------------------------------------------------------------------
def test_a_model_json_without_normalisation_is_refused(tmp_path):
    from tiny_model import make_bundle

    from edge.infer.bundle import BundleError, load_bundle

    make_bundle(tmp_path / "b")
    meta = json.loads((tmp_path / "b" / "model.json").read_text())
    del meta["inputs"][1]["normalisation"]
    (tmp_path / "b" / "model.json").write_text(json.dumps(meta))
    with pytest.raises(BundleError, match=r"inputs\[1\]: missing key 'normalisation'"):
        load_bundle(tmp_path / "b")


# -- hangs ------------------------------------------------------------------------------------
def _all_bad(rec):
    for png in (rec / "rgb").glob("*.png"):
        png.write_bytes(png.read_bytes()[:30])


@pytest.mark.slow
def test_a_looped_recording_with_no_good_frame_stops_with_an_error(tmp_path):
    rec = tmp_path / "rec"
    record_scene(rec, 4)
    _all_bad(rec)
    t = time.monotonic()
    p = arborseg("run", "--set", "graph.source=recorded", "--set", "graph.stages=[]", "--set", 'graph.sinks=["null"]',
                 "--set", f'recorded.path="{rec}"', "--set", "recorded.skip_bad=true", "--set", "recorded.loop=true",
                 "--duration", "8", timeout=60)
    assert time.monotonic() - t < 6
    _one_line_error(p, "no good frame in a whole pass", rc=1)
    assert len(p.stderr.splitlines()) < 20  # one warning per bad frame, not one per loop


def _jumping_recording(tmp_path):
    rec = tmp_path / "rec"
    record_scene(rec, 6)
    idx = rec / "frames.jsonl"
    entries = [json.loads(l) for l in idx.read_text().splitlines()]
    for k, e in enumerate(entries):
        e["t_wall_ns"] = 10**9 + k * 33_333_333 + (10**18 if k >= 3 else 0)
    idx.write_text("".join(json.dumps(e) + "\n" for e in entries))
    return rec


@pytest.mark.slow
def test_a_jump_in_replay_timestamps_is_cut_and_counted(tmp_path):
    rec = _jumping_recording(tmp_path)
    t = time.monotonic()
    p = arborseg("run", "--set", "graph.source=recorded", "--set", "graph.stages=[]", "--set", 'graph.sinks=["null"]',
                 "--set", f'recorded.path="{rec}"', "--set", 'recorded.rate="realtime"', "--json", timeout=60)
    assert p.returncode == 0, p.stderr
    assert time.monotonic() - t < 10
    s = json.loads(p.stdout)
    assert s["frames"] == 6 and s["stages"]["recorded"]["counters"]["timestamp_gaps"] == 1


@pytest.mark.timed
@pytest.mark.parametrize("how", ["duration", "sigterm"])
@pytest.mark.slow
def test_duration_and_sigterm_win_within_two_seconds(tmp_path, how):
    rec = tmp_path / "rec"
    record_scene(rec, 6)
    idx = rec / "frames.jsonl"
    entries = [json.loads(l) for l in idx.read_text().splitlines()]
    for k, e in enumerate(entries):  # 0.9 s between frames: each wait is long, but under max_gap_s
        e["t_wall_ns"] = 10**9 + k * 900_000_000
    idx.write_text("".join(json.dumps(e) + "\n" for e in entries))
    args = [PY, "-m", "edge.cli.main", "run", "--set", "graph.source=recorded", "--set", "graph.stages=[]",
            "--set", 'graph.sinks=["null"]', "--set", f'recorded.path="{rec}"', "--set", 'recorded.rate="realtime"',
            "--set", "recorded.loop=true", "--quiet"]
    if how == "duration":
        args += ["--duration", "1.5"]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if how == "sigterm":
        time.sleep(2.5)
        proc.send_signal(signal.SIGTERM)
        t = time.monotonic()
    else:
        t = time.monotonic() + 1.5  # the duration runs out here, at the earliest
    proc.wait(timeout=30)
    assert proc.returncode == 0, proc.stderr.read()
    assert time.monotonic() - t < 2.0 + (1.0 if how == "duration" else 0.0)  # + interpreter start


# -- a failure lets earlier frames through --------------------------------------------------
@pytest.mark.slow
def test_a_source_error_lets_the_frames_already_read_reach_the_sinks(tmp_path):
    rec = tmp_path / "rec"
    record_scene(rec, 12)
    png = rec / "rgb" / "000010.png"
    png.write_bytes(png.read_bytes()[:40])
    out = tmp_path / "out"
    p = arborseg("run", "--set", "graph.source=recorded", "--set", 'graph.stages=["cleanup"]',
                 "--set", 'graph.sinks=["recorder"]', "--set", f'recorded.path="{rec}"',
                 "--set", f'recorder.out="{out}"', "--set", 'graph.mode="threaded"')
    _one_line_error(p, "stage 'recorded' failed", rc=1)
    assert "rgb/000010.png" in p.stderr
    assert len(RecordingReader(out)) == 10


# -- one-line errors instead of tracebacks --------------------------------------------------
@pytest.mark.parametrize("args,needle", [
    (["run", "--config", "/tmp"], "/tmp: is a directory, not a config file"),
    (["run", "--config", "/bin/ls"], "/bin/ls: not a text file"),
    (["validate", "/tmp"], "/tmp: is a directory"),
    (["run", "--set", "infer.bundle=/etc/hostname"], "/etc/hostname: not a model bundle"),
    (["run", "--set", "graph.drain_timeout_s=-1"], "graph.drain_timeout_s: expected (0, 3600]"),
    (["run", "--set", "graph.max_reopens=-3"], "graph.max_reopens: expected >= 0"),
    (["run", "--set", "graph.source=scene", "--set", "scene.fps=-5"], "scene.fps: expected 0..1000"),
    (["run", "--set", "overlay.keep=-1"], "overlay.keep: expected >= 0"),
    (["run", "--set", "graph.sinks=[]"], "graph.sinks: a graph needs at least one sink"),
    (["run", "--set", "infer.threads=100000"], "infer.threads: expected 1..256"),
    (["run", "--set", "graph.chain=\"two\""], "graph.chain: expected 'threads' or 'one'"),
    (["run", "--frames", "-1"], "argument --frames: expected a whole number > 0, got -1"),
    (["run", "--duration", "-5"], "argument --duration: expected a number > 0, got -5"),
])
@pytest.mark.slow
def test_bad_config_values_are_one_line_errors(args, needle):
    _one_line_error(arborseg(*args), needle)


@pytest.mark.slow
def test_outputs_that_are_files_are_refused_at_start(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    p = arborseg("run", "--set", "graph.source=scene", "--set", "scene.frames=3", "--set", "graph.stages=[]",
                 "--set", 'graph.sinks=["recorder"]', "--set", f'recorder.out="{f}"')
    _one_line_error(p, "is a file; a recording is a folder", rc=1)
    p = arborseg("run", "--set", "graph.source=scene", "--set", "scene.frames=3", "--set", "graph.stages=[]",
                 "--set", 'graph.sinks=["overlay"]', "--set", f'overlay.out="{f}"')
    _one_line_error(p, "is a file; overlay.out must be a folder", rc=1)


@pytest.mark.slow
def test_append_onto_a_corrupt_meta_json_names_the_file(tmp_path):
    rec = tmp_path / "rec"
    record_scene(rec, 2)
    (rec / "meta.json").write_text("{not json")
    p = arborseg("record", "--source", "scene", "--out", rec, "--append", "--quiet", "--set", "scene.frames=2",
                 "--set", "scene.width=32", "--set", "scene.height=24")
    assert p.returncode != 0 and "Traceback" not in p.stderr
    assert f"{rec / 'meta.json'}: not valid JSON" in p.stderr


def test_hha_depth_scale_zero_is_refused(tmp_path):
    png = ROOT / "data/demo/depth/000000.png"
    p = arborseg("hha", png, "--depth-scale", "0", "--fx", "180", "--fy", "180", "--cx", "127.5", "--cy", "105.5",
                 "--out", tmp_path / "h.png")
    _one_line_error(p, "--depth-scale: PNG units per metre must be > 0")


# -- silently wrong input ---------------------------------------------------------------------
def _edit_meta(rec, **kv):
    meta = json.loads((rec / "meta.json").read_text())
    for k, v in kv.items():
        if k.startswith("intrinsics."):
            meta["intrinsics"][k.split(".", 1)[1]] = v
        else:
            meta[k] = v
    (rec / "meta.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("edit,needle", [
    (dict(depth_scale=0), "depth_scale: PNG units per metre must be a number > 0"),
    (dict(depth_scale=-1000), "depth_scale: PNG units per metre must be a number > 0"),
    ({"intrinsics.width": 256.7}, "intrinsics.width: expected a whole number of pixels"),
    ({"intrinsics.height": "212"}, "intrinsics.height: expected a whole number of pixels"),
    ({"intrinsics.fx": -1.0}, "focal lengths must be > 0"),
])
def test_implausible_recording_metadata_is_refused(tmp_path, edit, needle):
    from edge.recording import RecordingError

    rec = tmp_path / "rec"
    record_scene(rec, 2)
    _edit_meta(rec, **edit)
    with pytest.raises(RecordingError, match=needle):
        RecordingReader(rec)


def test_index_paths_outside_the_recording_and_unknown_class_ids_are_refused(tmp_path):
    import cv2

    from edge.recording import RecordingError

    rec = tmp_path / "rec"
    record_scene(rec, 3)
    idx = rec / "frames.jsonl"
    entries = [json.loads(l) for l in idx.read_text().splitlines()]
    entries[0]["rgb"] = "/etc/passwd"
    entries[1]["rgb"] = "../../outside.png"
    idx.write_text("".join(json.dumps(e) + "\n" for e in entries))
    lab = cv2.imread(str(rec / entries[2]["labels"]), cv2.IMREAD_UNCHANGED)
    lab[0, 0] = 9
    cv2.imwrite(str(rec / entries[2]["labels"]), lab)
    r = RecordingReader(rec)
    with pytest.raises(RecordingError, match=r"frames.jsonl:1: rgb: '/etc/passwd' lies outside the recording"):
        r.load(0)
    with pytest.raises(RecordingError, match=r"frames.jsonl:2: rgb: '../../outside.png' lies outside"):
        r.load(1)
    with pytest.raises(RecordingError, match=r"frames.jsonl:3: labels: class id 9 is not in the recording's table"):
        r.load(2)


# -- smaller ----------------------------------------------------------------------------------
def test_masked_depth_removes_the_leaves_of_the_configured_class_table():
    from edge.frame import Frame, Intrinsics
    from edge.zenoh import schema
    from edge.zenoh.publisher import ZenohConfig, ZenohPublisherSink

    intr = Intrinsics(fx=50.0, fy=50.0, cx=3.5, cy=1.5, width=8, height=4)
    frame = Frame.create(seq=0, source_id="t", intrinsics=intr, rgb=np.zeros((4, 8, 3), np.uint8),
                         depth=np.full((4, 8), 2.0, np.float32))
    labels = np.zeros((4, 8), np.uint8)
    labels[:, 4:] = 3  # leaf in tree4, branch in tree6
    for classes, leaf_cols_kept in (("tree4", False), ("tree6", True)):
        sink = ZenohPublisherSink(ZenohConfig(classes=classes))
        payload, _ = sink._encode(schema.MASKED_DEPTH, frame, labels, "m")
        mm = schema.decode_depth_mm(payload, "test", (4, 8))
        assert (mm[:, :4] == 2000).all()
        assert ((mm[:, 4:] == 2000).all() if leaf_cols_kept else (mm[:, 4:] == 0).all()), classes


def test_saved_files_of_a_restarted_edge_do_not_overwrite_earlier_ones(tmp_path):
    station = _station()
    station.save_dir = tmp_path
    for d in ("labels", "overlay", "masked_depth"):
        (tmp_path / d).mkdir()
    station.handle(_good_labels_item(7))
    station.handle(_good_labels_item(7))  # the same seq again, as after a restart
    assert sorted(p.name for p in (tmp_path / "labels").iterdir()) == ["000007-1.png", "000007.png"]


@pytest.mark.slow
def test_a_subscriber_that_gets_nothing_says_so():
    p = arborseg("subscribe", "--connect", "tcp/127.0.0.1:9", "--duration", "1", "--json", timeout=60)
    assert p.returncode == 0 and "Traceback" not in p.stderr
    assert "nothing arrived in" in p.stderr and "tcp/127.0.0.1:9" in p.stderr


@pytest.mark.slow
def test_a_tiny_frame_through_hha_is_a_one_line_error(tmp_path):
    from edge.depth.hha import compute_hha
    from edge.frame import FrameError, Intrinsics

    intr = Intrinsics(fx=10.0, fy=10.0, cx=0.0, cy=0.0, width=1, height=1)
    with pytest.raises(FrameError, match="1x1 is too small for HHA"):
        compute_hha(np.full((1, 1), 2.0, np.float32), intr, encoding="normalized", gravity=np.array([0.0, 1.0, 0.0]))
    rec = tmp_path / "rec"
    record_scene(rec, 2, size=("8", "8"))
    meta = json.loads((rec / "meta.json").read_text())
    p = arborseg("run", "--set", "graph.source=recorded", "--set", f'recorded.path="{rec}"', "--set", 'graph.stages=["hha"]',
                 "--set", 'graph.sinks=["null"]', "--set", 'hha.encoding="normalized"', "--set", 'hha.gravity="estimate"')
    assert "Traceback" not in p.stderr and meta["intrinsics"]["width"] == 8


def test_a_model_json_that_is_a_folder_is_one_line(tmp_path):
    from tiny_model import make_bundle

    make_bundle(tmp_path / "b")
    (tmp_path / "b" / "model.json").unlink()
    (tmp_path / "b" / "model.json").mkdir()
    p = arborseg("run", "--set", f'infer.bundle="{tmp_path / "b"}"', "--set", f'hha.bundle="{tmp_path / "b"}"')
    _one_line_error(p, "model.json: is a directory; model.json must be a file")
