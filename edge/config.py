"""Graph configuration: TOML keyed by stage name, validated before anything runs.

    [graph]                      # which stages, in which order
    source = "recorded"
    stages = ["cleanup", "hha"]
    sinks  = ["recorder"]

    [recorded]                   # one table per stage; its keys are the stage's Config fields
    path = "data/demo"

    [overlay_out]                # a second instance of a kind: name it and give its kind
    kind = "recorder"

Every stage class declares a dataclass ``Config``; its fields (with type annotations
and defaults) are the schema. An unknown table or key, or a value of the wrong type, is
a ConfigError that names the key path. ``--set stage.key=value`` overrides any key;
values are parsed as TOML literals (``true``, ``3``, ``"x"``, ``[1, 2]``) and fall back to
a plain string.
"""
from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from .readfile import read_bytes
from .registry import KINDS, resolve
from .stage import declared, graph_option_problems


class ConfigError(ValueError):
    """Invalid configuration; each message starts with its key path. A file with several
    mistakes raises one ConfigError holding them all (``messages``), one per line."""

    def __init__(self, message: str | list[str]) -> None:
        self.messages = [message] if isinstance(message, str) else list(message)
        super().__init__("\n".join(self.messages))


class _Errors:
    """Collects the ConfigErrors of independent checks so a file reports every mistake at once."""

    def __init__(self) -> None:
        self.messages: list[str] = []

    def attempt(self, fn, *args):
        try:
            return fn(*args)
        except ConfigError as exc:
            self.messages.extend(exc.messages)
            return None

    def add(self, message: str) -> None:
        self.messages.append(message)

    def raise_if_any(self) -> None:
        if self.messages:
            raise ConfigError(self.messages)


@dataclass
class GraphConfig:
    source: str = "recorded"
    stages: list[str] = field(default_factory=list)
    sinks: list[str] = field(default_factory=list)
    #: threaded: a thread per stage; sequential: one thread, deterministic
    mode: str = "threaded"
    #: auto = latest for live sources, block (lossless) for replay
    policy: str = "auto"
    queue_size: int = 4
    #: threads: a thread per chain stage (pipelined); one: the chain in one thread, fed the newest
    #: frame whenever it is free (a live graph whose network takes most of a frame period)
    chain: str = "threads"
    drain_timeout_s: float = 10.0
    #: reopen a source that stalls or fails: auto (live sources only) | always | never
    reopen: str = "auto"
    #: a source without a frame for this long counts as stalled
    stall_s: float = 2.0
    #: give up after this many reopen attempts in a row (0 = never give up)
    max_reopens: int = 0


@dataclass
class StageSpec:
    name: str
    kind: str
    cls: type
    config: Any


@dataclass
class PipelineConfig:
    graph: GraphConfig
    stages: dict[str, StageSpec]  # every table in the file, by name
    raw: dict[str, Any]

    def spec(self, name: str) -> StageSpec:
        return self.stages[name]


def default_config_text() -> str:
    return resources.files("edge").joinpath("default.toml").read_text()


def parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(raw: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``stage.key=value`` strings to a raw config dict (copied)."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items()}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected stage.key=value")
        path, value = item.split("=", 1)
        parts = path.strip().split(".")
        if len(parts) != 2 or not all(parts):
            raise ConfigError(f"--set {item!r}: the key must be stage.key, got {path!r}")
        table, key = parts
        out.setdefault(table, {})
        if not isinstance(out[table], dict):
            raise ConfigError(f"{table}: expected a table")
        out[table][key] = parse_value(value.strip())
    return out


