"""`arborseg get`: ask live edges over zenoh for their `info` (or latest `stats`), or list them.

`arborseg get` queries arborseg/<robot>/<camera>/info, which the zenoh sink answers with
intrinsics, class table, model and stream keys (docs/zenoh-schema.md). `arborseg get --list`
asks for the liveliness tokens (arborseg/<robot>/<camera>) and for every info document at
once, so it lists edges that hold a token and older edges that only answer queries.
A zenoh peer that has just connected may not know the edge's queryable yet, so a query that
finds nothing is asked again until the timeout.
"""
from __future__ import annotations

import json
import sys
import time

from .common import positive_float

WHAT = ("info", "stats")


def register(sub) -> None:
    p = sub.add_parser("get", help="ask live edges over zenoh for their info / stats, or list them (--list)",
                       description="Query what an edge's zenoh sink answers: its info document (intrinsics, "
                       "classes, model, stream keys) or its latest stats; --list lists the live robots and "
                       "cameras. Exit status 1 when nothing answers within --timeout.")
    p.add_argument("what", nargs="?", default="info", choices=WHAT, help="what to ask for (default info)")
    p.add_argument("--list", action="store_true",
                   help="list live robots/cameras (liveliness tokens and info replies; robot and camera default *)")
    p.add_argument("--connect", action="append", metavar="PROTO/HOST:PORT",
                   help="endpoint of the edge (or a router); repeatable (default tcp/127.0.0.1:7447)")
    p.add_argument("--listen", action="append", default=[], metavar="PROTO/HOST:PORT",
                   help="also listen here, so an edge can connect to us (default: nowhere)")
    p.add_argument("--mode", default="peer", choices=("peer", "client"), help="zenoh mode (default peer)")
    p.add_argument("--robot", help="robot name in the key (default robot1, with --list *; * for all)")
    p.add_argument("--camera", help="camera name in the key (default cam0, with --list *; * for all)")
    p.add_argument("--zenoh-config", metavar="FILE", default="", help="zenoh JSON5 config (TLS, access control)")
    p.add_argument("--timeout", type=positive_float, default=3.0, metavar="S",
                   help="give up after S seconds without an answer (default 3)")
    p.add_argument("--json", action="store_true", help="print JSON (one object) instead of text")
    p.set_defaults(func=main)


def _chunk(what: str, value: str) -> None:
    from ..zenoh import schema

    if value != "*":
        schema.check_chunk(what, value)


def main(args) -> int:
    from ..zenoh.session import SessionSettings

    robot = args.robot or ("*" if args.list else "robot1")
    camera = args.camera or ("*" if args.list else "cam0")
    settings = SessionSettings(mode=args.mode, listen=list(args.listen),
                               connect=list(args.connect or ["tcp/127.0.0.1:7447"]), zenoh_config=args.zenoh_config)
    try:
        _chunk("robot", robot)
        _chunk("camera", camera)
        settings.validate()
    except ValueError as exc:
        print(f"arborseg: error: get --{exc}", file=sys.stderr)
        return 2
    from ..zenoh.session import open_session

    try:
        session = open_session(settings)
    except (ConnectionError, ValueError) as exc:
        print(f"arborseg: error: {exc}", file=sys.stderr)
        return 1
    deadline = time.monotonic() + args.timeout
    where = f"{', '.join(settings.connect)} (robot {robot}, camera {camera})"
    try:
        if not _wait_connected(session, deadline):
            print(f"arborseg: get: nothing answered within {args.timeout:g} s: no zenoh peer or router reachable "
                  f"at {', '.join(settings.connect)}", file=sys.stderr)
            return 1
        if args.list:
            found = _list(session, robot, camera, deadline)
        else:
            found = _get(session, robot, camera, args.what, deadline)
    finally:
        session.close()
    if isinstance(found, str):  # a reply that does not follow the schema
        print(f"arborseg: get: {found}", file=sys.stderr)
        return 1
    if not found:
        what = "no live camera" if args.list else f"no {args.what}"
        print(f"arborseg: get: nothing answered within {args.timeout:g} s: {what} from {where}", file=sys.stderr)
        return 1
    wildcard = "*" in (robot, camera)
    if not args.list and not wildcard and len(found) > 1:
        print(f"arborseg: get: warning: {len(found)} edges answered as {robot}/{camera} "
              f"({', '.join(d['edge'] for d in found)}); each should have its own robot/camera name", file=sys.stderr)
    if args.json:
        # one document for one named camera; a list (each with its robot and camera) for a wildcard
        print(json.dumps({"cameras": found} if args.list else {"replies": found} if wildcard else found[0]))
    elif args.list:
        print(format_list(found))
    else:
        print("\n\n".join(format_info(d) if args.what == "info" else format_stats(d) for d in found))
    return 0


