"""Malformed configs, model bundles and recordings, fuzzed: clear errors only.

In process, each input either loads or raises the module's own error (ConfigError,
BundleError, RecordingError), within a time limit. Through the CLI, a bad input exits
with a one-line message and no traceback. Example counts are modest to keep the suite fast.
"""
import json
import shutil
import tempfile
import threading
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from edge.config import ConfigError, load_config
from edge.infer.bundle import BundleError, check_onnx_io, load_bundle
from edge.recording import RecordingError, RecordingWriter, open_recording

from conftest import ROOT, arborseg, make_frame
from tiny_model import make_bundle

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
CLI_FUZZ = settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
LIMIT_S = 20.0


def within(limit_s, fn, *args):
    """Run fn; fail if it does not return in limit_s (a hang), re-raise what it raised."""
    box = {}

    def call():
        try:
            box["value"] = fn(*args)
        except BaseException as exc:  # noqa: BLE001 - handed back to the test
            box["error"] = exc

    t = threading.Thread(target=call, daemon=True)
    t.start()
    t.join(limit_s)
    assert not t.is_alive(), f"{fn.__name__} did not return within {limit_s} s"
    if "error" in box:
        raise box["error"]
    return box.get("value")


def only(errors, fn, *args):
    """fn(*args) may succeed or raise one of errors with non-empty one-line messages (a config
    error may hold several, one per mistake of the file)."""
    try:
        return within(LIMIT_S, fn, *args)
    except errors as exc:
        messages = getattr(exc, "messages", None) or [str(exc)]
        assert str(exc) == "\n".join(messages)
        for msg in messages:
            assert msg and "\n" not in msg.strip(), repr(msg)
        return None


json_leaf = st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True) | st.text(max_size=12)
json_value = st.recursive(json_leaf, lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6), c, max_size=3),
                          max_leaves=8)


def mutate(doc, path, value, delete):
    """Set (or delete) the item at a key path inside a copy of a JSON document."""
    doc = json.loads(json.dumps(doc))
    node = doc
    for key in path[:-1]:
        if isinstance(node, dict) and key in node:
            node = node[key]
        elif isinstance(node, list) and isinstance(key, int) and key < len(node):
            node = node[key]
        else:
            return doc
    last = path[-1]
    if isinstance(node, dict) or (isinstance(node, list) and isinstance(last, int) and last < len(node)):
        if delete and isinstance(node, dict):
            node.pop(last, None)
        else:
            node[last] = value
    return doc


def key_paths(doc, prefix=()):
    out = [prefix] if prefix else []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += key_paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:3]):
            out += key_paths(v, prefix + (i,))
    return out


# -- configs ---------------------------------------------------------------------------------
def toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return {float("inf"): "inf", float("-inf"): "-inf"}.get(v, "nan" if v != v else repr(v))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


TABLES = ["graph", "recorded", "scene", "flaky_scene", "recorder", "infer", "null", "extra"]
KEYS = ["source", "stages", "sinks", "mode", "policy", "queue_size", "reopen", "stall_s", "max_reopens", "kind",
        "path", "format", "rate", "speed", "loop", "skip_bad", "width", "height", "frames", "fps", "die_at",
        "bundle", "threads", "providers", "classes", "out", "mode", "png_level", "bogus"]
toml_scalar = (st.booleans() | st.integers(-5, 10**4) | st.floats() | st.text(max_size=10)
               | st.sampled_from(TABLES + ["recorded", "block", "latest", "threaded", "sequential", "always"]))
toml_any = st.recursive(toml_scalar, lambda c: st.lists(c, max_size=3) | st.dictionaries(st.sampled_from(KEYS), c, max_size=2),
                        max_leaves=5)
configs = st.dictionaries(st.sampled_from(TABLES), st.dictionaries(st.sampled_from(KEYS), toml_any, max_size=4) | toml_scalar,
                          max_size=4)


