"""Species parameter files: Weber & Penn (1995) parameters plus what the simulator adds.

A species is a TOML (or JSON) file. Top-level keys are the tree-wide Weber & Penn parameters
(``shape``, ``levels``, ``ratio`` ...); per-level parameters are lists indexed by stem level
(0 = trunk), e.g. ``down_angle = [0, 60, 45, 45]``; the ``[sim]`` table holds the simulator's
own settings (target height, colours). See docs/sim.md for the list and meaning of every key.

The bundled presets live in sim_sources/species/; a user species is any file path. A preset
with ``held_out = true`` is a test species: ``all`` and the sampling pool
(sim_sources.sampling) leave it out, so data made from them never contains it.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

LEAF_SHAPES = ("elliptic", "ovate", "lanceolate", "lobed", "mitten", "deltoid", "palmate")

PER_LEVEL = (
    "length", "length_v", "taper", "seg_splits", "split_angle", "split_angle_v", "curve_res",
    "curve", "curve_back", "curve_v", "branches", "down_angle", "down_angle_v", "rotate", "rotate_v",
)


class SpeciesError(ValueError):
    """A species file or name is wrong; the message names the file and the key."""


@dataclass(frozen=True)
class SimParams:
    #: total tree height range in metres; each instance draws one (the tree is scaled to it)
    height: tuple[float, float] = (6.0, 8.0)
    #: bark colour (linear RGB 0..1) and leaf colour; instances vary around them
    bark_color: tuple[float, float, float] = (0.30, 0.24, 0.18)
    leaf_color: tuple[float, float, float] = (0.20, 0.38, 0.10)
    #: relative colour jitter per instance (0.1 = +-10 %)
    color_jitter: float = 0.12
    #: tube sides per stem level (trunk first)
    sides: tuple[int, ...] = (12, 6, 4, 3)
    #: most tube segments drawn per stem level (thin stems need fewer rings; the renderer is vertex-bound)
    max_segments: tuple[int, ...] = (64, 10, 4, 2)
    #: stems thinner than this radius (m) are drawn at least this thick (sub-pixel twigs vanish otherwise)
    min_radius: float = 0.002
    #: radius multiplier per stem level (thin far twigs of a scaled-down tree would vanish)
    radius_scale: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    #: leaf size multiplier on leaf_scale (trees are scaled down to ``height``; leaves keep metric size)
    leaf_factor: float = 0.5
    #: leaf count multiplier on ``leaves``
    leaf_count_factor: float = 1.0


@dataclass(frozen=True)
class Species:
    name: str
    shape: int
    levels: int
    scale: float
    scale_v: float
    base_size: float
    base_splits: int
    ratio: float
    ratio_power: float
    flare: float
    lobes: int
    lobe_depth: float
    attraction_up: float
    leaves: int
    leaf_shape: str
    leaf_scale: float
    leaf_scale_x: float
    leaf_bend: float
    length: tuple[float, ...]
    length_v: tuple[float, ...]
    taper: tuple[float, ...]
    seg_splits: tuple[float, ...]
    split_angle: tuple[float, ...]
    split_angle_v: tuple[float, ...]
    curve_res: tuple[int, ...]
    curve: tuple[float, ...]
    curve_back: tuple[float, ...]
    curve_v: tuple[float, ...]
    branches: tuple[int, ...]
    down_angle: tuple[float, ...]
    down_angle_v: tuple[float, ...]
    rotate: tuple[float, ...]
    rotate_v: tuple[float, ...]
    sim: SimParams = field(default_factory=SimParams)
    description: str = ""
    source: str = ""
    #: a test species: never in ``all`` nor in the sampling pool
    held_out: bool = False

    def level(self, key: str, n: int):
        """Per-level parameter ``key`` at stem level ``n`` (the last entry repeats)."""
        seq = getattr(self, key)
        return seq[min(n, len(seq) - 1)]


def _fields(cls) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls)}


def _coerce(where: str, key: str, value: Any, tp: str) -> Any:
    def bad(expect: str):
        raise SpeciesError(f"{where}: key '{key}': expected {expect}, got {type(value).__name__} {value!r}")

    if tp in ("int",):
        if isinstance(value, bool) or not isinstance(value, int):
            bad("an integer")
        return value
    if tp == "bool":
        if not isinstance(value, bool):
            bad("true or false")
        return value
    if tp == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            bad("a number")
        return float(value)
    if tp == "str":
        if not isinstance(value, str):
            bad("a string")
        return value
    if tp.startswith("tuple[float"):
        if not isinstance(value, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            bad("a list of numbers")
        return tuple(float(v) for v in value)
    if tp.startswith("tuple[int"):
        if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            bad("a list of integers")
        return tuple(value)
    return value


def species_from_dict(d: dict[str, Any], where: str) -> Species:
    """Build and check a Species; every error names ``where`` and the key."""
    if not isinstance(d, dict):
        raise SpeciesError(f"{where}: expected a table of species parameters")
    fields = _fields(Species)
    kwargs: dict[str, Any] = {}
    for key, value in d.items():
        if key == "sim":
            continue
        if key not in fields:
            raise SpeciesError(f"{where}: key '{key}': unknown parameter (known: {', '.join(sorted(fields))})")
        kwargs[key] = _coerce(where, key, value, str(fields[key].type))
    sim_raw = d.get("sim", {})
    if not isinstance(sim_raw, dict):
        raise SpeciesError(f"{where}: key 'sim': expected a table")
    sim_fields = _fields(SimParams)
    sim_kwargs = {}
    for key, value in sim_raw.items():
        if key not in sim_fields:
            raise SpeciesError(f"{where}: key 'sim.{key}': unknown parameter (known: {', '.join(sorted(sim_fields))})")
        sim_kwargs[key] = _coerce(where, f"sim.{key}", value, str(sim_fields[key].type))
    kwargs["sim"] = SimParams(**sim_kwargs)
    missing = [k for k, f in fields.items() if k not in kwargs and f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING]
    if missing:
        raise SpeciesError(f"{where}: missing key(s) {', '.join(missing)}")
    sp = Species(**kwargs)
    _check(sp, where)
    return sp


def _check(sp: Species, where: str) -> None:
    def fail(key: str, msg: str):
        raise SpeciesError(f"{where}: key '{key}': {msg}")

    if not 0 <= sp.shape <= 8:
        fail("shape", f"expected 0..8 (Weber & Penn crown shapes), got {sp.shape}")
    if not 1 <= sp.levels <= 4:
        fail("levels", f"expected 1..4 stem levels, got {sp.levels}")
    for key in PER_LEVEL:
        if len(getattr(sp, key)) < sp.levels:
            fail(key, f"expected one value per stem level ({sp.levels}), got {len(getattr(sp, key))}")
    if sp.scale <= 0:
        fail("scale", f"must be > 0, got {sp.scale}")
    if not 0 <= sp.base_size < 1:
        fail("base_size", f"expected a fraction in [0, 1), got {sp.base_size}")
    if sp.ratio <= 0:
        fail("ratio", f"must be > 0, got {sp.ratio}")
    if sp.leaf_shape not in LEAF_SHAPES:
        fail("leaf_shape", f"expected one of {', '.join(LEAF_SHAPES)}, got {sp.leaf_shape!r}")
    if sp.leaf_scale <= 0 or sp.leaf_scale_x <= 0:
        fail("leaf_scale", "leaf_scale and leaf_scale_x must be > 0")
    if any(c < 1 for c in sp.curve_res[: sp.levels]):
        fail("curve_res", f"every level needs at least 1 segment, got {list(sp.curve_res)}")
    lo, hi = sp.sim.height
    if not 0 < lo <= hi:
        fail("sim.height", f"expected [min, max] with 0 < min <= max, got {list(sp.sim.height)}")
    for key in ("bark_color", "leaf_color"):
        c = getattr(sp.sim, key)
        if len(c) != 3 or not all(0 <= x <= 1 for x in c):
            fail(f"sim.{key}", f"expected [r, g, b] in 0..1, got {list(c)}")
    if len(sp.sim.sides) < sp.levels or any(s < 3 for s in sp.sim.sides):
        fail("sim.sides", f"expected >= 3 sides for each of {sp.levels} levels, got {list(sp.sim.sides)}")


def _bundled_dir():
    return resources.files("sim_sources").joinpath("species")


def available() -> list[str]:
    """Names of the bundled species presets, held-out ones included."""
    return sorted(p.name[:-5] for p in _bundled_dir().iterdir() if p.name.endswith(".toml"))


def held_out() -> list[str]:
    """Names of the bundled presets marked ``held_out``: test species, named explicitly to be used."""
    return [n for n in available() if load(n).held_out]


def training_presets() -> list[str]:
    """What ``all`` means: the bundled presets less the held-out ones (also the default sampling pool)."""
    out = set(held_out())
    return [n for n in available() if n not in out]


def species_dict(sp: Species) -> dict[str, Any]:
    """A species as the plain table a species file holds (``species_from_dict`` reads it back unchanged)."""
    d = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(sp).items() if k != "sim"}
    d["sim"] = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(sp.sim).items()}
    return d


def load_file(path: str | Path) -> Species:
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise SpeciesError(f"{p}: species file not found") from None
    try:
        d = json.loads(text) if p.suffix == ".json" else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise SpeciesError(f"{p}: not valid {'JSON' if p.suffix == '.json' else 'TOML'}: {exc}") from None
    d.setdefault("name", p.stem)
    return species_from_dict(d, str(p))


def load(name_or_path: str) -> Species:
    """A bundled preset by name, or a species file by path (.toml or .json)."""
    if name_or_path.endswith((".toml", ".json")) or "/" in name_or_path:
        return load_file(name_or_path)
    names = available()
    if name_or_path not in names:
        raise SpeciesError(f"unknown species {name_or_path!r}; available: {', '.join(names)} "
                           f"(or give the path of a .toml/.json species file)")
    return _bundled(name_or_path)


@functools.lru_cache(maxsize=None)
def _bundled(name: str) -> Species:
    # the bundled files are part of the package (and Species is frozen): read each once
    d = tomllib.loads(_bundled_dir().joinpath(f"{name}.toml").read_text())
    d.setdefault("name", name)
    return species_from_dict(d, f"sim_sources/species/{name}.toml")


def resolve_list(spec: str) -> list[Species]:
    """'all' (the training presets) or a comma-separated list of names/paths."""
    items = names_of(spec)
    if not items:
        raise SpeciesError(f"--species: no species given; available: {', '.join(available())}")
    return [load(s) for s in items]


def names_of(spec: str) -> list[str]:
    """The names/paths a --species value lists; 'all' is the training presets (held-out ones are named)."""
    return training_presets() if spec.strip() == "all" else [s.strip() for s in spec.split(",") if s.strip()]