def _wait_connected(session, deadline: float) -> bool:
    while True:
        info = session.info
        if list(info.peers_zid()) or list(info.routers_zid()):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)


def _rounds(deadline: float, ask):
    """ask(timeout) until it returns something or the deadline passes."""
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return []
        got = ask(min(left, 1.0))
        if got:
            return got
        time.sleep(min(0.1, max(0.0, deadline - time.monotonic())))


def _key_parts(key: str) -> list[str]:
    return str(key).split("/")


def _replies(session, selector: str, timeout: float) -> list:
    import zenoh

    return list(session.get(selector, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                            timeout=timeout))


def _zid(replier) -> str:
    """The zenoh id of the session that replied (a replier id is that plus an entity number), as 32
    hex digits: zenoh prints the 128-bit id without its leading zeros, so one id in 16 would come out
    31 digits long, and ids of different lengths are harder to compare by eye or in a script."""
    if replier is None:
        return ""
    return str(getattr(replier, "zid", replier)).rjust(32, "0")


def _decode(sample, replier) -> dict:
    from ..zenoh import schema

    key = str(sample.key_expr)
    doc = schema.decode_json(sample.payload.to_bytes(), key)
    parts = _key_parts(key)
    return {"key": key, "robot": parts[1] if len(parts) > 1 else "", "camera": parts[2] if len(parts) > 2 else "",
            "edge": _zid(replier), "doc": doc}


def _get(session, robot: str, camera: str, what: str, deadline: float):
    from ..zenoh import schema

    def ask(timeout):
        out = []
        for reply in _replies(session, schema.key(robot, camera, what), timeout):
            if reply.ok is None:
                continue
            out.append(_decode(reply.ok, reply.replier_id))
        return out

    try:
        got = _rounds(deadline, ask)
    except schema.SchemaError as exc:
        return str(exc)
    # the edge's zenoh id tells two publishers of the same robot/camera apart
    return [dict(g["doc"], edge=g["edge"]) if what == "info" else dict(g["doc"], robot=g["robot"],
            camera=g["camera"], edge=g["edge"]) for g in got]


def _list(session, robot: str, camera: str, deadline: float):
    from ..zenoh import schema

    def ask(timeout):
        cams: dict[tuple[str, str], dict] = {}
        for reply in session.liveliness().get(schema.liveliness_key(robot, camera), timeout=timeout):
            if reply.ok is None:
                continue
            parts = _key_parts(reply.ok.key_expr)
            if len(parts) == 3:
                cams.setdefault((parts[1], parts[2]), {"robot": parts[1], "camera": parts[2]})["alive"] = True
        for reply in _replies(session, schema.key(robot, camera, schema.INFO), timeout):
            if reply.ok is None:
                continue
            try:
                g = _decode(reply.ok, reply.replier_id)
            except schema.SchemaError as exc:
                g = {"robot": _key_parts(reply.ok.key_expr)[1], "camera": _key_parts(reply.ok.key_expr)[2],
                     "error": str(exc), "doc": None, "edge": _zid(reply.replier_id)}
            c = cams.setdefault((g["robot"], g["camera"]), {"robot": g["robot"], "camera": g["camera"]})
            c["info"] = g["doc"]
            c["edges"] = sorted(set(c.get("edges", [])) | {g["edge"]})
            if "error" in g:
                c["error"] = g["error"]
        return [dict({"alive": False, "info": None, "edges": []}, **c) for _, c in sorted(cams.items())]

    return _rounds(deadline, ask)


# -- text ---------------------------------------------------------------------------------
def _size(info: dict | None) -> str:
    intr = (info or {}).get("intrinsics")
    return f"{intr['width']}x{intr['height']}" if isinstance(intr, dict) else "-"


