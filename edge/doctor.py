"""Checks behind `arborseg doctor`: is this box ready to run a profile, and if not, what to fix.

Each check returns Check records (OK / WARN / FAIL, what was found, how to fix it). The
checks touch the real things: installed distributions, /sys/bus/usb, the device nodes,
the model bundle in an onnxruntime session, a zenoh session to the configured endpoint,
a MAVLink heartbeat on the configured URL. Every wait has a timeout. Heavy modules are
imported inside the checks that need them.
"""
from __future__ import annotations

import os
import threading
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

OK, WARN, FAIL = "OK", "WARN", "FAIL"

#: library -> (distributions that provide it, stage kinds that need it, how to install, core dependency)
LIBRARIES: dict[str, tuple[tuple[str, ...], tuple[str, ...], str, bool]] = {
    "onnxruntime": (("onnxruntime", "onnxruntime-gpu"), ("infer",), "pip install onnxruntime", True),
    "zenoh": (("eclipse-zenoh",), ("zenoh",), "pip install eclipse-zenoh", True),
    "pymavlink": (("pymavlink",), ("mavlink",), "pip install pymavlink", True),
    "opencv": (("opencv-python-headless", "opencv-python", "opencv-contrib-python"), (), "pip install 'opencv-python-headless<5'", True),
    "depthai": (("depthai",), ("oakd",), "pip install -e '.[oakd]' (depthai 3)", False),
    "pylibfreenect2": (("pylibfreenect2",), ("kinect2",),
                       "build libfreenect2 from source, then pip install -e '.[kinect]' (see docs/deploy.md)", False),
}

#: sources that need no hardware: a missing autopilot is a warning there, not a failure
HARDWARE_FREE_SOURCES = ("recorded", "synthetic", "scene", "flaky_scene")
OAK_VENDOR = "03e7"
KINECT_VENDOR, KINECT_PRODUCTS = "045e", ("02c4", "02d8")
ZENOH_KEYS = ("connect", "endpoint", "endpoints", "router", "peer")
MAVLINK_KEYS = ("url", "connection", "connect", "endpoint", "device", "port")


@dataclass
class Check:
    status: str
    area: str
    what: str
    fix: str = ""

    def line(self) -> str:
        text = f"{self.status:<4} {self.area}: {self.what}"
        return text + (f"\n     fix: {self.fix}" if self.fix and self.status != OK else "")


@dataclass
class UsbDevice:
    vendor: str
    product: str
    bus: int
    dev: int
    sys_path: str

    @property
    def node(self) -> str:
        return f"/dev/bus/usb/{self.bus:03d}/{self.dev:03d}"


