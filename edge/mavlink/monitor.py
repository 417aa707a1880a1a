"""Receive MAVLink and turn our hints back into readable events (`arborseg mavlink monitor`).

Each received message becomes an event dict: {"type", "src": [sys, comp], "t_mono_ns",
"fields"}; OBSTACLE_DISTANCE events also carry "violations" (edge.mavlink.rules) and
"age_ms" (receive time minus time_usec, meaningful when sender and monitor share a host
clock, as time_usec is the sender's monotonic clock); completed TUNNEL leaf grids become
a "LEAF_GRID" event. Fields that hold a MAVLink enum are named in "enums" (a bitmask:
the list of its set flags). Signing counters of the parser are in summary().

``LinkStats`` is the link status the monitor keeps per sender (system, component): the
heartbeat (seen, or lost after ``lost_after_s`` without one), packet loss from MAVLink's
8-bit sequence numbers, and per-message rates over a sliding window. It is pure (no
pymavlink) and is given the receive times, so it is tested on made-up arrival patterns.
"""
from __future__ import annotations

import collections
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
                 system_id: int = 255, component_id: int = 190, window_s: float = 5.0,
                 lost_after_s: float = 3.0) -> None:
        from .link import check_url

        check_url(url)
        self.url, self.key, self.allow_unsigned = url, key, allow_unsigned
        self.system_id, self.component_id = system_id, component_id
        self.conn: Any = None
        self.grids = leafgrid.GridAssembler()
        self.counts: dict[str, int] = {}
        self.bad_data: dict[str, int] = {}
        self.link = LinkStats(window_s=window_s, lost_after_s=lost_after_s)

    def open(self) -> None:
        os.environ["MAVLINK20"] = "1"
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(self.url, source_system=self.system_id,
                                               source_component=self.component_id, dialect="ardupilotmega",
                                               retries=0, input=True)
        if self.key is not None:
            allow = (lambda mav, msg_id: True) if self.allow_unsigned else None
            self.conn.setup_signing(self.key, sign_outgoing=False, allow_unsigned_callback=allow)
        self.link.start(time.monotonic_ns())

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    def events(self, duration_s: float | None = None, poll_s: float = 0.2,
               status_every_s: float | None = None, stop=None) -> Iterator[dict]:
        """Events until duration_s has passed (forever if None) or ``stop`` (a threading.Event)
        is set; every wait is at most poll_s.

        With status_every_s, a STATUS event (LinkStats.snapshot) comes that often, also while
        nothing arrives: a silent link is what the status is for."""
        start = time.monotonic()
        end = None if duration_s is None else start + duration_s
        next_status = None if status_every_s is None else start + status_every_s
        while (end is None or time.monotonic() < end) and not (stop is not None and stop.is_set()):
            now = time.monotonic()
            limit = [poll_s] + [t - now for t in (end, next_status) if t is not None]
            msg = self.conn.recv_match(blocking=True, timeout=max(0.0, min(limit)))
            if msg is not None:
                yield from self._handle(msg)
            if next_status is not None and time.monotonic() >= next_status:
                yield self.status()
                next_status += status_every_s

    def status(self) -> dict:
        return {"type": "STATUS", "url": self.url, **self.link.snapshot(time.monotonic_ns())}

    def _handle(self, msg) -> Iterator[dict]:
        now = time.monotonic_ns()
        kind = msg.get_type()
        if kind == "BAD_DATA":
            reason = str(getattr(msg, "reason", "bad data"))
            self.bad_data[reason] = self.bad_data.get(reason, 0) + 1
            self.link.bad(now)
            return
        self.counts[kind] = self.counts.get(kind, 0) + 1
        fields = {k: _clean(v) for k, v in msg.to_dict().items() if k != "mavpackettype"}
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        self.link.add(src, kind, msg.get_seq(), now, fields)
        ev = {"type": kind, "src": list(src), "t_mono_ns": now, "mav_seq": msg.get_seq(),
              "signature_ok": bool(getattr(msg, "_signed", False)), "fields": fields}
        names = field_enums(msg, fields)
        if names:
            ev["enums"] = names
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
               "incomplete_grids": self.grids.incomplete,
               "link": {k: v for k, v in self.status().items() if k != "type"}}
        if s is not None:
            out["signing"] = {"enabled": self.key is not None, "signed_seen": s.sig_count, "good": s.goodsig_count,
                              "bad": s.badsig_count, "unsigned_accepted": s.unsigned_count,
                              "rejected": s.reject_count}
        return out