def config_text(cfg):
    lines = []
    for table, body in cfg.items():
        if isinstance(body, dict):
            lines.append(f"[{table}]")
            lines += [f"{k} = {toml_value(v)}" for k, v in body.items()]
        else:
            lines.insert(0, f"{table} = {toml_value(body)}")
    return "\n".join(lines) + "\n"


@FUZZ
@given(configs)
def test_fuzzed_config_structure_gives_config_errors_only(cfg):
    only(ConfigError, lambda: load_config(text=config_text(cfg)))


@FUZZ
@given(st.text(max_size=200))
def test_fuzzed_config_text_gives_config_errors_only(text):
    only(ConfigError, lambda: load_config(text=text))


@FUZZ
@given(st.lists(st.text(max_size=30), max_size=3))
def test_fuzzed_overrides_give_config_errors_only(overrides):
    only(ConfigError, lambda: load_config(overrides=overrides))


@CLI_FUZZ
@given(configs)
@pytest.mark.slow
def test_cli_validate_of_a_fuzzed_config_exits_cleanly(cfg):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bad.toml"
        path.write_text(config_text(cfg))
        p = arborseg("validate", path, timeout=30)
    assert "Traceback" not in p.stderr
    if p.returncode == 0:
        assert p.stdout.startswith("ok: ")
    else:
        lines = p.stderr.splitlines()
        assert p.returncode == 2 and lines and p.stderr.endswith("\n"), p.stderr
        assert all(line.startswith("arborseg: error: ") and len(line) > 17 for line in lines), p.stderr


# -- model bundles ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def good_bundle(tmp_path_factory):
    path = tmp_path_factory.mktemp("bundle") / "good"
    make_bundle(path, depth_channels=3)
    return path


def load_and_open(path):
    from edge.infer.session import create_session

    b = load_bundle(path)
    sess, _ = create_session(b.onnx_path, ["CPUExecutionProvider"], 1)
    check_onnx_io(b, sess)
    return b


def copy_bundle(good, d):
    dst = Path(d) / "b"
    shutil.copytree(good, dst)
    return dst


BUNDLE_PATHS = [("format",), ("version",), ("model_id",), ("run",), ("onnx",), ("classes",), ("classes", "names"),
                ("classes", "palette"), ("classes", "palette", 0), ("input_size",), ("input_size", 0),
                ("inputs",), ("inputs", 0), ("inputs", 0, "name"), ("inputs", 0, "shape"), ("inputs", 0, "shape", 1),
                ("inputs", 0, "normalisation"), ("inputs", 0, "normalisation", "mean"),
                ("inputs", 0, "normalisation", "scale"), ("inputs", 1, "shape", 1), ("inputs", 1, "normalisation", "std"),
                ("depth_encoding",), ("depth_encoding", "name"), ("depth_encoding", "ranges"),
                ("depth_encoding", "ranges", "depth_max"), ("outputs",), ("outputs", 0), ("outputs", 0, "name"),
                ("architecture",)]


@FUZZ
@given(path=st.sampled_from(BUNDLE_PATHS), value=json_value, delete=st.booleans())
@example(path=("version",), value="one", delete=False)
@example(path=("inputs",), value=[], delete=False)
@example(path=("outputs",), value="logits", delete=False)
@example(path=("input_size", 0), value=float("inf"), delete=False)
@example(path=("inputs", 0, "normalisation", "mean"), value=5, delete=False)
@example(path=("depth_encoding", "ranges", "depth_max"), value="far", delete=False)
@example(path=("depth_encoding", "name"), value=[], delete=False)
@example(path=("classes", "palette", 0), value=None, delete=False)
@example(path=("onnx",), value=["a"], delete=False)
def test_fuzzed_model_json_gives_bundle_errors_only(good_bundle, path, value, delete):
    meta = json.loads((good_bundle / "model.json").read_text())
    with tempfile.TemporaryDirectory() as d:
        b = copy_bundle(good_bundle, d)
        (b / "model.json").write_text(json.dumps(mutate(meta, path, value, delete)))
        only(BundleError, load_and_open, b)