def format_list(cams: list[dict]) -> str:
    rows = [("ROBOT", "CAMERA", "ALIVE", "MODEL", "SIZE", "CLASSES", "EDGE")]
    for c in cams:
        info = c.get("info") or {}
        classes = info.get("classes") or {}
        table = f"{classes.get('name')}/v{classes.get('version')}" if classes else "-"
        alive = "yes" if c["alive"] else "no token"
        rows.append((c["robot"], c["camera"], alive, info.get("model") or "-", _size(info), table,
                     ",".join(e[:8] for e in c.get("edges", [])) or "-"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip() for r in rows]
    n = len(cams)
    lines.append(f"{n} camera{'s' if n != 1 else ''}")
    errors = [f"{c['robot']}/{c['camera']}: {c['error']}" for c in cams if c.get("error")]
    return "\n".join(lines + errors)


def format_info(d: dict) -> str:
    intr = d.get("intrinsics")
    if isinstance(intr, dict):
        geom = (f"{intr['width']}x{intr['height']}, fx {intr['fx']:.2f} fy {intr['fy']:.2f}, "
                f"cx {intr['cx']:.2f} cy {intr['cy']:.2f} (pixel origin {intr.get('pixel_origin', 0)})")
    else:
        geom = "not known yet (no frame seen)"
    classes = d.get("classes") or {}
    names = classes.get("names") or []
    palette = d.get("palette") or classes.get("palette") or []
    lines = [f"{d.get('robot')}/{d.get('camera')}" + (f"  (edge {d['edge']})" if d.get("edge") else ""),
             f"  model        {d.get('model') or '(unknown)'}",
             f"  intrinsics   {geom}",
             f"  classes      {classes.get('name', '?')} v{classes.get('version', '?')}, void {classes.get('void', '?')}"]
    for i, name in enumerate(names):
        rgb = palette[i] if i < len(palette) else None
        colour = f"rgb({rgb[0]}, {rgb[1]}, {rgb[2]})" if isinstance(rgb, list) and len(rgb) == 3 else ""
        lines.append(f"               {i:3d} {name:<8} {colour}".rstrip())
    lines.append(f"  depth scale  {d.get('depth_scale')} units per metre")
    streams = d.get("streams") or {}
    if streams:
        w = max(len(k) for k in streams)
        wk = max(len(str(s.get("key"))) for s in streams.values())
        for i, (name, s) in enumerate(streams.items()):
            lines.append(f"  {'streams' if i == 0 else '':<12} {name:<{w}}  {str(s.get('key')):<{wk}}  "
                         f"{s.get('encoding')}")
    return "\n".join(lines)


def format_stats(d: dict) -> str:
    lat = d.get("latency_ms") or {}
    drops = d.get("drops") or {}
    fr = d.get("class_fractions") or {}

    def num(v, fmt):
        return format(v, fmt) if isinstance(v, (int, float)) else "-"

    lines = [f"{d.get('robot')}/{d.get('camera')}" + (f"  (edge {d['edge']})" if d.get("edge") else ""),
             f"  rate         {num(d.get('fps'), '.1f')} fps over {num(d.get('window_s'), '.1f')} s, "
             f"{d.get('frames', '-')} frames since start, last seq {d.get('seq', '-')}",
             f"  latency      capture to publish p50 {num(lat.get('capture_to_publish_p50'), '.1f')} ms, "
             f"p99 {num(lat.get('capture_to_publish_p99'), '.1f')} ms; encode p50 {num(lat.get('encode_p50'), '.1f')} ms",
             f"  model        {d.get('model') or '(unknown)'}, classes {d.get('classes', '-')}"]
    stages = lat.get("stages_p50") or {}
    if stages:
        lines.append("  stages p50   " + ", ".join(f"{k} {num(v, '.1f')} ms" for k, v in stages.items()))
    lines.append("  drops        " + (", ".join(f"{k} {v}" for k, v in drops.items()) or "none"))
    if fr:
        lines.append("  classes      " + ", ".join(f"{k} {num(v, '.1%')}" for k, v in fr.items()))
    return "\n".join(lines)
