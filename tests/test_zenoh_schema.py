"""The wire schema, the derived images and the stats document: pure functions, no session."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import PY, ROOT
from edge.classes import SIX
from edge.drawing import overlay
from edge.zenoh import render, schema
from edge.zenoh.session import SessionSettings, config_entries
from edge.zenoh.stats import StatsWindow

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel


def test_labels_png_round_trip_is_bit_exact_for_every_id():
    rng = np.random.default_rng(3)
    labels = rng.integers(0, 6, (424, 512), dtype=np.uint8)
    labels[:3] = 255  # void survives too
    data = schema.encode_labels(labels)
    assert data.startswith(b"\x89PNG")
    assert len(data) < labels.nbytes
    out = schema.decode_labels(data, "k", (424, 512))
    assert out.dtype == np.uint8 and np.array_equal(out, labels)


def test_decode_rejects_wrong_kind_and_shape_naming_the_key():
    depth = schema.encode_depth_mm(np.full((4, 5), 1234, np.uint16))
    with pytest.raises(schema.SchemaError, match="arborseg/r/c/labels.*8-bit single-channel"):
        schema.decode_labels(depth, "arborseg/r/c/labels")
    lab = schema.encode_labels(np.zeros((4, 5), np.uint8))
    with pytest.raises(schema.SchemaError, match="4x5 .*says 5x4"):
        schema.decode_labels(lab, "k", (5, 4))
    with pytest.raises(schema.SchemaError, match="truncated"):
        schema.decode_labels(lab[:-12], "k")
    with pytest.raises(schema.SchemaError, match="not a JPEG"):
        schema.decode_jpeg(lab, "k")


def test_masked_depth_removes_leaves_and_invalid_depth_in_millimetres():
    depth = np.array([[1.0, 2.5, np.nan], [0.0, 70.0, 0.0016]], np.float32)
    labels = np.array([[2, 5, 0], [0, 0, 3]], np.uint8)
    mm = render.masked_depth_mm(depth, labels)
    assert mm.dtype == np.uint16
    # leaf (5) removed, NaN / 0 / beyond 65.535 m invalid, millimetres rounded
    assert mm.tolist() == [[1000, 0, 0], [0, 0, 2]]
    back = schema.decode_depth_mm(schema.encode_depth_mm(mm), "k")
    assert np.array_equal(back, mm)
    with pytest.raises(ValueError, match="HxW must match"):
        render.masked_depth_mm(depth, labels[:1])


def test_overlay_blends_class_colours_and_keeps_void():
    rgb = np.full((2, 2, 3), 100, np.uint8)
    labels = np.array([[5, 1], [255, 0]], np.uint8)
    out = overlay(rgb, labels, SIX, alpha=0.5)
    assert out[0, 0].tolist() == [round((100 + 34) / 2), round((100 + 139) / 2), round((100 + 34) / 2)]
    assert out[1, 0].tolist() == [100, 100, 100]
    assert overlay(rgb, labels, SIX, alpha=1.0)[0, 1].tolist() == list(SIX.palette[1])


def test_class_fractions_count_pixels_per_class():
    labels = np.array([[0, 0, 5, 255]], np.uint8)
    f = render.class_fractions(labels, SIX)
    assert f == {"ground": 0.5, "sky": 0.0, "trunk": 0.0, "branch": 0.0, "twig": 0.0, "leaf": 0.25}


def test_attachment_round_trip_and_clear_errors():
    a = schema.Attachment(seq=7, t_capture_ns=123, width=512, height=424, classes=SIX.id, model="m1",
                          stream="labels", t_publish_ns=456, t_source_ns=9)
    d = json.loads(a.to_bytes())
    assert d == {"seq": 7, "t_capture_ns": 123, "width": 512, "height": 424, "classes": "tree6/v1", "model": "m1",
                 "stream": "labels", "t_publish_ns": 456, "t_source_ns": 9, "schema": 1}
    assert schema.Attachment.from_bytes(a.to_bytes(), "k") == a
    with pytest.raises(schema.SchemaError, match="k: sample has no attachment"):
        schema.Attachment.from_bytes(None, "k")
    with pytest.raises(schema.SchemaError, match="lacks seq"):
        schema.Attachment.from_bytes(b'{"schema": 1, "t_capture_ns": 1, "width": 1, "height": 1, "classes": "x",'
                                     b' "model": "", "stream": "labels"}', "k")
    with pytest.raises(schema.SchemaError, match="schema 2, this code reads schema 1"):
        schema.Attachment.from_bytes(b'{"schema": 2}', "k")


def test_info_document_names_keys_encodings_and_palette():
    doc = schema.info_document("r1", "c1", {"fx": 1.0, "fy": 1.0, "cx": 0.5, "cy": 0.5, "width": 2, "height": 2},
                               SIX.to_dict(), "m", 1000.0)
    assert doc["streams"]["labels"] == {"key": "arborseg/r1/c1/labels", "encoding": "image/png;arborseg.labels.u8"}
    assert doc["intrinsics"]["pixel_origin"] == 0 and doc["palette"][2] == [101, 67, 33]
    assert schema.decode_json(schema.encode_json(doc), "k") == doc


def test_stats_window_fps_latency_gaps_and_period():
    w = StatsWindow(1.0, model="m", classes="tree6/v1")
    w.add(9.5, 0, 1000, latency_ms=1.0, encode_ms=1.0, marks={}, fractions={})
    assert w.due(9.5)  # the first document goes out with the first frame
    first = w.emit(9.5)
    assert first["frames"] == 1 and first["fps"] is None and first["model"] == "m"
    w.add(9.9, 0, 1000, latency_ms=1.0, encode_ms=1.0, marks={}, fractions={})  # seq 0 again: not a gap
    assert not w.due(9.9)
    w.emit(10.0)
    for i, seq in enumerate([0, 1, 2, 5, 6]):
        w.add(10.0 + 0.2 * i, seq, 1000 + seq, latency_ms=2.0 + i, encode_ms=1.0,
              marks={"infer": (0, 4_000_000)}, fractions={"leaf": 0.1 * i})
        assert not w.due(10.0 + 0.2 * i)
    w.count("frames_without_labels")
    assert w.due(11.0)
    doc = w.emit(11.0)
    assert doc["fps"] == pytest.approx(5.0)
    assert doc["frames"] == 7 and doc["seq"] == 6
    assert doc["drops"] == {"upstream_seq_gaps": 2, "frames_without_labels": 1}
    assert doc["latency_ms"]["capture_to_publish_p50"] == pytest.approx(4.0)
    assert doc["latency_ms"]["stages_p50"] == {"infer": pytest.approx(4.0)}
    assert doc["class_fractions"] == {"leaf": pytest.approx(0.4)}
    assert not w.pending() and not w.due(11.5)


def test_session_entries_loopback_peer_no_scouting_no_shm():
    e = config_entries(SessionSettings())
    assert json.loads(e["mode"]) == "peer"
    assert json.loads(e["listen/endpoints"]) == ["tcp/127.0.0.1:7447"]
    assert json.loads(e["connect/endpoints"]) == []
    assert e["scouting/multicast/enabled"] == "false"
    assert e["transport/shared_memory/enabled"] == "false"
    assert json.loads(e["connect/retry"]) == {"period_init_ms": 100, "period_max_ms": 250, "period_increase_factor": 1.5}


def test_session_config_is_accepted_by_zenoh():
    from edge.zenoh.session import build_config

    cfg = build_config(SessionSettings(mode="client", listen=[], connect=["tcp/127.0.0.1:7447"], shared_memory=True))
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is True
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


@pytest.mark.parametrize("setting, message", [
    ("zenoh.mode=\"mesh\"", "zenoh.mode: expected one of peer, client, router"),
    ("zenoh.listen=[\"127.0.0.1:7447\"]", "zenoh.listen[0]: expected an endpoint PROTO/HOST:PORT"),
    ("zenoh.robot=\"a/b\"", "zenoh.robot: expected letters"),
    ("zenoh.streams=[\"labels\",\"rgb\"]", "zenoh.streams: unknown stream"),
    ("zenoh.labels_from=\"model\"", "zenoh.labels_from: expected one of pred, gt, pred_or_gt"),
    ("zenoh.mode=\"client\"", "zenoh.connect: client mode needs at least one router"),
    ("zenoh.zenoh_config=\"/nonexistent.json5\"", "zenoh.zenoh_config: file not found"),
])
def test_sink_config_errors_name_the_key(setting, message):
    from edge.config import ConfigError, load_config

    with pytest.raises(ConfigError, match=message.replace("[", r"\[")):
        load_config(overrides=["graph.sinks=[\"zenoh\"]", setting])


def test_config_validation_and_help_do_not_import_zenoh():
    code = ("import sys, contextlib, io\n"
            "from edge.config import load_config\n"
            "load_config(overrides=['graph.sinks=[\"zenoh\"]'])\n"
            "from edge.cli.main import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n"
            "        main(['subscribe', '--help'])\n"
            "    except SystemExit:\n"
            "        pass\n"
            "print(sorted(m for m in ('zenoh', 'torch') if m in sys.modules))")
    out = subprocess.run([PY, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60, check=True).stdout
    assert out.strip() == "[]"


def test_example_publish_config_validates():
    from conftest import arborseg

    p = arborseg("validate", ROOT / "deploy" / "zenoh" / "edge-publish.toml", timeout=60)
    assert p.returncode == 0, p.stderr
