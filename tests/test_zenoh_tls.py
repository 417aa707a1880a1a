"""TLS and access control over loopback with the example configs of deploy/zenoh/.

The certificates are made by the test (deploy/zenoh/make-certs.sh, openssl CLI) in a
temporary directory; the example configs are used as shipped, with their certificate
directory pointed there.
"""
from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest

from conftest import PY, ROOT
from zenoh_util import free_port, read_json_line, scene_frames, start_publisher, stop

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

DEPLOY = ROOT / "deploy" / "zenoh"
PLACEHOLDER = "/etc/arborseg/zenoh/"

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")


def make_certs(d, cn="arborseg-groundstation"):
    subprocess.run(["sh", str(DEPLOY / "make-certs.sh"), str(d), "127.0.0.1", cn], check=True, timeout=60,
                   capture_output=True)


def config(tmp_path, name: str, cert_dir) -> str:
    text = (DEPLOY / name).read_text()
    assert PLACEHOLDER in text
    out = tmp_path / f"{cert_dir.name}-{name}"
    out.write_text(text.replace(PLACEHOLDER, f"{cert_dir}/"))
    return str(out)


def subscriber(*args):
    return subprocess.Popen([PY, "-m", "edge.cli.main", "subscribe", "--json", *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def summary(proc, timeout=30) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.slow
def test_tls_with_mutual_authentication_delivers_bit_exact_labels(tmp_path):
    from edge.zenoh.schema import decode_labels

    certs = tmp_path / "certs"
    make_certs(certs)
    port = free_port()
    n = 10
    good = subscriber("--connect", f"tls/127.0.0.1:{port}", "--zenoh-config",
                      config(tmp_path, "tls-groundstation.json5", certs), "--save", tmp_path / "got",
                      "--frames", n, "--duration", 25)
    # the same port without TLS: the listener speaks only TLS, so nothing may arrive
    plain = subscriber("--connect", f"tcp/127.0.0.1:{port}", "--duration", 6)
    pub = start_publisher(f"tls/127.0.0.1:{port}", n, wait_subscriber=10, hold=8,
                          zenoh_config=config(tmp_path, "tls-edge.json5", certs))
    try:
        read_json_line(pub)
        assert read_json_line(pub)["matched"] is True
        got = summary(good)
        missed = summary(plain)
    finally:
        stop(pub)
    assert got["streams"]["labels"]["received"] == n
    for f in scene_frames(n):
        data = (tmp_path / "got" / "labels" / f"{f.seq:06d}.png").read_bytes()
        assert np.array_equal(decode_labels(data, "tls labels"), f.gt_labels)
    assert missed["streams"]["labels"]["received"] == 0


@pytest.mark.slow
def test_access_control_lets_only_the_ground_station_certificate_subscribe(tmp_path):
    certs = tmp_path / "certs"
    make_certs(certs)
    intruder = tmp_path / "intruder"
    intruder.mkdir()
    for f in ("ca.crt", "ca.key"):  # the same CA signs a certificate with another name
        shutil.copy(certs / f, intruder / f)
    make_certs(intruder, cn="intruder")
    port = free_port()
    n = 10
    station = subscriber("--connect", f"tls/127.0.0.1:{port}", "--zenoh-config",
                         config(tmp_path, "tls-groundstation.json5", certs), "--frames", n, "--duration", 25)
    other = subscriber("--connect", f"tls/127.0.0.1:{port}", "--zenoh-config",
                       config(tmp_path, "tls-groundstation.json5", intruder), "--duration", 7)
    pub = start_publisher(f"tls/127.0.0.1:{port}", n, wait_subscriber=10, hold=8,
                          zenoh_config=config(tmp_path, "tls-edge-acl.json5", certs))
    try:
        read_json_line(pub)
        assert read_json_line(pub)["matched"] is True
        allowed = summary(station)
        denied = summary(other)
        # late joiners query for the latest sample: allowed for the station, denied for the other
        late_ok = summary(subscriber("--connect", f"tls/127.0.0.1:{port}", "--zenoh-config",
                                     config(tmp_path, "tls-groundstation.json5", certs), "--duration", 1.5))
        late_denied = summary(subscriber("--connect", f"tls/127.0.0.1:{port}", "--zenoh-config",
                                         config(tmp_path, "tls-groundstation.json5", intruder), "--duration", 1.5))
    finally:
        stop(pub)
    assert allowed["streams"]["labels"]["received"] == n
    assert allowed["info"] is not None, "the allowed station may query info"
    assert denied["streams"]["labels"]["received"] == 0
    assert late_ok["streams"]["labels"]["last_seq"] == n - 1 and late_ok["info"]["intrinsics"]["width"] == 64
    assert late_denied["streams"]["labels"]["received"] == 0 and late_denied["info"] is None
