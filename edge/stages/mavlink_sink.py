"""Sink 'mavlink': leaf-aware obstacle hints for the flight controller (docs/mavlink.md).

Thin adapter: consume() only stores the newest frame (it never waits on the link), and
two threads of its own do the talking:
- the heartbeat thread sends HEARTBEAT at 1 Hz whether or not frames flow;
- the sender thread, at fixed rates (RateSchedule), takes the newest frame it has not used yet as
  soon as one arrives near its kind's slot, skips it if it is older than max_age_ms, computes the hint (edge.mavlink.obstacle,
  edge.mavlink.leafgrid) and sends OBSTACLE_DISTANCE (+ optional DISTANCE_SENSOR),
  NAMED_VALUE_FLOAT leaf_frac / wood_frac and the TUNNEL leaf grid.
A lost link is counted (ctx.count: send_errors, connect_errors, reconnects) and
re-opened in the background (edge.mavlink.link).
"""
from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..frame import Frame
from ..mavlink import messages
from ..mavlink.leafgrid import PAYLOAD_TYPE, encode, frame_fractions, leaf_grid
from ..mavlink.messages import MAV_DISTANCE_SENSOR_LASER
from ..mavlink.obstacle import (LEAF_IDS, UINT16_MAX, WOOD_IDS, band_rows, encode_distances, obstacle_message,
                                sector_distances, sector_geometry)
from ..mavlink.rules import check_obstacle_distance
from ..stage import NEWEST, StageContext

HEARTBEAT_PERIOD_S = 1.0
#: the sender looks at the link (and for a frame) at least this often
SENDER_POLL_S = 0.1
KINDS = ("OBSTACLE_DISTANCE", "NAMED_VALUE_FLOAT", "TUNNEL")


