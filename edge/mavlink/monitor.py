"""Receive MAVLink and turn our hints back into readable events (`arborseg mavlink monitor`).

Each received message becomes an event dict: {"type", "src": [sys, comp], "t_mono_ns",
"fields"}; OBSTACLE_DISTANCE events also carry "violations" (edge.mavlink.rules) and
"age_ms" (receive time minus time_usec, meaningful when sender and monitor share a host
clock, as time_usec is the sender's monotonic clock); completed TUNNEL leaf grids become
a "LEAF_GRID" event. Signing counters of the parser are in summary().
"""
from __future__ import annotations

import math
import os
import time
from typing import Any, Iterator

from . import leafgrid
from .rules import check_obstacle_distance


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (bytes, bytearray)):
        return list(v)
    if isinstance(v, list):
        return [_clean(x) for x in v]
    return v


class Monitor:
    def __init__(self, url: str, key: bytes | None = None, allow_unsigned: bool = False,
                 system_id: int = 255, component_id: int = 190) -> None:
        from .link import check_url

        check_url(url)
        self.url, self.key, self.allow_unsigned = url, key, allow_unsigned
        self.system_id, self.component_id = system_id, component_id
        self.conn: Any = None
        self.grids = leafgrid.GridAssembler()
        self.counts: dict[str, int] = {}
        self.bad_data: dict[str, int] = {}

    def open(self) -> None:
        os.environ["MAVLINK20"] = "1"
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(self.url, source_system=self.system_id,
                                               source_component=self.component_id, dialect="ardupilotmega",
                                               retries=0, input=True)
        if self.key is not None:
            allow = (lambda mav, msg_id: True) if self.allow_unsigned else None
            self.conn.setup_signing(self.key, sign_outgoing=False, allow_unsigned_callback=allow)

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    def events(self, duration_s: float | None = None, poll_s: float = 0.2) -> Iterator[dict]:
        """Events until duration_s has passed (forever if None); every wait is at most poll_s."""
        end = None if duration_s is None else time.monotonic() + duration_s
        while end is None or time.monotonic() < end:
            timeout = poll_s if end is None else max(0.0, min(poll_s, end - time.monotonic()))
            msg = self.conn.recv_match(blocking=True, timeout=timeout)
            if msg is None:
                continue
            yield from self._handle(msg)

    def _handle(self, msg) -> Iterator[dict]:
        now = time.monotonic_ns()
        kind = msg.get_type()
        if kind == "BAD_DATA":
            reason = str(getattr(msg, "reason", "bad data"))
            self.bad_data[reason] = self.bad_data.get(reason, 0) + 1
            return
        self.counts[kind] = self.counts.get(kind, 0) + 1
        fields = {k: _clean(v) for k, v in msg.to_dict().items() if k != "mavpackettype"}
        ev = {"type": kind, "src": [msg.get_srcSystem(), msg.get_srcComponent()], "t_mono_ns": now,
              "signature_ok": bool(getattr(msg, "_signed", False)), "fields": fields}
        if kind == "OBSTACLE_DISTANCE":
            ev["violations"] = check_obstacle_distance(fields)
            ev["age_ms"] = (now / 1000 - fields["time_usec"]) / 1000
        yield ev
        if kind == "TUNNEL" and fields.get("payload_type") == leafgrid.PAYLOAD_TYPE:
            payload = bytes(fields["payload"][: fields["payload_length"]])
            try:
                grid = self.grids.add(payload)
            except leafgrid.GridDecodeError as exc:
                yield {"type": "LEAF_GRID_ERROR", "src": ev["src"], "t_mono_ns": now, "error": str(exc)}
                return
            if grid is not None:
                yield {"type": "LEAF_GRID", "src": ev["src"], "t_mono_ns": now, "seq": grid.seq,
                       "cols": grid.shape[1], "rows": grid.shape[0],
                       "leaf": _clean(grid.leaf.tolist()), "wood": _clean(grid.wood.tolist()),
                       "free": _clean(grid.free.tolist())}

    def summary(self) -> dict:
        s = self.conn.mav.signing if self.conn is not None else None
        out = {"type": "SUMMARY", "counts": dict(self.counts), "bad_data": dict(self.bad_data),
               "incomplete_grids": self.grids.incomplete}
        if s is not None:
            out["signing"] = {"enabled": self.key is not None, "signed_seen": s.sig_count, "good": s.goodsig_count,
                              "bad": s.badsig_count, "unsigned_accepted": s.unsigned_count,
                              "rejected": s.reject_count}
        return out


def enum_name(enum: str, value: int) -> str:
    """MAVLink's name of an enum value, without the enum's prefix (MAV_TYPE 18 -> ONBOARD_CONTROLLER)."""
    from pymavlink.dialects.v20 import common

    entry = common.enums.get(enum, {}).get(int(value))
    if entry is None:
        return f"{enum} {value}"
    return entry.name.removeprefix(enum + "_").removeprefix("MAV_SENSOR_")


def describe(ev: dict) -> str:
    """One human-readable line (or block) for an event."""
    t, src = ev["type"], "%d:%d" % tuple(ev.get("src", (0, 0)))
    f = ev.get("fields", {})
    if t == "OBSTACLE_DISTANCE":
        inc, off = (f["increment_f"] or f["increment"]), f["angle_offset"]
        d = f["distances"]
        readings = [(v, off + j * inc) for j, v in enumerate(d) if f["min_distance"] <= v <= f["max_distance"]]
        near = min(readings) if readings else None
        used = sum(1 for v in d if v != 65535)
        what = f"nearest {near[0] / 100:.2f} m at {near[1]:+.1f} deg" if near else "no obstacle"
        rules = "rules ok" if not ev["violations"] else "RULES BROKEN: " + "; ".join(ev["violations"])
        return (f"{src} OBSTACLE_DISTANCE {used} sectors from {off:+.1f} deg by {inc:.2f} deg: {what}; "
                f"age {ev['age_ms']:.0f} ms; {rules}")
    if t == "NAMED_VALUE_FLOAT":
        return f"{src} {f['name']} = {f['value']:.3f}"
    if t == "LEAF_GRID":
        g = leafgrid.LeafGrid(*(__import__("numpy").array(ev[k], dtype=float) for k in ("leaf", "wood", "free")))
        return (f"{src} leaf grid seq {ev['seq']} {ev['cols']}x{ev['rows']} (# wood, * leaf, . free, ? unknown)\n"
                + leafgrid.render_ascii(g))
    if t == "HEARTBEAT":
        return (f"{src} HEARTBEAT {enum_name('MAV_TYPE', f['type'])}, {enum_name('MAV_AUTOPILOT', f['autopilot'])}, "
                f"{enum_name('MAV_STATE', f['system_status'])}")
    if t == "DISTANCE_SENSOR":
        return (f"{src} DISTANCE_SENSOR {f['current_distance'] / 100:.2f} m "
                f"{enum_name('MAV_SENSOR_ORIENTATION', f['orientation'])}")
    if t == "TUNNEL":
        return ""  # shown as its LEAF_GRID once complete
    if t == "LEAF_GRID_ERROR":
        return f"{src} leaf grid: {ev['error']}"
    return f"{src} {t}"