def _check_type(where: str, value: Any, tp: Any) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _check_type(where, value, a)
            except ConfigError:
                pass
        raise ConfigError(f"{where}: expected {_tname(tp)}, got {type(value).__name__} {value!r}")
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list of {_tname(args[0]) if args else 'values'}, got {type(value).__name__} {value!r}")
        return [_check_type(f"{where}[{i}]", v, args[0]) for i, v in enumerate(value)] if args else value
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {type(value).__name__} {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {type(value).__name__} {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {type(value).__name__} {value!r}")
        return float(value)
    if tp is str:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)  # --set x.name=123 means the string "123"
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {type(value).__name__} {value!r}")
        return value
    return value


def _tname(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def build_dataclass(where: str, cls: type, table: dict[str, Any], ignore: tuple[str, ...] = ()) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    errors = _Errors()
    for key, value in table.items():
        if key in ignore:
            continue
        if key not in fields:
            known = ", ".join(sorted(fields)) or "none"
            errors.add(f"{where}.{key}: unknown key (known keys: {known})")
            continue
        checked = errors.attempt(_check_type, f"{where}.{key}", value, hints[key])
        if checked is not None or value is None:
            kwargs[key] = checked
    errors.raise_if_any()
    try:
        obj = cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    check = getattr(obj, "validate", None)
    if check is not None:
        try:
            check()
        except ValueError as exc:
            raise ConfigError(f"{where}.{exc}") from None
    return obj


def load_config(path: str | Path | None = None, overrides: list[str] | None = None, text: str | None = None) -> PipelineConfig:
    """Read (or take the embedded default), apply overrides, validate; import no heavy module."""
    if text is None:
        if path is None:
            text = default_config_text()
            where = "default config"
        else:
            p = Path(path)
            data = read_bytes(p, ConfigError, missing="config file not found",
                              directory="is a directory, not a config file (TOML)", what="the config")
            try:
                text = data.decode()
            except UnicodeDecodeError:
                raise ConfigError(f"{p}: not a text file; a config is TOML") from None
            where = str(p)
    else:
        where = "config"
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML: {exc}") from None
    raw = apply_overrides(raw, overrides or [])
    errors = _Errors()
    graph = None
    if not isinstance(raw.get("graph", {}), dict):
        errors.add("graph: expected a table")
    else:
        graph = errors.attempt(build_dataclass, "graph", GraphConfig, raw.get("graph", {}))
    if graph is not None:
        for message in _graph_problems(graph):
            errors.add(message)
    stages: dict[str, StageSpec] = {}
    used = ([graph.source] + graph.stages + graph.sinks) if graph is not None else []
    names = [k for k in raw if k != "graph"] + [n for n in used if n not in raw]
    for name in dict.fromkeys(names):
        spec = errors.attempt(_stage_spec, name, raw.get(name, {}))
        if spec is not None:
            stages[name] = spec
    if graph is not None:
        for role, lst in (("source", [graph.source]), ("stage", graph.stages), ("sink", graph.sinks)):
            for i, n in enumerate(lst):
                if n not in stages:
                    continue  # its own error is already reported
                r = declared(stages[n].cls).role
                key = "graph.source" if role == "source" else f"graph.{role}s[{i}]"
                if r != role:
                    errors.add(f"{key}: '{n}' (kind {stages[n].kind}) is a {r}, not a {role}")
        if len(set(used)) != len(used):
            errors.add(f"graph: a stage name is used twice in {used}")
    # the chain checks read every stage's declarations: only meaningful once each stage is valid
    errors.raise_if_any()
    check_fields(graph, stages)
    check_inputs(graph, stages)
    return PipelineConfig(graph=graph, stages=stages, raw=raw)


def _graph_problems(graph: GraphConfig) -> list[str]:
    problems = graph_option_problems(graph.mode, graph.policy, graph.chain)
    if graph.reopen not in ("auto", "always", "never"):
        problems.append(f"graph.reopen: expected 'auto', 'always' or 'never', got {graph.reopen!r}")
    if not 0 < graph.stall_s <= 3600:
        problems.append(f"graph.stall_s: expected (0, 3600] seconds, got {graph.stall_s}")
    if not 1 <= graph.queue_size <= 1000:
        problems.append(f"graph.queue_size: expected 1..1000, got {graph.queue_size}")
    if not 0 < graph.drain_timeout_s <= 3600:
        problems.append(f"graph.drain_timeout_s: expected (0, 3600] seconds, got {graph.drain_timeout_s}")
    if graph.max_reopens < 0:
        problems.append(f"graph.max_reopens: expected >= 0 (0 = never give up), got {graph.max_reopens}")
    if not graph.sinks:
        problems.append("graph.sinks: a graph needs at least one sink (\"null\" discards frames)")
    return problems


def _stage_spec(name: str, table: Any) -> StageSpec:
    if not isinstance(table, dict):
        raise ConfigError(f"{name}: expected a table of stage settings, got {type(table).__name__}")
    kind = table.get("kind", name)
    if not isinstance(kind, str):
        raise ConfigError(f"{name}.kind: expected a string, got {type(kind).__name__} {kind!r}")
    if kind not in KINDS:
        raise ConfigError(f"{name}: unknown stage kind {kind!r} (known: {', '.join(sorted(KINDS))})")
    cls = resolve(kind)
    config = build_dataclass(name, declared(cls).config_class, table, ignore=("kind",))
    return StageSpec(name=name, kind=kind, cls=cls, config=config)


def _need_text(need) -> str:
    return f"frame.{need}" if isinstance(need, str) else " or ".join(f"frame.{n}" for n in need)


def check_fields(graph: GraphConfig, stages: dict[str, StageSpec]) -> None:
    """Every Frame field a stage or sink declares it reads is written by the source or a stage
    before it (edge.stage: READS / WRITES)."""
    from .infer.bundle import BundleError

    def reads(name: str):
        spec = stages[name]
        try:
            return declared(spec.cls).reads(spec.config)
        except BundleError:
            return ()  # the stage's own check (check_inputs) names what is wrong with its bundle

    def writes(name: str):
        spec = stages[name]
        return declared(spec.cls).writes(spec.config)

    have = set(writes(graph.source))
    chain = [(f"graph.stages[{i}]", n) for i, n in enumerate(graph.stages)]
    sinks = [(f"graph.sinks[{i}]", n) for i, n in enumerate(graph.sinks)]
    for key, name in chain + sinks:
        for need in reads(name):
            options = (need,) if isinstance(need, str) else tuple(need)
            if not have & set(options):
                writers = sorted(k for k in KINDS if _writes_any(k, options))
                hint = f" (written by: {', '.join(writers)})" if writers else ""
                raise ConfigError(f"{key}: '{name}' (kind {stages[name].kind}) reads {_need_text(need)}, which neither "
                                  f"the source '{graph.source}' nor a stage before it writes{hint}")
        if (key, name) in chain:
            have |= set(writes(name))


def check_inputs(graph: GraphConfig, stages: dict[str, StageSpec]) -> None:
    """Each reader's ``check_inputs`` against the declared facts of the fields written before it
    (edge.stage: ``facts`` / ``check_inputs``), in chain order; sinks see the whole chain's."""
    facts: dict[str, dict] = {}
    for name in [graph.source] + graph.stages + graph.sinks:
        spec = stages[name]
        kind = declared(spec.cls)
        try:
            kind.check_inputs(spec.config, dict(facts))
        except ValueError as exc:
            raise ConfigError(f"{name}: {exc}") from None
        if name not in graph.sinks:
            for field_name, held in kind.facts(spec.config).items():
                facts[field_name] = {"stage": name, **held}


def _writes_any(kind: str, fields: tuple[str, ...]) -> bool:
    d = declared(resolve(kind))
    if d.role != "stage":
        return False
    try:
        return bool(set(d.writes(d.config_class())) & set(fields))
    except Exception:  # noqa: BLE001 - a kind whose defaults cannot be built writes nothing we can name
        return False


def instantiate(cfg: PipelineConfig):
    """Build the Graph (stage objects) from a validated config. Heavy imports happen in open()."""
    from .runner import Graph

    from .supervise import ReopeningSource, ReopenPolicy

    def make(name):
        s = cfg.stages[name]
        return (name, s.cls(s.config))

    g = cfg.graph
    src_name, src = make(g.source)
    # A source with its own reconnect logic (oakd) is not wrapped twice under 'auto', nor is a
    # replay paced like a camera: its faults are errors in a file, not a device to reopen.
    d = declared(src)
    auto = d.live and not d.reconnects_itself and not d.replay
    if g.reopen == "always" or (g.reopen == "auto" and auto):
        src = ReopeningSource(src, ReopenPolicy(stall_s=g.stall_s, max_reopens=g.max_reopens))
    return Graph(
        source=(src_name, src),
        stages=[make(n) for n in cfg.graph.stages],
        sinks=[make(n) for n in cfg.graph.sinks],
    )