@dataclass
class MavlinkConfig:
    #: pymavlink connection string: udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT, or a serial device
    url: str = "udpout:127.0.0.1:14550"
    #: serial baud rate (serial devices only)
    baud: int = 921600
    #: our system id: the autopilot's
    system_id: int = 1
    #: our component id (196 = MAV_COMP_ID_OBSTACLE_AVOIDANCE)
    component_id: int = 196
    #: OBSTACLE_DISTANCE per second (ArduPilot drops readings older than 500 ms)
    obstacle_rate_hz: float = 15.0
    #: never send a hint from a frame older than this (capture to send)
    max_age_ms: float = 500.0
    #: sectors across the horizontal field of view (1..72)
    sectors: int = 24
    #: camera yaw on the airframe, degrees clockwise from forward
    mounting_yaw_deg: float = 0.0
    #: vertical band of rows used for obstacles, fractions of the image height (0 = top)
    band: list[float] = field(default_factory=lambda: [0.25, 0.75])
    #: the robust minimum: this percentile of the obstacle pixels' distances in a sector
    percentile: float = 5.0
    #: fewer obstacle pixels than this in a sector count as no obstacle
    min_pixels: int = 4
    #: obstacle classes: "wood" (trunk, branch, twig) or "wood+leaf"
    obstacles: str = "wood"
    #: class table of the labels: tree6 (edge.classes.SIX) or tree4 (FOUR)
    classes: str = "tree6"
    #: "depth" (camera z, never farther than the true range) or "range" (horizontal distance)
    metric: str = "depth"
    min_distance_m: float = 0.3
    max_distance_m: float = 10.0
    #: what a sector that was looked at but holds no obstacle sends: max_plus_one (common.xml's
    #: "no obstacle") or uint16_max (which the message defines as "unknown": PX4 then treats the
    #: sector as no data, and a view with nothing in range becomes a message that says nothing)
    clear_value: str = "max_plus_one"
    #: when a frame has no predicted labels, use its ground truth
    use_gt_labels: bool = True
    #: also send DISTANCE_SENSOR for the forward sector
    distance_sensor: bool = False
    #: NAMED_VALUE_FLOAT leaf_frac / wood_frac per second (1..5)
    fractions_rate_hz: float = 2.0
    #: leaf grid (TUNNEL) per second, and its size
    grid_rate_hz: float = 2.0
    grid_cols: int = 16
    grid_rows: int = 12
    #: TUNNEL target (0 = broadcast, so a GCS gets it through the autopilot's routing)
    tunnel_target_system: int = 0
    tunnel_target_component: int = 0
    #: MAVLink 2 signing key file (32 bytes, 64 hex characters or a passphrase); "" = unsigned
    key_file: str = ""
    #: longest wait between reconnect attempts
    reconnect_max_s: float = 5.0

    def validate(self) -> None:
        from ..mavlink.link import check_url

        check_url(self.url)
        for key in ("system_id", "component_id"):
            if not 1 <= getattr(self, key) <= 255:
                raise ValueError(f"{key}: expected 1..255, got {getattr(self, key)}")
        if not 0 < self.obstacle_rate_hz <= 50:
            raise ValueError(f"obstacle_rate_hz: expected (0, 50], got {self.obstacle_rate_hz}")
        if not 0 < self.max_age_ms <= 500:
            raise ValueError(f"max_age_ms: expected (0, 500] (ArduPilot's timeout), got {self.max_age_ms}")
        if not 1 <= self.sectors <= 72:
            raise ValueError(f"sectors: expected 1..72, got {self.sectors}")
        if not -180 <= self.mounting_yaw_deg <= 180:
            raise ValueError(f"mounting_yaw_deg: expected -180..180, got {self.mounting_yaw_deg}")
        if len(self.band) != 2 or not 0 <= self.band[0] < self.band[1] <= 1:
            raise ValueError(f"band: expected [top, bottom] with 0 <= top < bottom <= 1, got {self.band}")
        if not 0 <= self.percentile <= 100:
            raise ValueError(f"percentile: expected 0..100, got {self.percentile}")
        if self.min_pixels < 1:
            raise ValueError(f"min_pixels: expected >= 1, got {self.min_pixels}")
        choices = {"obstacles": ("wood", "wood+leaf"), "classes": ("tree6", "tree4"),
                   "metric": ("depth", "range"), "clear_value": ("max_plus_one", "uint16_max")}
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise ValueError(f"{key}: expected one of {', '.join(allowed)}, got {getattr(self, key)!r}")
        if not 0 < self.min_distance_m < self.max_distance_m <= 650:
            raise ValueError(f"min_distance_m: expected 0 < min_distance_m < max_distance_m <= 650, "
                             f"got {self.min_distance_m}, {self.max_distance_m}")
        if not 1 <= self.fractions_rate_hz <= 5:
            raise ValueError(f"fractions_rate_hz: expected 1..5, got {self.fractions_rate_hz}")
        if not 0 < self.grid_rate_hz <= 15:
            raise ValueError(f"grid_rate_hz: expected (0, 15], got {self.grid_rate_hz}")
        if not (1 <= self.grid_cols <= 255 and 1 <= self.grid_rows <= 255):
            raise ValueError(f"grid_cols: grid must be 1..255 cells per side, got {self.grid_cols}x{self.grid_rows}")
        if self.key_file and not Path(self.key_file).is_file():
            raise ValueError(f"key_file: {self.key_file}: signing key file not found")
        if self.reconnect_max_s <= 0:
            raise ValueError(f"reconnect_max_s: expected > 0, got {self.reconnect_max_s}")