def _enums() -> dict:
    # ardupilotmega includes common and adds ArduPilot's enums; the monitor parses with it too
    from pymavlink.dialects.v20 import ardupilotmega

    return ardupilotmega.enums


def _short(enum: str, name: str) -> str:
    # MAV_SENSOR_ORIENTATION's values are MAV_SENSOR_ROTATION_*, not MAV_SENSOR_ORIENTATION_*
    return name.removeprefix(enum + "_").removeprefix("MAV_SENSOR_")


def enum_name(enum: str, value: int) -> str:
    """MAVLink's name of an enum value, without the enum's prefix (MAV_TYPE 18 -> ONBOARD_CONTROLLER)."""
    entry = _enums().get(enum, {}).get(int(value))
    if entry is None:
        return f"{enum} {value}"
    return _short(enum, entry.name)


def flag_names(enum: str, value: int) -> list[str]:
    """The set flags of a bitmask enum value (HEARTBEAT.base_mode 129 -> CUSTOM_MODE_ENABLED, SAFETY_ARMED);
    bits the enum does not define are named by their value."""
    table = _enums().get(enum, {})
    out, rest = [], int(value)
    for bit in range(64):
        v = 1 << bit
        if v > rest:
            break
        if rest & v:
            entry = table.get(v)
            out.append(_short(enum, entry.name) if entry is not None else f"0x{v:x}")
    return out


def field_enums(msg, fields: dict) -> dict[str, Any]:
    """Field -> name (or list of flag names) for each field the message definition ties to an enum."""
    enums = getattr(msg, "fieldenums_by_name", None) or {}
    displays = getattr(msg, "fielddisplays_by_name", None) or {}
    out: dict[str, Any] = {}
    for name, enum in enums.items():
        v = fields.get(name)
        if not isinstance(v, int):
            continue
        out[name] = flag_names(enum, v) if displays.get(name) == "bitmask" else enum_name(enum, v)
    return out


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
        kind = f"{enum_name('MAV_DISTANCE_SENSOR', f['sensor_type'])} in {enum_name('MAV_FRAME', f['frame'])}"
        return (f"{src} OBSTACLE_DISTANCE {used} sectors from {off:+.1f} deg by {inc:.2f} deg: {what}; "
                f"{kind}; age {ev['age_ms']:.0f} ms; {rules}")
    if t == "NAMED_VALUE_FLOAT":
        return f"{src} {f['name']} = {f['value']:.3f}"
    if t == "LEAF_GRID":
        g = leafgrid.LeafGrid(*(__import__("numpy").array(ev[k], dtype=float) for k in ("leaf", "wood", "free")))
        return (f"{src} leaf grid seq {ev['seq']} {ev['cols']}x{ev['rows']} (# wood, * leaf, . free, ? unknown)\n"
                + leafgrid.render_ascii(g))
    if t == "HEARTBEAT":
        line = (f"{src} HEARTBEAT {enum_name('MAV_TYPE', f['type'])}, {enum_name('MAV_AUTOPILOT', f['autopilot'])}, "
                f"{enum_name('MAV_STATE', f['system_status'])}")
        flags = flag_names("MAV_MODE_FLAG", f.get("base_mode", 0))
        return line + (f", mode {'|'.join(flags)}" if flags else "")
    if t == "DISTANCE_SENSOR":
        return (f"{src} DISTANCE_SENSOR {f['current_distance'] / 100:.2f} m "
                f"{enum_name('MAV_SENSOR_ORIENTATION', f['orientation'])}")
    if t == "TUNNEL":
        return ""  # shown as its LEAF_GRID once complete
    if t == "LEAF_GRID_ERROR":
        return f"{src} leaf grid: {ev['error']}"
    if t == "STATUS":
        return format_status(ev)
    names = ev.get("enums", {})
    parts = []
    for k, v in f.items():
        if k in names:
            v = "|".join(names[k]) if isinstance(names[k], list) else names[k]
        elif isinstance(v, float):
            v = f"{v:.4g}"
        elif isinstance(v, list) and len(v) > 8:
            v = f"[{len(v)} values]"
        parts.append(f"{k}={v}")
    return f"{src} {t} " + " ".join(parts) if parts else f"{src} {t}"