def with_timeout(seconds: float, fn: Callable[[], Any]) -> Any:
    """Run fn in a helper thread; TimeoutError if it has not returned in time (never a hang)."""
    box: dict = {}

    def call() -> None:
        try:
            box["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
            box["error"] = exc

    t = threading.Thread(target=call, name="doctor-probe", daemon=True)
    t.start()
    t.join(seconds)
    if t.is_alive():
        raise TimeoutError(f"no answer within {seconds:g} s")
    if "error" in box:
        raise box["error"]
    return box.get("value")


# -- what the config uses ------------------------------------------------------------------
def config_kinds(raw: dict) -> dict[str, str]:
    """Table name -> kind for the stages the graph uses (from raw TOML, so a broken config still tells)."""
    g = raw.get("graph", {}) if isinstance(raw.get("graph"), dict) else {}
    names = [g.get("source", "recorded"), *g.get("stages", []), *g.get("sinks", [])]
    out = {}
    for n in names:
        if isinstance(n, str):
            table = raw.get(n, {})
            kind = table.get("kind", n) if isinstance(table, dict) else n
            out[n] = kind if isinstance(kind, str) else n
    return out


def tables_of_kind(raw: dict, kind: str) -> list[tuple[str, dict]]:
    return [(n, raw.get(n) if isinstance(raw.get(n), dict) else {}) for n, k in config_kinds(raw).items() if k == kind]


def first_key(table: dict, keys: tuple[str, ...]) -> Any:
    for k in keys:
        if table.get(k):
            return table[k]
    return None


# -- libraries -------------------------------------------------------------------------------
def installed_version(dists: tuple[str, ...]) -> tuple[str, str] | None:
    from importlib import metadata

    for d in dists:
        try:
            return d, metadata.version(d)
        except metadata.PackageNotFoundError:
            continue
    return None


def check_libraries(kinds_used: set[str]) -> list[Check]:
    out = []
    for lib, (dists, needed_by, how, core) in LIBRARIES.items():
        found = installed_version(dists)
        needed = bool(kinds_used & set(needed_by))
        if found:
            dist, version = found
            status, note = OK, ""
            if lib == "opencv" and int(version.split(".")[0]) >= 5:
                status, note = WARN, " (OpenCV 5 is not tested; pin opencv-python-headless<5)"
            out.append(Check(status, "library", f"{lib} {version} ({dist}){note}", "pip install 'opencv-python-headless<5'"))
        elif needed or core:
            why = f"this config uses {', '.join(sorted(kinds_used & set(needed_by)))}" if needed else "a core dependency"
            out.append(Check(FAIL, "library", f"{lib} is not installed ({why})", how))
        else:
            out.append(Check(WARN, "library", f"{lib} is not installed (only needed by {', '.join(needed_by)} sources)", how))
    return out


# -- devices ---------------------------------------------------------------------------------
def usb_devices(sys_root: str | Path = "/sys/bus/usb/devices") -> list[UsbDevice]:
    """USB devices as the kernel lists them (idVendor/idProduct/busnum/devnum files)."""
    out = []
    root = Path(sys_root)
    if not root.is_dir():
        return out
    for d in sorted(root.iterdir()):
        try:
            vendor = (d / "idVendor").read_text().strip().lower()
            product = (d / "idProduct").read_text().strip().lower()
            bus = int((d / "busnum").read_text())
            dev = int((d / "devnum").read_text())
        except (OSError, ValueError):
            continue  # an interface, not a device
        out.append(UsbDevice(vendor, product, bus, dev, str(d)))
    return out


def node_access(node: str) -> Check | None:
    """A FAIL when the service user could not open the device node, else None."""
    if not os.path.exists(node):
        return None  # no devtmpfs here (container); nothing to judge
    if not os.access(node, os.R_OK | os.W_OK):
        return Check(FAIL, "device", f"{node}: no read/write access for this user",
                     "install the udev rules (deploy/install.sh puts 60-arborseg.rules in /etc/udev/rules.d), "
                     "replug the camera, and add the user to group plugdev")
    return None


def check_devices(kinds_used: set[str], sys_root: str | Path = "/sys/bus/usb/devices",
                  dev_prefix: str = "", probe: bool = True) -> list[Check]:
    out = []
    usb = usb_devices(sys_root)
    oaks = [d for d in usb if d.vendor == OAK_VENDOR]
    kinects = [d for d in usb if d.vendor == KINECT_VENDOR and d.product in KINECT_PRODUCTS]
    for d in oaks + kinects:
        name = "OAK" if d.vendor == OAK_VENDOR else "Kinect v2"
        out.append(Check(OK, "device", f"{name} {d.vendor}:{d.product} on USB bus {d.bus} device {d.dev}"))
        bad = node_access(dev_prefix + d.node)
        if bad:
            out.append(bad)
    if probe and installed_version(("depthai",)) and ("oakd" in kinds_used or oaks):
        out.append(probe_oak())
    if probe and installed_version(("pylibfreenect2",)) and ("kinect2" in kinds_used or kinects):
        out.append(probe_kinect())
    wanted = [(k, label, found) for k, label, found in
              (("oakd", "OAK camera (USB vendor 03e7)", oaks), ("kinect2", "Kinect v2 (USB 045e:02c4/02d8)", kinects))
              if k in kinds_used]
    for kind, label, found in wanted:
        if not found:
            out.append(Check(FAIL, "device", f"no {label} found; the config's source is '{kind}'",
                             "plug the camera into a USB 3 port and check `lsusb`; a powered hub helps on a drone"))
    if not oaks and not kinects and not wanted:
        out.append(Check(OK, "device", "no USB camera found (no OAK 03e7, no Kinect v2 045e:02c4/02d8); this config needs none"))
    return out


def probe_oak(timeout_s: float = 5.0) -> Check:
    os.environ.setdefault("DEPTHAI_LEVEL", "error")  # depthai warns about USB on every import otherwise

    def probe():
        import depthai as dai

        return [d.getDeviceId() if hasattr(d, "getDeviceId") else str(d) for d in dai.Device.getAllAvailableDevices()]

    try:
        found = with_timeout(timeout_s, probe)
    except Exception as exc:  # noqa: BLE001 - the probe failing is the finding
        return Check(FAIL, "device", f"depthai probe failed: {type(exc).__name__}: {exc}", "reinstall depthai; check dmesg for USB errors")
    if not found:
        return Check(WARN, "device", "depthai sees no OAK device",
                     "plug the OAK in (USB 3, short cable); if lsusb lists 03e7 but depthai does not, install the udev rules")
    return Check(OK, "device", f"depthai sees {len(found)} OAK device(s): {', '.join(found)}")


def probe_kinect(timeout_s: float = 5.0) -> Check:
    def probe():
        import pylibfreenect2 as fn2

        ctx = fn2.Freenect2()
        return [ctx.getDeviceSerialNumber(i) for i in range(ctx.enumerateDevices())]

    try:
        found = with_timeout(timeout_s, probe)
    except Exception as exc:  # noqa: BLE001
        return Check(FAIL, "device", f"libfreenect2 probe failed: {type(exc).__name__}: {exc}", "check the libfreenect2 build (Protonect)")
    if not found:
        return Check(WARN, "device", "libfreenect2 sees no Kinect v2", "Kinect v2 needs a USB 3 controller and its own power supply")
    return Check(OK, "device", f"libfreenect2 sees Kinect v2 {', '.join(map(str, found))}")


def check_serial(url: str) -> Check | None:
    """For a MAVLink URL that is a serial device path: does it exist and may we open it."""
    path = url.split(",")[0]
    if not path.startswith("/dev/"):
        return None
    if not os.path.exists(path):
        return Check(FAIL, "device", f"serial port {path} does not exist",
                     "check the cable to the autopilot; `ls /dev/ttyACM* /dev/ttyUSB*` lists the ports")
    if not os.access(path, os.R_OK | os.W_OK):
        return Check(FAIL, "device", f"serial port {path}: no read/write access", "add the user to group dialout")
    return Check(OK, "device", f"serial port {path} is accessible")


# -- model bundle ----------------------------------------------------------------------------
def check_bundle(path: str) -> Check:
    """The bundle loads, its graph matches model.json, and its self-test probe passes on this CPU."""
    from . import cpu
    from .infer.bundle import BundleError, check_onnx_io, load_bundle
    from .infer.selftest import MIN_AGREEMENT, run_probe

    try:
        b = load_bundle(path)
        from .infer.session import create_session

        sess, providers = create_session(b.onnx_path, None, 1)
        check_onnx_io(b, sess)
        probe = run_probe(b, sess)
    except BundleError as exc:
        return Check(FAIL, "bundle", str(exc),
                     "install a model bundle (deploy/install.sh --model DIR, or `arborseg export`) and point infer.bundle at it")
    except ImportError as exc:
        return Check(FAIL, "bundle", f"{path}: cannot check without onnxruntime ({exc})", "pip install onnxruntime")
    depth = f" + {b.depth_encoding} depth" if b.depth else ""
    what = (f"{b.path}: {b.model_id} ({b.architecture}), {b.width}x{b.height} RGB{depth}, "
            f"{len(b.classes.names)} classes, runs on {providers[0]}")
    if probe is None:
        return Check(WARN, "bundle", f"{what}; no self-test probe, so its numerics on this CPU are unchecked",
                     "arborseg requantize BUNDLE --out DIR writes one (probe.npz)")
    test = f"self-test: {100 * probe.agreement:.2f} % of the probe's labels match the reference"
    if probe.ok:
        return Check(OK, "bundle", f"{what}; {test}")
    return Check(WARN, "bundle", f"{what}; {test} (< {100 * MIN_AGREEMENT:.0f} %) on this CPU ({cpu.describe()}): "
                                 "the infer stage will run the graph unfused, about twice the CPU time",
                 "re-export the bundle with weights within +-64: arborseg requantize BUNDLE --out DIR")


def check_cpu() -> Check:
    """The instruction set that decides onnxruntime's INT8 kernels."""
    from . import cpu

    return Check(OK, "cpu", cpu.describe())


# -- zenoh -----------------------------------------------------------------------------------
def check_zenoh(endpoint: str, timeout_s: float = 2.0) -> Check:
    """Open a client session to the endpoint (multicast scouting off) and see who answers."""
    try:
        import zenoh
    except ImportError:
        return Check(FAIL, "zenoh", f"cannot check {endpoint}: eclipse-zenoh is not installed", "pip install eclipse-zenoh")

    def probe():
        zenoh.init_log_from_env_or("error")
        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("connect/endpoints", f'["{endpoint}"]')
        c.insert_json5("connect/timeout_ms", str(int(timeout_s * 1000)))
        c.insert_json5("connect/exit_on_failure", "true")
        with zenoh.open(c) as s:
            return [str(z) for z in s.info.routers_zid()] + [str(z) for z in s.info.peers_zid()]

    t0 = time.monotonic()
    try:
        peers = with_timeout(timeout_s + 3.0, probe)
    except Exception as exc:  # noqa: BLE001 - ZError, a bad endpoint string, a timeout
        msg = str(exc).split(" at /")[0]  # drop zenoh's source location
        return Check(FAIL, "zenoh", f"{endpoint}: unreachable ({msg})",
                     "start the peer/router there (the ground station, `arborseg subscribe`), check the address and "
                     "the firewall; endpoints look like tcp/10.0.0.2:7447")
    ms = (time.monotonic() - t0) * 1000
    return Check(OK, "zenoh", f"{endpoint}: session open in {ms:.0f} ms, {len(peers)} peer(s)/router(s) answer")


def check_listen(name: str, endpoint: str) -> Check:
    """A peer that listens (the edge's own zenoh endpoint): the address must be free to bind."""
    import socket

    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto not in ("tcp", "udp") or not port.isdigit():
        return Check(WARN, "zenoh", f"[{name}] listens on {endpoint}: not checked (only tcp/udp HOST:PORT are)")
    kind = socket.SOCK_STREAM if proto == "tcp" else socket.SOCK_DGRAM
    with socket.socket(socket.AF_INET6 if host.startswith("[") else socket.AF_INET, kind) as s:
        try:
            s.bind((host.strip("[]"), int(port)))
        except OSError as exc:
            return Check(FAIL, "zenoh", f"[{name}] listens on {endpoint}: cannot bind it ({exc.strerror})",
                         "another process holds the port (a running edge?); stop it or set zenoh.listen to a free one")
    return Check(OK, "zenoh", f"[{name}] listens on {endpoint}: free to bind; the ground station connects there")


# -- MAVLink ---------------------------------------------------------------------------------
def check_mavlink(url: str, timeout_s: float = 3.0) -> Check:
    """Wait for a HEARTBEAT from another system on url, sending our own so a udpout peer learns us."""
    os.environ.setdefault("MAVLINK20", "1")
    try:
        from pymavlink import mavutil
    except ImportError:
        return Check(FAIL, "mavlink", f"cannot check {url}: pymavlink is not installed", "pip install pymavlink")
    me = (1, 197)  # the companion computer's system, a component id of its own (not the edge's 196)
    try:
        conn = mavutil.mavlink_connection(url, source_system=me[0], source_component=me[1], autoreconnect=False)
    except Exception as exc:  # noqa: BLE001 - bad URL, missing port
        return Check(FAIL, "mavlink", f"{url}: cannot open ({type(exc).__name__}: {exc})",
                     "use udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT or a serial device such as /dev/ttyACM0,57600")
    try:
        deadline = time.monotonic() + timeout_s
        next_beat = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_beat:
                try:
                    conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                except OSError:
                    pass  # udpout to a host that is down: keep listening
                next_beat = time.monotonic() + 0.5
            msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if msg is None or (msg.get_srcSystem(), msg.get_srcComponent()) == me:
                continue
            kind = mavutil.mavlink.enums["MAV_TYPE"].get(msg.type)
            kind = kind.name[len("MAV_TYPE_"):] if kind else str(msg.type)
            return Check(OK, "mavlink", f"{url}: heartbeat from system {msg.get_srcSystem()} component "
                                        f"{msg.get_srcComponent()} ({kind})")
    finally:
        conn.close()
    return Check(FAIL, "mavlink", f"{url}: no heartbeat within {timeout_s:g} s",
                 "is the autopilot (or MAVProxy) running and sending to this port? For ArduPilot set the serial "
                 "port's protocol to MAVLink2 (SERIALn_PROTOCOL=2) and the same baud rate as the URL")


# -- the config ------------------------------------------------------------------------------
def check_config(path: str | None, overrides: list[str]) -> tuple[list[Check], dict]:
    """Load and validate the config; returns the checks and the raw TOML (empty if unreadable)."""
    from .config import ConfigError, apply_overrides, default_config_text, load_config

    where = path or "default config"
    raw: dict = {}
    try:
        text = Path(path).read_text() if path else default_config_text()
        raw = apply_overrides(tomllib.loads(text), overrides)
    except (OSError, tomllib.TOMLDecodeError, ConfigError):
        pass  # load_config below says what is wrong
    try:
        cfg = load_config(path, overrides)
    except ConfigError as exc:
        return [Check(FAIL, "config", str(exc), f"fix the file, then `arborseg validate {path or ''}`".rstrip())], raw
    g = cfg.graph
    chain = " -> ".join([g.source, *g.stages]) + " -> [" + ", ".join(g.sinks) + "]"
    out = [Check(OK, "config", f"{where}: {chain}")]
    for name, spec in cfg.stages.items():
        target = getattr(spec.config, "out", None) if spec.kind == "recorder" else None
        if target:
            out.append(check_writable(name, target, spec.config.mode))
    return out, raw


def check_writable(name: str, target: str, mode: str = "new") -> Check:
    """The recorder's folder can be made and written, and holds no recording it would refuse."""
    from .recording import RecordingError
    from .recording.writer import check_target
    from .rundir import expand

    p = Path(expand(target)).absolute()
    try:
        check_target(p, mode)
    except RecordingError as exc:
        return Check(FAIL, "config", f"{name}.out {exc}",
                     f"set {name}.out to a new folder, or {name}.mode = \"append\" to continue that recording")
    probe = p
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if os.access(probe, os.W_OK):
        return Check(OK, "config", f"{name}.out {p}: writable")
    return Check(FAIL, "config", f"{name}.out {p}: not writable ({probe} is not writable for this user)",
                 "under the systemd unit only /var/lib/arborseg is writable (ProtectSystem=strict): put recordings there")


# -- everything ------------------------------------------------------------------------------
def run_checks(config: str | None, overrides: list[str], zenoh: list[str] | None = None,
               mavlink: list[str] | None = None, timeout_s: float = 2.0,
               sys_root: str | Path = "/sys/bus/usb/devices") -> list[Check]:
    checks, raw = check_config(config, overrides)
    kinds = set(config_kinds(raw).values())
    checks += check_libraries(kinds)
    checks.append(check_cpu())
    mav_urls = list(mavlink or [])
    if not mav_urls:
        for name, table in tables_of_kind(raw, "mavlink"):
            url = first_key(table, MAVLINK_KEYS)
            mav_urls += url if isinstance(url, list) else [url] if url else []
    checks += check_devices(kinds, sys_root)
    for url in mav_urls:
        c = check_serial(str(url))
        if c:
            checks.append(c)
    bundles = [t.get("bundle", "models/default") for _, t in tables_of_kind(raw, "infer")]
    for b in bundles:
        checks.append(check_bundle(str(b)))
    if not bundles:
        checks.append(Check(OK, "bundle", "no inference stage in this config"))
    endpoints = list(zenoh or [])
    if not endpoints:
        for name, table in tables_of_kind(raw, "zenoh"):
            ep = first_key(table, ZENOH_KEYS)
            listen = table.get("listen") if isinstance(table.get("listen"), list) else []
            if ep is None and listen:
                checks += [check_listen(name, str(e)) for e in listen]
            elif ep is None:
                checks.append(Check(WARN, "zenoh", f"[{name}] names no endpoint ({'/'.join(ZENOH_KEYS)}); not checked",
                                    "set the endpoint the ground station listens on, or pass --zenoh ENDPOINT"))
            endpoints += ep if isinstance(ep, list) else [ep] if ep else []
    for ep in endpoints:
        checks.append(check_zenoh(str(ep), timeout_s))
    if not endpoints and not tables_of_kind(raw, "zenoh"):
        checks.append(Check(OK, "zenoh", "not used by this config"))
    hardware_free = config_kinds(raw).get(raw.get("graph", {}).get("source", "recorded") if isinstance(
        raw.get("graph"), dict) else "recorded") in HARDWARE_FREE_SOURCES
    for url in mav_urls:
        c = check_mavlink(str(url), timeout_s)
        if c.status == FAIL and hardware_free and not mavlink and "no heartbeat" in c.what:
            # a replay on a desk has no autopilot (unless --mavlink asks for one): the hints go out
            # and nobody listens
            c = Check(WARN, "mavlink", c.what + " (this profile replays a recording: no autopilot is expected)", c.fix)
        checks.append(c)
    if not mav_urls:
        if tables_of_kind(raw, "mavlink"):
            checks.append(Check(WARN, "mavlink", f"no MAVLink URL in the config ({'/'.join(MAVLINK_KEYS)}); not checked",
                                "pass --mavlink URL to check the link"))
        else:
            checks.append(Check(OK, "mavlink", "not used by this config"))
    return checks
