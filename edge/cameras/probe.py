"""What is connected and installed: OAK devices, Kinect v2 devices, library versions.

Each check is independent and bounded: a missing library is reported, not raised, and
the OAK search uses the fast getAllAvailableDevices() (about 0.5 s).
"""
from __future__ import annotations

import ctypes.util
from importlib import metadata
from typing import Any

# (distribution, what needs it, how to get it)
LIBRARIES = [
    ("depthai", "oakd source", "pip install -e '.[oakd]'"),
    ("pylibfreenect2", "kinect2 source", "sudo deploy/build-libfreenect2.sh, then "
                                         "LIBFREENECT2_INSTALL_PREFIX=/usr/local pip install -e '.[kinect]'"),
    ("onnxruntime", "segmentation", "pip install arborseg"),
    ("eclipse-zenoh", "zenoh sinks", "pip install arborseg"),
    ("pymavlink", "MAVLink sink", "pip install arborseg"),
    ("opencv-python-headless", "image I/O", "pip install arborseg"),
    ("numpy", "everything", "pip install arborseg"),
]


def library_versions() -> list[dict]:
    out = []
    for dist, used_by, how in LIBRARIES:
        try:
            v = metadata.version(dist)
        except metadata.PackageNotFoundError:
            v = None
        out.append({"name": dist, "version": v, "used_by": used_by, **({} if v else {"install": how})})
    lib = ctypes.util.find_library("freenect2")
    out.append({"name": "libfreenect2 (shared library)", "version": lib, "used_by": "kinect2 source",
                **({} if lib else {"install": "sudo deploy/build-libfreenect2.sh"})})
    return out


def oak_devices() -> dict[str, Any]:
    try:
        from .oakd_device import describe_device, find_devices
    except ImportError as exc:  # pragma: no cover - edge itself is broken
        return {"available": False, "error": str(exc), "devices": []}
    try:
        devices = [describe_device(d) for d in find_devices()]
    except ImportError:
        return {"available": False, "error": "depthai is not installed", "devices": []}
    except Exception as exc:  # noqa: BLE001 - a USB stack problem is a finding, not a crash
        return {"available": True, "error": f"{type(exc).__name__}: {exc}", "devices": []}
    return {"available": True, "devices": devices}


def kinect_devices() -> dict[str, Any]:
    from .kinect2_device import Kinect2Unavailable, import_freenect2, list_serials

    try:
        fn = import_freenect2()
    except Kinect2Unavailable:
        return {"available": False, "error": "pylibfreenect2 is not installed", "devices": []}
    try:
        return {"available": True, "devices": [{"serial": s} for s in list_serials(fn)]}
    except Exception as exc:  # noqa: BLE001
        return {"available": True, "error": f"{type(exc).__name__}: {exc}", "devices": []}


def probe() -> dict[str, Any]:
    return {"libraries": library_versions(), "oakd": oak_devices(), "kinect2": kinect_devices()}


def format_report(report: dict[str, Any]) -> str:
    lines = ["libraries:"]
    for lib in report["libraries"]:
        v = lib["version"] or "MISSING"
        hint = f"  -> {lib['install']}" if not lib["version"] else ""
        lines.append(f"  {lib['name']:<30} {v:<12} ({lib['used_by']}){hint}")
    for key, title in (("oakd", "OAK devices (depthai)"), ("kinect2", "Kinect v2 devices (libfreenect2)")):
        r = report[key]
        lines.append(f"{title}:")
        if not r["available"]:
            lines.append(f"  cannot look: {r['error']}")
        elif r.get("error"):
            lines.append(f"  search failed: {r['error']}")
        elif not r["devices"]:
            lines.append("  none found")
        for d in r["devices"]:
            lines.append("  " + "  ".join(f"{k}={v}" for k, v in d.items()))
    missing = [lib["name"] for lib in report["libraries"] if not lib["version"]]
    found = len(report["oakd"]["devices"]) + len(report["kinect2"]["devices"])
    cams = "no cameras connected" if found == 0 else f"{found} camera(s) connected"
    lines.append(f"summary: {cams}" + (f"; missing: {', '.join(missing)}" if missing else ""))
    return "\n".join(lines)
