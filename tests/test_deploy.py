"""Deployment: systemd units, udev rules, install.sh staging/idempotence/uninstall, profiles."""
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from edge.config import load_config
from edge.registry import KINDS, resolve

from conftest import ROOT
from tiny_model import make_bundle

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

INSTALL = ROOT / "deploy" / "install.sh"
UNITS = sorted((ROOT / "systemd").glob("*.service"))
PROFILES = sorted((ROOT / "deploy" / "profiles").glob("*.toml"))
SHIPPED = {  # staged path -> source in the checkout
    "etc/arborseg/oakd-drone.toml": "deploy/profiles/oakd-drone.toml",
    "etc/arborseg/kinect-pole.toml": "deploy/profiles/kinect-pole.toml",
    "etc/arborseg/replay.toml": "deploy/profiles/replay.toml",
    "etc/arborseg/groundstation.env": "deploy/groundstation.env",
    "etc/systemd/system/arborseg-edge@.service": "systemd/arborseg-edge@.service",
    "etc/systemd/system/arborseg-groundstation.service": "systemd/arborseg-groundstation.service",
    "etc/udev/rules.d/60-arborseg.rules": "deploy/udev/60-arborseg.rules",
    "usr/lib/sysusers.d/arborseg.conf": "deploy/sysusers/arborseg.conf",
}
MANIFEST = "opt/arborseg/install-manifest.txt"


def install(*args, check=True):
    p = subprocess.run(["bash", str(INSTALL), *map(str, args)], capture_output=True, text=True, timeout=120)
    if check:
        assert p.returncode == 0, p.stdout + p.stderr
    return p