# -- link status ----------------------------------------------------------------------------
class _Source:
    """What one sender (system, component) has shown: its heartbeat, sequence numbers, arrivals."""

    def __init__(self, t_ns: int) -> None:
        self.first_ns = self.last_ns = t_ns
        self.heartbeat_ns: int | None = None
        self.heartbeat: dict | None = None
        self.received = 0
        self.lost = 0
        self.duplicates = 0
        self.last_seq: int | None = None
        self.arrivals: dict[str, collections.deque] = {}


class LinkStats:
    """Heartbeat state, packet loss and message rates per sender.

    Loss: MAVLink numbers the packets of each sender 0..255 and wraps, so a jump from s to
    s' lost (s' - s - 1) mod 256 packets; a repeated number is a duplicate, not 255 losses.
    After a silence longer than lost_after_s the count restarts from the next packet: an
    8-bit counter cannot tell how many packets an outage swallowed, or whether the sender
    restarted. Rates: (n - 1) / (last - first) over the arrivals of the last window_s; once
    the next arrival is more than two periods late, (n - 1) / (now - first), so a stream that
    stops fades to 0 within one window instead of keeping its last rate.
    """

    def __init__(self, window_s: float = 5.0, lost_after_s: float = 3.0) -> None:
        if not window_s > 0 or not lost_after_s > 0:
            raise ValueError(f"window and lost-after must be > 0 s, got {window_s} and {lost_after_s}")
        self.window_ns = int(window_s * 1e9)
        self.lost_after_ns = int(lost_after_s * 1e9)
        self.sources: dict[tuple[int, int], _Source] = {}
        self.start_ns: int | None = None
        self.last_ns: int | None = None
        self.bad_data = 0

    def start(self, t_ns: int) -> None:
        """The moment listening began (a link that never says anything is 'waiting' from then)."""
        if self.start_ns is None:
            self.start_ns = t_ns

    def bad(self, t_ns: int) -> None:
        self.start(t_ns)
        self.bad_data += 1

    def add(self, src: tuple[int, int], kind: str, seq: int, t_ns: int, fields: dict | None = None) -> None:
        self.start(t_ns)
        s = self.sources.get(src)
        if s is None:
            s = self.sources[src] = _Source(t_ns)
        elif s.last_seq is not None and t_ns - s.last_ns <= self.lost_after_ns:
            gap = (seq - s.last_seq - 1) % 256
            if gap == 255:
                s.duplicates += 1
            else:
                s.lost += gap
        s.last_seq = seq
        s.last_ns = t_ns
        s.received += 1
        self.last_ns = t_ns
        q = s.arrivals.setdefault(kind, collections.deque())
        q.append(t_ns)
        self._prune(q, t_ns)
        if kind == "HEARTBEAT":
            s.heartbeat_ns = t_ns
            f = fields or {}
            s.heartbeat = {k: enum_name(e, f[k]) for k, e in
                           (("type", "MAV_TYPE"), ("autopilot", "MAV_AUTOPILOT"), ("system_status", "MAV_STATE"))
                           if isinstance(f.get(k), int)}

    def _prune(self, q: collections.deque, now_ns: int) -> None:
        while q and now_ns - q[0] > self.window_ns:
            q.popleft()

    def rate_hz(self, src: tuple[int, int], kind: str, now_ns: int) -> float:
        q = self.sources[src].arrivals.get(kind)
        if not q:
            return 0.0
        self._prune(q, now_ns)
        if len(q) < 2 or q[-1] <= q[0]:
            return 0.0
        period = (q[-1] - q[0]) / (len(q) - 1)
        # while the next arrival is not overdue, the arrivals' own span; after that the span
        # grows to now, so a stream that stopped fades out instead of keeping its rate
        span = q[-1] - q[0] if now_ns - q[-1] <= 2 * period else now_ns - q[0]
        return (len(q) - 1) / (span / 1e9)

    def snapshot(self, now_ns: int) -> dict:
        """The status as plain data (what --json prints); states: waiting, up, lost."""
        sources = []
        any_up = False
        for src, s in sorted(self.sources.items()):
            if s.heartbeat_ns is None:
                hb = {"state": "none"}
            else:
                age = (now_ns - s.heartbeat_ns) / 1e9
                state = "ok" if now_ns - s.heartbeat_ns <= self.lost_after_ns else "lost"
                any_up |= state == "ok"
                hb = {"state": state, "age_s": round(age, 3), **(s.heartbeat or {})}
            total = s.received + s.lost
            rates = {k: round(self.rate_hz(src, k, now_ns), 2) for k in sorted(s.arrivals)}
            sources.append({"src": list(src), "heartbeat": hb, "received": s.received, "lost": s.lost,
                            "duplicates": s.duplicates, "loss_pct": round(100.0 * s.lost / total, 2) if total else 0.0,
                            "last_s": round((now_ns - s.last_ns) / 1e9, 3),
                            "rates_hz": {k: v for k, v in rates.items() if v > 0}})
        silent_s = None
        if self.start_ns is not None:
            silent_s = round((now_ns - (self.last_ns or self.start_ns)) / 1e9, 3)
        if any_up:
            state = "up"
        elif not self.sources:
            state = "waiting"
        elif any(x["heartbeat"]["state"] == "lost" for x in sources):
            state = "lost"
        else:
            state = "no heartbeat"
        return {"state": state, "lost_after_s": self.lost_after_ns / 1e9,
                "elapsed_s": round((now_ns - self.start_ns) / 1e9, 3) if self.start_ns is not None else 0.0,
                "silent_s": silent_s, "received": sum(s.received for s in self.sources.values()),
                "bad_data": self.bad_data, "sources": sources}