class HintMessages:
    """The MAVLink messages of each hint about one frame, under one sink's settings: the pure maths
    of edge.mavlink.obstacle and edge.mavlink.leafgrid, with the sector geometry kept per camera."""

    def __init__(self, config: MavlinkConfig) -> None:
        self.cfg = config
        self._geom_key = None
        self._geom = None

    def labels(self, frame: Frame):
        """The labels the hints read: the prediction, else (when allowed) the ground truth, else None."""
        if frame.labels is not None:
            return frame.labels
        return frame.gt_labels if self.cfg.use_gt_labels else None

    def class_ids(self):
        """(wood, leaf, obstacle) class ids of the label table."""
        wood, leaf = WOOD_IDS[self.cfg.classes], LEAF_IDS[self.cfg.classes]
        return wood, leaf, (wood + leaf if self.cfg.obstacles == "wood+leaf" else wood)

    def geometry(self, frame: Frame):
        key = (frame.intrinsics, self.cfg.sectors, self.cfg.mounting_yaw_deg)
        if key != self._geom_key:
            self._geom_key, self._geom = key, sector_geometry(frame.intrinsics, self.cfg.sectors,
                                                              self.cfg.mounting_yaw_deg)
        return self._geom

    def obstacle(self, frame: Frame, labels):
        """The OBSTACLE_DISTANCE fields (edge.mavlink.obstacle.ObstacleDistance), None when no sector
        was looked at."""
        c = self.cfg
        geom = self.geometry(frame)
        _, _, obstacle_ids = self.class_ids()
        dist, seen = sector_distances(frame.best_depth, labels, frame.intrinsics, geom, obstacle_ids,
                                      band=tuple(c.band), percentile=c.percentile, min_pixels=c.min_pixels,
                                      metric=c.metric)
        lo, hi = int(round(c.min_distance_m * 100)), int(round(c.max_distance_m * 100))
        cm = encode_distances(dist, seen, lo, hi, clear_value=c.clear_value)
        if not np.any(seen):
            return None
        return obstacle_message(frame.t_capture_ns // 1000, geom, cm, lo, hi, sensor_type=MAV_DISTANCE_SENSOR_LASER)

    def distance_sensor(self, frame: Frame, msg) -> messages.Builder | None:
        """DISTANCE_SENSOR for the forward sector of ``msg``, None when no sector faces forward or
        it was not looked at."""
        j = self.geometry(frame).forward_sector()
        if j is None or msg.distances[j] == UINT16_MAX:
            return None
        intr = frame.intrinsics
        r0, r1 = band_rows(intr.height, tuple(self.cfg.band))
        vfov = math.atan((r1 - 0.5 - intr.cy) / intr.fy) - math.atan((r0 - 0.5 - intr.cy) / intr.fy)
        hfov = math.radians(msg.increment_f)
        t_ms = frame.t_capture_ns // 1_000_000
        return messages.distance_sensor(t_ms, msg.min_distance, msg.max_distance, msg.distances[j], hfov, vfov)

    def fractions(self, frame: Frame, labels) -> list[messages.Builder] | None:
        """NAMED_VALUE_FLOAT leaf_frac and wood_frac, None when the frame has no labelled pixel."""
        wood, leaf, _ = self.class_ids()
        leaf_frac, wood_frac = frame_fractions(labels, wood, leaf)
        if math.isnan(leaf_frac):
            return None
        t_ms = frame.t_capture_ns // 1_000_000
        return [messages.named_value_float(t_ms, b"leaf_frac", leaf_frac),
                messages.named_value_float(t_ms, b"wood_frac", wood_frac)]

    def grid(self, frame: Frame, labels) -> list[messages.Builder]:
        """The TUNNEL messages that carry the leaf grid."""
        c = self.cfg
        wood, leaf, _ = self.class_ids()
        grid = leaf_grid(labels, c.grid_cols, c.grid_rows, wood, leaf, seq=frame.seq)
        return [messages.tunnel(c.tunnel_target_system, c.tunnel_target_component, PAYLOAD_TYPE, payload)
                for payload in encode(grid)]


class RateSchedule:
    """When each hint kind is next due at its fixed rate, and which frame it used last.

    The slots lie on a fixed grid, so the long-run rate is exact. In the half period before its
    slot a kind goes out as soon as a frame arrives (one that arrived inside that window); at the
    slot itself it takes the newest frame it has not used. With frames at twice the hint rate
    (30 fps, 15 Hz) every other frame then goes out the moment it arrives, instead of waiting up
    to a frame period for the slot.
    """

    def __init__(self, periods: dict[str, float], now: float) -> None:
        self.period = dict(periods)
        self.due = dict.fromkeys(periods, now)
        self.used: dict[str, tuple[int, int] | None] = dict.fromkeys(periods)

    def opens(self, kind: str) -> float:
        """Where the window before ``kind``'s next slot starts."""
        return self.due[kind] - 0.5 * self.period[kind]

    def next_send(self, kind: str, arrived: float) -> float:
        """The earliest time ``kind`` may go out with a frame that arrived at ``arrived``."""
        return max(self.opens(kind), arrived) if arrived >= self.opens(kind) else self.due[kind]

    def claim(self, kind: str, key: tuple[int, int], now: float) -> None:
        """``kind`` goes out now from the frame ``key``: its next slot keeps the fixed rate, but after
        a pause it starts afresh instead of bursting."""
        period, due = self.period[kind], self.due[kind]
        self.due[kind] = due + period if now - due < period else now + period
        self.used[kind] = key


class MavlinkSink:
    ROLE = "sink"
    Config = MavlinkConfig
    WRITES = ()

    @staticmethod
    def reads(config: MavlinkConfig):
        return ("depth", ("labels", "gt_labels") if config.use_gt_labels else "labels")
    #: a hint from the newest frame only: an older one would be stale by the time it is sent
    input = NEWEST

    def __init__(self, config: MavlinkConfig) -> None:
        self.cfg = config
        self.hints = HintMessages(config)
        self._latest: Frame | None = None
        self._latest_arrived = 0.0  # monotonic seconds
        self._latest_lock = threading.Lock()
        self._stop = threading.Event()
        # set by consume(): the sender sends a due hint as soon as a new frame is there, instead of
        # waiting for its next tick (up to one period of extra hint age)
        self._new_frame = threading.Event()
        self._threads: list[threading.Thread] = []
        self.link = None
        # what went out: per message kind, hint age at send (ms) and send times (monotonic ns)
        self.ages_ms = {k: collections.deque(maxlen=4096) for k in KINDS}
        self.sent_ns = {k: collections.deque(maxlen=4096) for k in KINDS + ("HEARTBEAT",)}

    # -- lifecycle -------------------------------------------------------------------
    def open(self, ctx: StageContext) -> None:
        from ..mavlink.link import Endpoint

        self.ctx = ctx
        c = self.cfg
        self.link = Endpoint(c.url, baud=c.baud, system_id=c.system_id, component_id=c.component_id,
                             key=self._signing_key(), count=ctx.count, log=ctx.log, retry_max_s=c.reconnect_max_s)
        if not self.link.connect():
            ctx.log.warning("mavlink: %s not reachable yet; retrying in the background", c.url)
        self._stop.clear()
        self._threads = [threading.Thread(target=self._heartbeat_loop, name=f"{ctx.name}:heartbeat", daemon=True),
                         threading.Thread(target=self._sender_loop, name=f"{ctx.name}:sender", daemon=True)]
        for t in self._threads:
            t.start()

    def _signing_key(self) -> bytes | None:
        from ..mavlink.signing import load_key, readable_by_others

        key_file = self.cfg.key_file
        if not key_file:
            return None
        key = load_key(key_file)
        if readable_by_others(key_file):
            self.ctx.log.warning("mavlink: signing key file %s is readable by group/others; chmod 600 it", key_file)
        self.ctx.log.info("mavlink: signing outgoing messages with the key from %s", key_file)
        return key

    def consume(self, frame: Frame) -> None:
        with self._latest_lock:
            self._latest, self._latest_arrived = frame, time.monotonic()
        self._new_frame.set()

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self._stop.set()
        self._new_frame.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        if self.link is not None:
            self.link.close()

    # -- threads ---------------------------------------------------------------------
    def _heartbeat_loop(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            ok = self.link.send("HEARTBEAT", messages.heartbeat())
            if ok:
                self.ctx.count("heartbeat_sent", 1)
                self.sent_ns["HEARTBEAT"].append(time.monotonic_ns())
            next_t += HEARTBEAT_PERIOD_S
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def _sender_loop(self) -> None:
        c = self.cfg
        schedule = RateSchedule({"OBSTACLE_DISTANCE": 1.0 / c.obstacle_rate_hz,
                                 "NAMED_VALUE_FLOAT": 1.0 / c.fractions_rate_hz, "TUNNEL": 1.0 / c.grid_rate_hz},
                                time.monotonic())
        while not self._stop.is_set():
            pending: list[float] = []
            try:
                self._new_frame.clear()  # before reading: a frame that arrives after wakes the wait below
                self.link.poll()
                self._send_due(schedule, pending)
            except Exception as exc:  # noqa: BLE001 - a bad frame must not kill the hints for good
                self.ctx.count("hint_errors", 1)
                self.ctx.log.error("mavlink: hint failed: %s: %s", type(exc).__name__, exc)
            # wake for a new frame, for the next kind that has one waiting, or to poll the link
            wait = min(pending) - time.monotonic() if pending else SENDER_POLL_S
            self._new_frame.wait(min(max(0.0, wait), SENDER_POLL_S))

    def _send_due(self, schedule: RateSchedule, pending: list[float]) -> None:
        """Send each hint kind that may go out (RateSchedule.next_send) and has a frame it has not
        used yet (unless that frame is older than max_age_ms); the times of the kinds still to go out
        go into ``pending``."""
        with self._latest_lock:
            frame, arrived = self._latest, self._latest_arrived
        if frame is None:
            return
        key = (frame.seq, frame.t_capture_ns)
        send = {"OBSTACLE_DISTANCE": self._send_obstacles, "NAMED_VALUE_FLOAT": self._send_fractions,
                "TUNNEL": self._send_grid}
        now = time.monotonic()
        for kind in KINDS:
            if schedule.used[kind] == key:
                continue
            send_at = schedule.next_send(kind, arrived)
            if now < send_at:
                pending.append(send_at)
                continue
            schedule.claim(kind, key, now)
            if (time.monotonic_ns() - frame.t_capture_ns) / 1e6 > self.cfg.max_age_ms:
                self.ctx.count("stale_skipped", 1)
                continue
            send[kind](frame)

    # -- hints -----------------------------------------------------------------------
    def _labels(self, frame: Frame):
        labels = self.hints.labels(frame)
        if labels is None:
            self.ctx.count("no_labels", 1)
        return labels

    def _sent(self, kind: str, frame: Frame) -> None:
        t = time.monotonic_ns()
        self.ages_ms[kind].append((t - frame.t_capture_ns) / 1e6)
        self.sent_ns[kind].append(t)

    def obstacle_message(self, frame: Frame):
        """The OBSTACLE_DISTANCE fields for ``frame`` (None without labels or when nothing was seen)."""
        labels = self._labels(frame)
        if labels is None:
            return None
        msg = self.hints.obstacle(frame, labels)
        if msg is None:
            self.ctx.count("nothing_seen", 1)
        return msg

    def _send_obstacles(self, frame: Frame) -> None:
        msg = self.obstacle_message(frame)
        if msg is None:
            return
        bad = check_obstacle_distance(msg.to_dict())
        if bad:  # never put a message on the wire that the autopilot would drop
            self.ctx.count("rule_violations", 1)
            self.ctx.log.error("mavlink: OBSTACLE_DISTANCE not sent, it breaks ArduPilot's rules: %s", "; ".join(bad))
            return
        if self.link.send("OBSTACLE_DISTANCE", messages.obstacle_distance(msg)):
            self.ctx.count("obstacle_distance_sent", 1)
            self._sent("OBSTACLE_DISTANCE", frame)
        if self.cfg.distance_sensor:
            forward = self.hints.distance_sensor(frame, msg)
            if forward is not None and self.link.send("DISTANCE_SENSOR", forward):
                self.ctx.count("distance_sensor_sent", 1)

    def _send_fractions(self, frame: Frame) -> None:
        labels = self._labels(frame)
        if labels is None:
            return
        both = self.hints.fractions(frame, labels)
        if both is None:
            return
        ok = self.link.send("NAMED_VALUE_FLOAT", both[0])
        ok = self.link.send("NAMED_VALUE_FLOAT", both[1]) and ok
        if ok:
            self.ctx.count("named_value_float_sent", 2)
            self._sent("NAMED_VALUE_FLOAT", frame)

    def _send_grid(self, frame: Frame) -> None:
        labels = self._labels(frame)
        if labels is None:
            return
        sent = sum(1 for tunnel in self.hints.grid(frame, labels) if self.link.send("TUNNEL", tunnel))
        if sent:
            self.ctx.count("tunnel_sent", sent)
            self._sent("TUNNEL", frame)