def tree(root: Path) -> dict[str, tuple[bytes, int, int]]:
    """Every file under root: relative path -> (content, mode, mtime_ns)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() or p.is_symlink():
            st = p.lstat()
            out[str(p.relative_to(root))] = (p.read_bytes(), st.st_mode & 0o7777, st.st_mtime_ns)
    return out


def unit_settings(path: Path) -> dict[str, list[str]]:
    """section.key -> values (a key may repeat, e.g. DeviceAllow)."""
    out: dict[str, list[str]] = {}
    section = ""
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.setdefault(f"{section}.{key.strip()}", []).append(value.strip())
    return out


# -- systemd units ---------------------------------------------------------------------------
def verify(unit_dir: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["systemd-analyze", "verify", "--man=no", *sorted(map(str, unit_dir.glob("*.service")))],
                          capture_output=True, text=True, timeout=60)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd not installed (make apt-test)")
def test_staged_units_pass_systemd_analyze_verify(tmp_path):
    stage = tmp_path / "stage"
    install("--root", stage, "--no-venv")
    # verify checks that ExecStart's binary exists. The staged tree has no venv (--no-venv), so
    # verify copies of the staged units whose /opt/arborseg/venv points at the venv running this
    # test: its real bin/arborseg. Nothing else in the units is changed.
    venv = Path(sys.prefix)
    assert (venv / "bin" / "arborseg").is_file()
    units = tmp_path / "units"
    units.mkdir()
    staged = sorted((stage / "etc/systemd/system").glob("*.service"))
    assert [u.name for u in staged] == ["arborseg-edge@.service", "arborseg-groundstation.service"]
    for u in staged:
        text = u.read_text()
        assert text.count("/opt/arborseg/venv/bin/arborseg") == 1
        (units / u.name).write_text(text.replace("/opt/arborseg/venv", str(venv)))
    p = verify(units)
    assert p.returncode == 0 and p.stdout.strip() == "" and p.stderr.strip() == "", p.stdout + p.stderr
    # and verify does catch a broken unit: an unknown key, and a missing binary
    bad = tmp_path / "bad"
    bad.mkdir()
    text = (units / "arborseg-edge@.service").read_text()
    (bad / "arborseg-edge@.service").write_text(text.replace("Restart=on-failure", "Restart=sometimes"))
    p = verify(bad)
    assert "Failed to parse service restart specifier, ignoring: sometimes" in p.stderr
    (bad / "arborseg-edge@.service").write_text(text.replace(str(venv), "/nonexistent"))
    p = verify(bad)
    assert p.returncode != 0 and "/nonexistent/bin/arborseg is not executable" in p.stderr


def test_edge_unit_settings():
    s = unit_settings(ROOT / "systemd" / "arborseg-edge@.service")
    one = {k: v[0] for k, v in s.items()}
    assert one["Service.Type"] == "notify" and one["Service.NotifyAccess"] == "main"
    assert one["Service.ExecStart"] == "/opt/arborseg/venv/bin/arborseg run --quiet --config /etc/arborseg/%i.toml"
    assert float(one["Service.WatchdogSec"]) > 2.0  # longer than graph.stall_s in the profiles
    assert one["Service.Restart"] == "on-failure" and float(one["Service.RestartSec"]) > 0
    for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp"):
        assert one[f"Service.{key}"] == "yes", key
    assert one["Service.ProtectSystem"] == "strict" and one["Service.DevicePolicy"] == "closed"
    assert one["Service.ReadWritePaths"].lstrip("-") == "/var/lib/arborseg"
    # devices: USB cameras and the serial port only
    assert sorted(s["Service.DeviceAllow"]) == ["char-ttyACM rw", "char-ttyUSB rw", "char-usb_device rw"]
    assert one["Service.User"] == "arborseg" and set(one["Service.SupplementaryGroups"].split()) == {"plugdev", "dialout"}
    assert one["Service.StandardOutput"] == one["Service.StandardError"] == "journal"
    assert one["Service.CapabilityBoundingSet"] == ""


def test_groundstation_unit_runs_subscribe_without_devices():
    s = {k: v[0] for k, v in unit_settings(ROOT / "systemd" / "arborseg-groundstation.service").items()}
    assert s["Service.ExecStart"].startswith("/opt/arborseg/venv/bin/arborseg subscribe")
    assert s["Service.PrivateDevices"] == "yes" and s["Service.ProtectSystem"] == "strict"
    assert s["Service.EnvironmentFile"] == "/etc/arborseg/groundstation.env"
    assert s["Service.Restart"] == "on-failure"


def test_udev_rules_give_plugdev_the_cameras():
    rules = [ln for ln in (ROOT / "deploy/udev/60-arborseg.rules").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    ids = set()
    for ln in rules:
        keys = dict(re.findall(r'(\w+(?:\{\w+\})?)(?:==|=)"([^"]*)"', ln))
        assert keys["SUBSYSTEM"] == "usb" and keys["MODE"] == "0660" and keys["GROUP"] == "plugdev", ln
        ids.add((keys["ATTRS{idVendor}"], keys.get("ATTRS{idProduct}")))
    assert ids == {("03e7", None), ("045e", "02c4"), ("045e", "02d8")}


# -- install.sh ------------------------------------------------------------------------------
@pytest.mark.slow
def test_staged_install_file_by_file_then_idempotent_then_uninstall(tmp_path):
    bundle = tmp_path / "bundle"
    make_bundle(bundle, depth_channels=0)
    stage = tmp_path / "stage"
    p = install("--root", stage, "--no-venv", "--model", bundle)
    files = tree(stage)
    want = dict(SHIPPED)
    want |= {"opt/arborseg/models/default/model.json": None, "opt/arborseg/models/default/model.onnx": None}
    assert set(files) == set(want) | {MANIFEST}
    for rel, src in want.items():
        content, mode, _ = files[rel]
        source = ROOT / src if src else bundle / Path(rel).name
        assert content == source.read_bytes(), rel
        assert mode == 0o644, (rel, oct(mode))
    assert "venv skipped (--no-venv)" in p.stdout
    # the manifest lists every file with its sha256, and the directories it created
    import hashlib

    manifest = files[MANIFEST][0].decode().splitlines()
    recorded = {ln.split()[2]: ln.split()[1] for ln in manifest if ln.startswith("file ")}
    assert recorded == {"/" + rel: hashlib.sha256(files[rel][0]).hexdigest() for rel in want}
    assert "dir /etc/arborseg" in manifest and "dir /opt/arborseg/models/default" in manifest

    # a second run changes nothing: same files, same bytes, same mtimes
    p = install("--root", stage, "--no-venv", "--model", bundle)
    assert tree(stage) == files
    assert "nothing to do: already installed" in p.stdout and "installed /" not in p.stdout

    # an admin's edit of a profile survives a re-install; the shipped one goes next to it
    (stage / "etc/arborseg/replay.toml").write_text("# mine\n")
    p = install("--root", stage, "--no-venv", "--model", bundle)
    assert "kept /etc/arborseg/replay.toml (changed locally)" in p.stdout
    assert (stage / "etc/arborseg/replay.toml").read_text() == "# mine\n"
    assert (stage / "etc/arborseg/replay.toml.dist").read_bytes() == (ROOT / "deploy/profiles/replay.toml").read_bytes()
    again = tree(stage)
    install("--root", stage, "--no-venv", "--model", bundle)
    assert tree(stage) == again

    # uninstall removes every file and directory it put there, and keeps the edited profile
    p = install("--root", stage, "--uninstall")
    assert "kept /etc/arborseg/replay.toml (changed since it was installed)" in p.stdout
    left = [str(x.relative_to(stage)) for x in stage.rglob("*")]
    assert sorted(left) == ["etc", "etc/arborseg", "etc/arborseg/replay.toml"]
    # a fresh cycle removes exactly what that install created: /etc/arborseg existed before it
    (stage / "etc/arborseg/replay.toml").unlink()
    install("--root", stage, "--no-venv")
    install("--root", stage, "--uninstall")
    assert sorted(str(x.relative_to(stage)) for x in stage.rglob("*")) == ["etc", "etc/arborseg"]
    fresh = tmp_path / "fresh"
    install("--root", fresh, "--no-venv", "--model", bundle)
    install("--root", fresh, "--uninstall")
    assert list(fresh.iterdir()) == []


def test_install_without_a_model_bundle_says_so_and_continues(tmp_path):
    p = install("--root", tmp_path / "s", "--no-venv", "--model", tmp_path / "nowhere")
    assert f"no model bundle at {tmp_path / 'nowhere'}" in p.stdout
    assert set(tree(tmp_path / "s")) == set(SHIPPED) | {MANIFEST}


def test_install_rejects_bad_arguments(tmp_path):
    p = install("--root", tmp_path / "s", "--extras", "oakd,gpu", check=False)
    assert p.returncode == 2 and "--extras: unknown extra 'gpu'" in p.stderr
    p = install("--bogus", check=False)
    assert p.returncode == 2 and "unknown option '--bogus'" in p.stderr
    p = install("--root", tmp_path / "empty", "--uninstall", check=False)
    assert p.returncode == 2 and "no manifest" in p.stderr
    assert not (tmp_path / "s").exists()


# -- profiles --------------------------------------------------------------------------------
def profile_kinds(raw: dict) -> set[str]:
    g = raw.get("graph", {})
    names = [g.get("source", "recorded"), *g.get("stages", []), *g.get("sinks", [])]
    names += [k for k in raw if k != "graph"]
    return {raw.get(n, {}).get("kind", n) for n in names}


def test_every_shipped_profile_validates_with_its_declared_reads_and_writes(tmp_path):
    validated = []
    for path in PROFILES:
        raw = tomllib.loads(path.read_text())
        assert profile_kinds(raw) <= set(KINDS), f"{path.name}: kinds {profile_kinds(raw) - set(KINDS)} not registered"
        # The profile names the deployed bundle (/opt/arborseg/models/default); validate it against
        # a real bundle of the shape the profile needs (RGB only, or RGB + the hha stage's encoding).
        overrides = []
        for name, table in raw.items():
            if name != "graph" and table.get("kind", name) == "infer":
                hha = [n for n in raw["graph"].get("stages", []) if raw.get(n, {}).get("kind", n) == "hha"]
                enc = getattr(resolve("hha").Config(), "encoding", "normalized") if hha else None
                bundle = tmp_path / f"{path.stem}-{name}"
                make_bundle(bundle, depth_channels=(2 if enc == "ha" else 3) if hha else 0, encoding=enc or "normalized")
                overrides.append(f'{name}.bundle="{bundle}"')
        cfg = load_config(path, overrides)
        assert cfg.graph.source == raw["graph"]["source"]
        # load_config checked the chain from the declarations: every field a stage reads is written before it
        validated.append(path.name)
    assert sorted(validated) == sorted(p.name for p in PROFILES) and len(validated) >= 3


@pytest.mark.slow
def test_replay_profile_runs_on_a_recording(tmp_path):
    """The replay profile as shipped, pointed at the demo recording and a real bundle, runs end to end."""
    from conftest import arborseg

    bundle = tmp_path / "bundle"
    make_bundle(bundle, depth_channels=0)
    out = tmp_path / "rec"
    p = arborseg("run", "--json", "--config", ROOT / "deploy/profiles/replay.toml", "--frames", "4",
                 "--set", f'recorded.path="{ROOT / "data/demo"}"', "--set", "recorded.rate=fast",
                 "--set", f'infer.bundle="{bundle}"', "--set", f'recorder.out="{out}"')
    assert p.returncode == 0, p.stderr
    from edge.recording import RecordingReader

    r = RecordingReader(out)
    assert len(r) == 4 and all(x.pred is not None for x in r)