@FUZZ
@given(data=st.data(), raw=st.binary(max_size=64))
def test_fuzzed_bundle_bytes_give_bundle_errors_only(good_bundle, data, raw):
    which = data.draw(st.sampled_from(["model.json", "model.onnx"]))
    with tempfile.TemporaryDirectory() as d:
        b = copy_bundle(good_bundle, d)
        blob = (b / which).read_bytes()
        how = data.draw(st.sampled_from(["replace", "truncate", "flip"]))
        if how == "replace":
            blob = raw
        elif how == "truncate":
            blob = blob[: data.draw(st.integers(0, len(blob) - 1))]
        else:
            i = data.draw(st.integers(0, len(blob) - 1))
            blob = blob[:i] + bytes([blob[i] ^ 0xFF]) + blob[i + 1:]
        (b / which).write_bytes(blob)
        only(BundleError, load_and_open, b)


@pytest.mark.slow
def test_cli_run_with_a_bad_bundle_exits_2_with_one_line(good_bundle, tmp_path):
    b = copy_bundle(good_bundle, tmp_path)
    (b / "model.onnx").write_bytes(b"\x08\x07garbage")
    (b / "model.json").write_text('{"format": "arborseg-model-bundle", "version": "one"}')
    p = arborseg("run", "--set", "graph.source=recorded", "--set", 'graph.stages=["infer"]', "--set", f'infer.bundle="{b}"',
                 "--set", 'graph.sinks=["null"]')
    assert p.returncode == 2 and "Traceback" not in p.stderr and p.stderr.count("\n") == 1, p.stderr
    assert p.stderr.startswith(f"arborseg: error: infer: {b}/model.json: ")


# -- recordings ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def good_recording(tmp_path_factory):
    from edge.frame import Intrinsics

    intr = Intrinsics(fx=20.0, fy=20.0, cx=7.5, cy=5.5, width=16, height=12)
    path = tmp_path_factory.mktemp("rec") / "good"
    with RecordingWriter(path, intr) as w:
        for i in range(3):
            w.write(make_frame(intr, i), pred=make_frame(intr, i + 10).gt_labels)
    return path


def read_all(path, skip_bad):
    r = open_recording(path, skip_bad=skip_bad)
    return [x.frame.seq for x in r]


def copy_recording(good, d):
    dst = Path(d) / "r"
    shutil.copytree(good, dst)
    return dst


META_PATHS = [("format",), ("version",), ("intrinsics",), ("intrinsics", "fx"), ("intrinsics", "width"),
              ("intrinsics", "height"), ("intrinsics", "pixel_origin"), ("depth_scale",), ("classes",),
              ("classes", "names"), ("classes", "palette"), ("classes", "version"), ("source_id",)]
ENTRY_PATHS = [("seq",), ("t_capture_ns",), ("t_wall_ns",), ("rgb",), ("depth",), ("labels",), ("pred",),
               ("gravity",), ("gravity", 0), ("camera_height",), ("pose",), ("pose", 0), ("pose", 0, 0)]
recording_paths = st.tuples(st.just("meta.json"), st.sampled_from(META_PATHS)) | \
    st.tuples(st.sampled_from(["frames.jsonl:0", "frames.jsonl:2"]), st.sampled_from(ENTRY_PATHS))