def format_status(st: dict) -> str:
    """The link status block: one line for the link, then per sender its heartbeat, loss and rates."""
    head = {"up": "up", "waiting": f"waiting: nothing received for {st['elapsed_s']:.0f} s",
            "lost": "LOST: no heartbeat for more than {:g} s".format(st["lost_after_s"]),
            "no heartbeat": "messages but no heartbeat"}[st["state"]]
    lines = [f"link {st.get('url', '')}: {head}; {st['received']} messages in {st['elapsed_s']:.1f} s, "
             f"{st['bad_data']} bad"]
    for s in st["sources"]:
        hb = s["heartbeat"]
        if hb["state"] == "none":
            who, beat = "?", "no heartbeat yet"
        else:
            who = " ".join(hb.get(k, "?") for k in ("type", "autopilot", "system_status"))
            beat = (f"heartbeat {hb['age_s']:.1f} s ago" if hb["state"] == "ok"
                    else f"HEARTBEAT LOST ({hb['age_s']:.1f} s ago)")
        rates = ", ".join(f"{k} {v:.1f} Hz" for k, v in sorted(s["rates_hz"].items(), key=lambda kv: -kv[1]))
        lines.append(f"  {s['src'][0]}:{s['src'][1]} {who}: {beat}; loss {s['loss_pct']:.1f}% "
                     f"({s['lost']} of {s['received'] + s['lost']}); {rates or 'no messages in the window'}")
    return "\n".join(lines)
