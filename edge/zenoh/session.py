"""Zenoh session settings shared by the publisher sink and the ground station.

``config_entries`` is pure (settings -> the zenoh config keys we set, as JSON5 strings);
``open_session`` imports zenoh and opens. Defaults: peer mode, listening on
tcp/127.0.0.1:7447, multicast scouting off, shared memory off (it only helps a consumer
on the same host and costs a 16 MB /dev/shm pool), and a short connect retry so a peer
that starts first, or comes back after dying, is connected within ~0.3 s instead of the
default backoff's seconds.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

MODES = ("peer", "client", "router")
LINK_PROTOCOLS = ("tcp", "tls", "udp", "quic", "unixsock-stream", "ws")
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


@dataclass
class SessionSettings:
    mode: str = "peer"
    listen: list[str] = field(default_factory=lambda: [DEFAULT_LISTEN])
    connect: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    shared_memory: bool = False
    #: a zenoh JSON5 config file (TLS certificates, access control); the keys above are set on top of it
    zenoh_config: str = ""
    retry_init_ms: int = 100
    retry_max_ms: int = 250

    def validate(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode: expected one of {', '.join(MODES)}, got {self.mode!r}")
        for name in ("listen", "connect"):
            for i, ep in enumerate(getattr(self, name)):
                check_endpoint(f"{name}[{i}]", ep)
        if self.mode == "client" and not self.connect:
            raise ValueError("connect: client mode needs at least one router endpoint, e.g. [\"tcp/127.0.0.1:7447\"]")
        if self.zenoh_config and not Path(self.zenoh_config).is_file():
            raise ValueError(f"zenoh_config: file not found: {self.zenoh_config}")
        if not 1 <= self.retry_init_ms <= self.retry_max_ms:
            raise ValueError(f"retry_init_ms: expected 1 <= retry_init_ms <= retry_max_ms, got "
                             f"{self.retry_init_ms} and {self.retry_max_ms}")


def check_endpoint(where: str, ep: str) -> None:
    proto, sep, rest = ep.partition("/")
    if not sep or proto not in LINK_PROTOCOLS or not rest:
        raise ValueError(f"{where}: expected an endpoint PROTO/HOST:PORT such as tcp/127.0.0.1:7447 "
                         f"(PROTO one of {', '.join(LINK_PROTOCOLS)}), got {ep!r}")


def config_entries(s: SessionSettings) -> dict[str, str]:
    """The config keys we set, key path -> JSON5 value text (what Config.insert_json5 takes)."""
    retry = {"period_init_ms": s.retry_init_ms, "period_max_ms": s.retry_max_ms, "period_increase_factor": 1.5}
    out = {
        "mode": json.dumps(s.mode),
        "scouting/multicast/enabled": json.dumps(bool(s.multicast_scouting)),
        "transport/shared_memory/enabled": json.dumps(bool(s.shared_memory)),
        "connect/retry": json.dumps(retry),
        "listen/retry": json.dumps(retry),
    }
    # Always explicit: an empty list means "listen nowhere", not zenoh's default of every interface.
    out["listen/endpoints"] = json.dumps(list(s.listen))
    out["connect/endpoints"] = json.dumps(list(s.connect))
    return out


def build_config(s: SessionSettings):
    import zenoh

    cfg = zenoh.Config.from_file(s.zenoh_config) if s.zenoh_config else zenoh.Config()
    for k, v in config_entries(s).items():
        try:
            cfg.insert_json5(k, v)
        except Exception as exc:  # noqa: BLE001 - zenoh raises its own ZError; name the key
            raise ValueError(f"zenoh config {k} = {v}: {exc}") from None
    return cfg


def open_session(s: SessionSettings):
    """Open a zenoh session; the error names the endpoints when none can be used."""
    import zenoh

    zenoh.init_log_from_env_or("error")
    try:
        return zenoh.open(build_config(s))
    except zenoh.ZError as exc:
        raise ConnectionError(f"zenoh: cannot open a {s.mode} session (listen {s.listen}, connect {s.connect}): "
                              f"{exc}") from None
