"""ArduPilot's acceptance rules for OBSTACLE_DISTANCE, as a checker.

No autopilot can run here, so its behaviour (AP_Proximity_MAV, facts in
shared/notes/ecosystem.md section 4) becomes a contract that every message we send is
held to: the sink refuses to send a message that breaks it, and the tests check every
message a listener received.

Rules (ArduPilot unless noted):
1. the increment is non-zero: increment_f > 0, or increment_f == 0 and increment > 0;
   increment_f, when set, wins;
2. ArduPilot reads min(360 / increment, 72) elements; an element past that is never
   read, so it must hold UINT16_MAX (a value there would be silently lost);
3. 0 < min_distance < max_distance (centimetres); ArduPilot ignores a value that is 0,
   UINT16_MAX, < min_distance or > max_distance. We additionally require that every
   element is either a real reading in [min_distance, max_distance], max_distance + 1
   ("no obstacle", common.xml) or UINT16_MAX ("unknown") — anything else would be
   dropped and hide an obstacle;
4. angle_offset is finite and within [-360, 360] degrees;
5. frame is MAV_FRAME_BODY_FRD (ArduPilot ignores it for this message, PX4 and
   OBSTACLE_DISTANCE_3D need it);
6. time_usec > 0, and over a stream it never goes backwards (check_stream);
7. at least one element lies in the field of view (not all UINT16_MAX) — a message
   that says nothing is noise on the link.
"""
from __future__ import annotations

import math
from typing import Any, Iterable, Mapping

UINT16_MAX = 65535
N_DISTANCES = 72
MAV_FRAME_BODY_FRD = 12
#: ArduPilot's PROXIMITY_MAV_TIMEOUT_MS: a reading older than this is dropped
STALE_AFTER_MS = 500


def effective_increment(msg: Mapping[str, Any]) -> float:
    inc_f = float(msg.get("increment_f", 0.0) or 0.0)
    return inc_f if inc_f > 0 else float(msg.get("increment", 0))


def sectors_read(msg: Mapping[str, Any]) -> int:
    """How many elements ArduPilot reads."""
    inc = effective_increment(msg)
    if inc <= 0:
        return 0
    return min(int(360.0 / inc), N_DISTANCES)


def check_obstacle_distance(msg: Mapping[str, Any]) -> list[str]:
    """Violations of the rules above; an empty list means ArduPilot accepts every reading."""
    bad: list[str] = []
    d = list(msg.get("distances", []))
    if len(d) != N_DISTANCES:
        bad.append(f"distances: expected {N_DISTANCES} values, got {len(d)}")
    if any(not isinstance(v, int) or not 0 <= v <= UINT16_MAX for v in d):
        bad.append("distances: every value must be a uint16")
        return bad
    inc_f = float(msg.get("increment_f", 0.0) or 0.0)
    if inc_f < 0 or not math.isfinite(inc_f):
        bad.append(f"increment_f: must be >= 0 and finite, got {inc_f}")
    inc = effective_increment(msg)
    if inc <= 0:
        bad.append("increment: increment_f and increment are both 0 (ArduPilot drops the message)")
    n_read = sectors_read(msg)
    lost = [j for j in range(n_read, len(d)) if d[j] != UINT16_MAX]
    if lost:
        bad.append(f"distances[{lost[0]}]: ArduPilot reads only {n_read} elements at increment {inc:.3f}; "
                   f"{len(lost)} reading(s) past that would be lost")
    lo, hi = int(msg.get("min_distance", 0)), int(msg.get("max_distance", 0))
    if not 0 < lo < hi:
        bad.append(f"min_distance/max_distance: expected 0 < min < max, got {lo}, {hi}")
    else:
        odd = [(j, v) for j, v in enumerate(d) if not (lo <= v <= hi or v == hi + 1 or v == UINT16_MAX)]
        if odd:
            j, v = odd[0]
            bad.append(f"distances[{j}]: {v} cm is neither a reading in [{lo}, {hi}], {hi + 1} (no obstacle) "
                       f"nor {UINT16_MAX} (unknown); ArduPilot would drop it")
    off = float(msg.get("angle_offset", 0.0))
    if not math.isfinite(off) or abs(off) > 360:
        bad.append(f"angle_offset: expected a finite angle in [-360, 360] degrees, got {off}")
    if int(msg.get("frame", -1)) != MAV_FRAME_BODY_FRD:
        bad.append(f"frame: expected MAV_FRAME_BODY_FRD ({MAV_FRAME_BODY_FRD}), got {msg.get('frame')}")
    if int(msg.get("time_usec", 0)) <= 0:
        bad.append("time_usec: must be > 0")
    if d and all(v == UINT16_MAX for v in d[:n_read] or [UINT16_MAX]):
        bad.append("distances: no element in the field of view (all UINT16_MAX)")
    return bad


def check_stream(msgs: Iterable[Mapping[str, Any]]) -> list[str]:
    """Per-message rules, plus: time_usec never goes backwards."""
    bad: list[str] = []
    last = None
    for i, m in enumerate(msgs):
        bad += [f"message {i}: {b}" for b in check_obstacle_distance(m)]
        t = int(m.get("time_usec", 0))
        if last is not None and t < last:
            bad.append(f"message {i}: time_usec went backwards ({t} < {last})")
        last = t
    return bad


def assert_accepted(msg: Mapping[str, Any]) -> None:
    bad = check_obstacle_distance(msg)
    if bad:
        raise AssertionError("OBSTACLE_DISTANCE breaks ArduPilot's rules: " + "; ".join(bad))