@FUZZ
@given(where=recording_paths, value=json_value, delete=st.booleans(), skip_bad=st.booleans())
@example(where=("meta.json", ("depth_scale",)), value="x", delete=False, skip_bad=False)
@example(where=("meta.json", ("intrinsics",)), value=[1, 2], delete=False, skip_bad=False)
@example(where=("meta.json", ("intrinsics", "width")), value=-3, delete=False, skip_bad=False)
@example(where=("meta.json", ("classes",)), value={"name": 1}, delete=False, skip_bad=False)
@example(where=("frames.jsonl:0", ("seq",)), value="zero", delete=False, skip_bad=True)
@example(where=("frames.jsonl:0", ("rgb",)), value=5, delete=False, skip_bad=False)
@example(where=("frames.jsonl:2", ("rgb",)), value="../../etc", delete=False, skip_bad=False)
@example(where=("frames.jsonl:0", ("pose",)), value=[[1]], delete=False, skip_bad=False)
@example(where=("frames.jsonl:0", ("gravity",)), value=[0, 0, 0], delete=False, skip_bad=False)
@example(where=("frames.jsonl:0", ("camera_height",)), value="high", delete=False, skip_bad=False)
@example(where=("frames.jsonl:0", ("t_wall_ns",)), value=float("inf"), delete=False, skip_bad=False)
@pytest.mark.slow
def test_fuzzed_recording_json_gives_recording_errors_only(good_recording, where, value, delete, skip_bad):
    file, path = where
    with tempfile.TemporaryDirectory() as d:
        r = copy_recording(good_recording, d)
        if file == "meta.json":
            meta = json.loads((r / "meta.json").read_text())
            (r / "meta.json").write_text(json.dumps(mutate(meta, path, value, delete)))
        else:
            lines = (r / "frames.jsonl").read_text().splitlines()
            i = int(file.split(":")[1])
            entry = json.loads(lines[i])
            lines[i] = json.dumps(mutate(entry, path, value, delete))
            (r / "frames.jsonl").write_text("\n".join(lines) + "\n")
        only(RecordingError, read_all, r, skip_bad)


@FUZZ
@given(data=st.data(), raw=st.binary(max_size=80), skip_bad=st.booleans())
@pytest.mark.slow
def test_fuzzed_recording_bytes_give_recording_errors_only(good_recording, data, raw, skip_bad):
    with tempfile.TemporaryDirectory() as d:
        r = copy_recording(good_recording, d)
        files = sorted(str(p.relative_to(r)) for p in r.rglob("*") if p.is_file())
        target = r / data.draw(st.sampled_from(files))
        blob = target.read_bytes()
        how = data.draw(st.sampled_from(["replace", "truncate", "flip"]))
        if how == "replace":
            blob = raw
        elif how == "truncate":
            blob = blob[: data.draw(st.integers(0, len(blob) - 1))]
        else:
            i = data.draw(st.integers(0, len(blob) - 1))
            blob = blob[:i] + bytes([blob[i] ^ data.draw(st.integers(1, 255))]) + blob[i + 1:]
        target.write_bytes(blob)
        only(RecordingError, read_all, r, skip_bad)


@pytest.mark.parametrize("damage", ["meta", "index", "png"])
def test_cli_run_on_a_damaged_recording_exits_with_one_line(good_recording, tmp_path, damage):
    r = copy_recording(good_recording, tmp_path)
    if damage == "meta":
        (r / "meta.json").write_text('{"format": "arborseg-recording", "intrinsics": [1, 2], "depth_scale": "x"}')
    elif damage == "index":
        (r / "frames.jsonl").write_text('{"seq": "zero", "t_capture_ns": [], "t_wall_ns": 1, "rgb": 5, "depth": null}\n')
    else:
        (r / "rgb" / "000001.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 30)
    p = arborseg("run", "--set", "graph.source=recorded", "--set", "graph.stages=[]", "--set", f'recorded.path="{r}"',
                 "--set", 'graph.sinks=["null"]')
    assert p.returncode in (1, 2) and "Traceback" not in p.stderr, p.stderr
    errors = [ln for ln in p.stderr.splitlines() if ln.startswith("arborseg: error: ")]
    assert len(errors) == 1 and str(r) in errors[0], p.stderr
