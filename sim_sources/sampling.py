"""Sampled species: every tree its own Weber & Penn parameters, drawn around and between presets.

``arborseg sim generate --species sampled`` makes each tree from (dataset seed, instance) alone:

- two presets A and B from the pool (the training presets by default; a held-out preset can
  never enter it) and a blend weight w: 0 for ``AROUND_SHARE`` of the trees (around A), else
  uniform in [0, 1] (between A and B);
- every numeric parameter is (1 - w) A + w B, then moved within its key's spread (``SPREADS``,
  scaled by ``vary``) and clipped to plausible bounds; integers are rounded after that;
- discrete parameters (stem levels, crown shape, leaf shape, the sign of ``rotate``) come from A
  with probability 1 - w, else from B; crown and leaf shape sometimes from the whole vocabulary
  instead, so crown/leaf combinations no preset has are in the data too;
- per-level lists are aligned by role, not by index: trunk, branch levels, twig level, leaf
  orientation; a 3-level and a 4-level preset blend twig level with twig level, and a middle
  branch level only one of them has comes from that one alone;
- bark, leaf and ground colours: the presets' colour mixed towards one from a plausible palette;
- the look: sun elevation, azimuth, intensity, colour and ambient, sky gradient, haze and clouds;
- a growth habit no preset of the pool need have: with ``weeping`` > 0, that share of the trees
  (times min(vary, 1)) hang their twigs (``attraction_up`` drawn in ``WEEPING_ATTRACTION``), so a
  pool without a weeping preset still holds weeping crowns.

Every key draws from its own random stream (seeded by the tree and the key's name), so changing
one key's spread, or adding a key, leaves every other draw as it was; ``vary`` scales the
spreads, not the draws, so ``--vary 0.5`` gives the same trees less varied. A stem budget keeps
a drawn tree from growing many more stems and leaves than its two presets (jitter on three
count levels compounds). ``SampledTree.record`` holds every draw and the resulting parameter
set (a species table ``species_from_dict`` reads), written to each recording's meta.json.
"""
from __future__ import annotations

import colorsys
import functools
import math
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from .render import Lighting, Sky
from .scene import SceneLook, instance_seed
from .species import LEAF_SHAPES, PER_LEVEL, Species, SpeciesError, load, species_dict, species_from_dict, training_presets

#: name of the sampled pseudo-species (--species sampled; recordings sampled_<instance>)
SAMPLED = "sampled"
#: share of trees drawn around one preset (w = 0); the rest lie between two
AROUND_SHARE = 0.3
#: chance (at vary = 1) that crown shape / leaf shape come from the whole vocabulary, not a preset
ANY_SHAPE = 0.25
ANY_LEAF_SHAPE = 0.3
#: a drawn tree may have this much more (estimated) stems or leaves than the larger of its presets
BUDGET_SLACK = 1.25
#: crown shapes drawn from the vocabulary (8, the pruning envelope, is not modelled)
CROWN_SHAPES = 8
#: random numbers drawn per per-level key (more than any tree's levels + 1, so L does not shift them)
MAX_ENTRIES = 6
#: the weeping habit's ``attraction_up`` (twigs bent towards the ground; the willow preset has -2)
WEEPING_ATTRACTION = (-2.5, -1.0)


@dataclass(frozen=True)
class Spread:
    """How a blended value moves: ``abs`` adds amount x vary x U(-1, 1); ``rel`` multiplies by
    exp(amount x vary x U(-1, 1)); then it is clipped to [lo, hi] (and rounded if ``integer``)."""

    kind: str
    amount: float
    lo: float
    hi: float
    integer: bool = False


#: tree-wide numeric parameters (``scale``/``scale_v`` are blended only: the drawn size is [sim] height)
TREE_SPREADS: dict[str, Spread] = {
    "base_size": Spread("abs", 0.08, 0.0, 0.6),
    "base_splits": Spread("abs", 0.7, 0, 4, integer=True),
    "ratio": Spread("rel", 0.25, 0.008, 0.045),
    "ratio_power": Spread("abs", 0.2, 1.0, 2.5),
    "flare": Spread("rel", 0.3, 0.0, 1.5),
    "lobes": Spread("abs", 1.5, 0, 9, integer=True),
    "lobe_depth": Spread("abs", 0.03, 0.0, 0.15),
    "attraction_up": Spread("abs", 0.4, -3.0, 1.2),
    "leaves": Spread("rel", 0.35, 1, 60, integer=True),
    "leaf_scale": Spread("rel", 0.35, 0.04, 0.4),
    "leaf_scale_x": Spread("rel", 0.3, 0.12, 1.3),
    "leaf_bend": Spread("abs", 0.15, 0.0, 1.0),
}

#: per-level parameters (entry 0 = trunk ... entry L = leaf orientation). ``rotate`` blends its
#: magnitude (its sign, alternate vs spiral, is picked); ``down_angle_v`` and ``curve_back`` keep
#: the blend's sign / zero, which switch the generator's mode.
LEVEL_SPREADS: dict[str, Spread] = {
    "length": Spread("rel", 0.2, 0.0, 2.0),
    "length_v": Spread("abs", 0.04, 0.0, 0.3),
    "taper": Spread("abs", 0.04, 0.6, 1.0),
    "seg_splits": Spread("abs", 0.08, 0.0, 0.5),
    "split_angle": Spread("abs", 10.0, 0.0, 60.0),
    "split_angle_v": Spread("abs", 5.0, 0.0, 30.0),
    "curve_res": Spread("abs", 1.0, 1, 20, integer=True),
    "curve": Spread("abs", 15.0, -120.0, 120.0),
    "curve_back": Spread("abs", 15.0, -120.0, 120.0),
    "curve_v": Spread("abs", 20.0, -200.0, 200.0),
    "branches": Spread("rel", 0.3, 0, 150, integer=True),
    "down_angle": Spread("abs", 12.0, 0.0, 110.0),
    "down_angle_v": Spread("abs", 10.0, -60.0, 60.0),
    "rotate": Spread("abs", 15.0, 0.0, 180.0),
    "rotate_v": Spread("abs", 10.0, 0.0, 60.0),
}
#: forks on the twig level and in the leaf entry multiply the most numerous stems: kept small
TWIG_SEG_SPLITS_MAX = 0.2

#: [sim] settings
SIM_SPREADS: dict[str, Spread] = {
    "height": Spread("abs", 0.6, 4.0, 10.0),  # one shift for both ends of the range
    "radius_scale": Spread("rel", 0.15, 0.5, 5.0),  # per stem level
    "leaf_factor": Spread("rel", 0.2, 0.2, 1.5),
    "leaf_count_factor": Spread("rel", 0.25, 0.1, 2.5),
}

#: colour palettes as (hue, saturation, value) ranges of linear RGB; pale (birch-like) bark included
PALETTES: dict[str, tuple[tuple[float, float], ...]] = {
    "bark": ((0.03, 0.16), (0.04, 0.45), (0.10, 0.75)),
    "leaf": ((0.17, 0.36), (0.45, 0.90), (0.20, 0.55)),
    "ground": ((0.08, 0.30), (0.30, 0.75), (0.15, 0.42)),
}
#: the ground tint of the preset scenes, the centre the sampled ground mixes away from
GROUND_COLOR = (0.25, 0.33, 0.12)


@dataclass(frozen=True)
class Range:
    """A look value: centre +- half x vary (uniform), clipped to [lo, hi]."""

    centre: float
    half: float
    lo: float
    hi: float


LOOK_RANGES: dict[str, Range] = {
    "sun_elevation_deg": Range(45.0, 30.0, 5.0, 85.0),
    "sun_intensity": Range(1.0, 0.25, 0.4, 1.6),
    "ambient": Range(0.45, 0.17, 0.15, 0.8),
    # > 0 warm (low sun, haze), < 0 cool; 0 = white
    "sun_warmth": Range(0.3, 0.5, -0.5, 1.0),
    # 0 clear blue, 1 hazy grey
    "sky_haze": Range(0.35, 0.35, 0.0, 1.0),
    "sky_brightness": Range(1.0, 0.12, 0.6, 1.3),
    "cloud_threshold": Range(0.6, 0.22, 0.3, 0.95),
    "cloud_opacity": Range(0.5, 0.3, 0.0, 0.9),
}
WARM_SUN = (1.0, 0.78, 0.55)
COOL_SUN = (0.9, 0.95, 1.0)
CLEAR_SKY = ((0.25, 0.45, 0.88), (0.72, 0.82, 0.94))  # zenith, horizon
HAZY_SKY = ((0.62, 0.66, 0.72), (0.86, 0.87, 0.88))


@dataclass(frozen=True)
class Sampling:
    """The sampling mode's settings: the preset pool (names or species files), the spread scale and
    the share of trees given the weeping habit."""

    pool: tuple[str, ...] = ()  # empty: the training presets
    vary: float = 1.0
    weeping: float = 0.0

    def presets(self) -> list[Species]:
        """The pool's species, sorted by name (the draws do not depend on the order given)."""
        names = list(self.pool) or training_presets()
        if not names:
            raise SpeciesError("sampling pool: no presets")
        if not 0.0 <= self.vary <= 2.0:
            raise SpeciesError(f"--vary: expected 0..2, got {self.vary}")
        if not 0.0 <= self.weeping <= 1.0:
            raise SpeciesError(f"--weeping: expected a share 0..1, got {self.weeping}")
        out = {}
        for n in names:
            sp = _load(n)
            if sp.held_out:
                raise SpeciesError(f"sampling pool: {n} is a held-out species (held_out = true); "
                                   "it never enters the pool, so sampled data stays free of it")
            out[sp.name] = sp
        return [out[k] for k in sorted(out)]

    def describe(self) -> dict:
        return {"pool": [sp.name for sp in self.presets()], "vary": self.vary,
                **({"weeping": self.weeping} if self.weeping else {})}


@functools.lru_cache(maxsize=64)
def _load(name: str) -> Species:
    # a dataset plans and draws many trees from the same few files
    return load(name)


@dataclass
class SampledTree:
    species: Species
    look: SceneLook
    record: dict


class _Streams:
    """One generator per key: (tree seed, crc32 of the key) seeds it, so keys never share draws."""

    def __init__(self, seed: int) -> None:
        self.seed = seed

    def rng(self, key: str) -> np.random.Generator:
        return np.random.default_rng([self.seed, zlib.crc32(key.encode())])

    def uniform(self, key: str, n: int | None = None):
        r = self.rng(key).uniform(-1.0, 1.0, n)
        return r if n is not None else float(r)


def _r(x: float) -> float:
    """Drawn floats are rounded, so meta.json holds exactly the values the tree was grown with."""
    return round(float(x), 6)


def _move(x: float, s: Spread, u: float, vary: float) -> float | int:
    y = x + s.amount * vary * u if s.kind == "abs" else x * math.exp(s.amount * vary * u)
    y = min(max(y, s.lo), s.hi)
    return int(round(y)) if s.integer else _r(y)


def role_index(i: int, levels: int, preset_levels: int) -> int | None:
    """The entry of a preset with ``preset_levels`` stem levels that plays role ``i`` in a tree of
    ``levels`` levels: trunk to trunk, twig level to twig level, leaf entry to leaf entry, middle
    branch levels by depth; None where the preset has no such branch level."""
    if i == 0:
        return 0
    if i >= levels:
        return preset_levels + (i - levels)
    if i == levels - 1:
        return preset_levels - 1
    return i if i <= preset_levels - 2 else None


def stem_estimate(sp: Species) -> tuple[float, float]:
    """(stems, leaves) a species grows, roughly: the product of the per-parent counts (clones share
    their stem's children, so splits do not multiply). For comparing a tree with its presets."""
    n = total = 1.0
    for L in range(1, sp.levels):
        n *= max(sp.level("branches", L), 0)
        total += n
    return total, n * abs(sp.leaves) * sp.sim.leaf_count_factor


def _hsv_color(rng: np.random.Generator, palette) -> tuple[float, float, float]:
    h, s, v = (float(rng.uniform(lo, hi)) for lo, hi in palette)
    return tuple(_r(c) for c in colorsys.hsv_to_rgb(h, s, v))


def _lerp3(a, b, t: float) -> tuple[float, float, float]:
    return tuple(_r((1 - t) * x + t * y) for x, y in zip(a, b))


class _Draw:
    """One tree's draw: its streams, spread scale, presets A and B, blend weight and record.

    The helpers below fill the record in the order a reader of meta.json meets it (presets, picks,
    params, colours, budget, look)."""

    def __init__(self, st: _Streams, vary: float, a: Species, b: Species, w: float, rec: dict) -> None:
        self.st, self.vary, self.a, self.b, self.w, self.rec = st, vary, a, b, w, rec

    def blend(self, a, b) -> float:
        return (1 - self.w) * a + self.w * b

    def blend_aligned(self, a, b):
        """The blend of two role-aligned entries; an entry only one preset has comes from it alone."""
        return a if b is None else b if a is None else self.blend(a, b)

    def pick(self, key: str, va, vb, vocabulary=None, p_any: float = 0.0):
        """A discrete value: A's with probability 1 - w, else B's; with ``vocabulary``, sometimes any."""
        r = self.st.rng(f"pick/{key}")
        u_from, u_any, k_any = r.random(), r.random(), int(r.integers(1 << 30))
        if vocabulary is not None and u_any < p_any * min(self.vary, 1.0):
            val, src = vocabulary[k_any % len(vocabulary)], "any"
        elif u_from < 1.0 - self.w:
            val, src = va, "a"
        else:
            val, src = vb, "b"
        self.rec.setdefault("picks", {})[key] = {"a": va, "b": vb, "value": val, "from": src}
        return val


def _choose_presets(pool: list[Species], st: _Streams, vary: float, rec: dict) -> _Draw:
    """Presets A and B (distinct where the pool allows) and the blend weight w."""
    g = st.rng("presets")
    ia = int(g.integers(len(pool)))
    ib = (ia + 1 + int(g.integers(len(pool) - 1))) % len(pool) if len(pool) > 1 else ia
    around = bool(g.random() < AROUND_SHARE)
    w = 0.0 if around else _r(g.random())
    A, B = pool[ia], pool[ib]
    rec.update(a=A.name, b=B.name, weight=w, mode="around" if around else "between")
    return _Draw(st, vary, A, B, w, rec)


def _pick_discrete(dr: _Draw) -> dict[str, Any]:
    """The species table's head: stem levels, crown and leaf shape, name and provenance."""
    A, B, w = dr.a, dr.b, dr.w
    levels = dr.pick("levels", A.levels, B.levels)
    shape = dr.pick("shape", A.shape, B.shape, tuple(range(CROWN_SHAPES)), ANY_SHAPE)
    leaf_shape = dr.pick("leaf_shape", A.leaf_shape, B.leaf_shape, LEAF_SHAPES, ANY_LEAF_SHAPE)
    return {"name": SAMPLED, "levels": levels, "shape": shape, "leaf_shape": leaf_shape,
            "description": f"sampled: {A.name} x {_r(1 - w)} + {B.name} x {w}",
            "source": "sim_sources.sampling"}


def _blend_tree_params(dr: _Draw, d: dict, params: dict) -> None:
    """Tree-wide numbers: ``scale``/``scale_v`` blended only, the rest blended and moved."""
    A, B = dr.a, dr.b
    for key in ("scale", "scale_v"):
        d[key] = _r(dr.blend(getattr(A, key), getattr(B, key)))
    for key, spread in TREE_SPREADS.items():
        a, b = getattr(A, key), getattr(B, key)
        x = dr.blend(a, b)
        d[key] = _move(x, spread, dr.st.uniform(key), dr.vary)
        params[key] = {"a": a, "b": b, "blend": _r(x), "value": d[key]}


def _weeping_habit(dr: _Draw, share: float, d: dict, params: dict) -> bool:
    """Whether this tree weeps (a draw of its own, so every other draw stays as it was); if so, its
    ``attraction_up`` is drawn in ``WEEPING_ATTRACTION`` instead of around its presets'."""
    r = dr.st.rng("habit/weeping")
    u_on, u_value = r.random(), r.random()
    weeps = bool(u_on < share * min(dr.vary, 1.0))
    if weeps:
        lo, hi = WEEPING_ATTRACTION
        d["attraction_up"] = params["attraction_up"]["value"] = _r(lo + (hi - lo) * u_value)
    dr.rec["habit"] = {"weeping": weeps, "share": share}
    return weeps


def _aligned(sp: Species, key: str, i: int, n_levels: int):
    j = role_index(i, n_levels, sp.levels)
    return None if j is None else sp.level(key, j)


def _level_spread(key: str, i: int, levels: int, x: float) -> Spread:
    """The spread of entry ``i``: twig and leaf forks kept small, ``down_angle_v`` keeping its sign."""
    s = LEVEL_SPREADS[key]
    if key == "seg_splits" and i >= levels - 1:
        s = Spread(s.kind, s.amount, s.lo, TWIG_SEG_SPLITS_MAX)
    if key == "down_angle_v":  # the sign picks the mode: jitter keeps it
        s = Spread(s.kind, s.amount, *((s.lo, 0.0) if x < 0 else (0.0, s.hi)))
    return s


def _level_row(dr: _Draw, key: str, levels: int) -> tuple[list, dict[str, list]]:
    """One per-level key's entries (trunk ... leaf orientation) and their record row."""
    A, B, w = dr.a, dr.b, dr.w
    us = dr.st.uniform(f"level/{key}", MAX_ENTRIES)
    signs = dr.st.rng(f"level/{key}/sign").random(MAX_ENTRIES) if key == "rotate" else None
    row: dict[str, list] = {"a": [], "b": [], "blend": [], "value": []}
    out = []
    for i in range(levels + 1):
        a, b = _aligned(A, key, i, levels), _aligned(B, key, i, levels)
        if key == "rotate":
            # the magnitude blends; the sign (spiral vs alternating) is one preset's
            ma, mb = (abs(a) if a is not None else None), (abs(b) if b is not None else None)
            x = dr.blend_aligned(ma, mb)
            neg_a, neg_b = (a is not None and a < 0), (b is not None and b < 0)
            neg = neg_a if b is None else neg_b if a is None else (neg_a if signs[i] < 1 - w else neg_b)
        else:
            x = dr.blend_aligned(a, b)
        if key == "branches" and i == 0:
            v = 1
        elif key == "curve_back" and x == 0:
            v = 0.0
        else:
            v = _move(x, _level_spread(key, i, levels, x), float(us[i]), dr.vary)
        if key == "rotate" and neg:
            v = -v
        for k, val in (("a", a), ("b", b), ("blend", _r(x)), ("value", v)):
            row[k].append(val)
        out.append(v)
    return out, row


def _match_levels(dr: _Draw, levels: int, d: dict, params: dict) -> None:
    """Every per-level key, its entries matched by role across the two presets."""
    for key in PER_LEVEL:
        d[key], params[key] = _level_row(dr, key, levels)


def _sim_row(dr: _Draw, key: str, levels: int) -> list:
    """(blend, a, b) of a per-stem-level [sim] list, entries matched by role like the W&P ones."""
    def aligned_sim(sp: Species, i: int):
        j = role_index(i, levels, sp.levels)
        if j is None:
            return None
        seq = getattr(sp.sim, key)
        return seq[min(j, len(seq) - 1)]

    vals = []
    for i in range(levels):
        a, b = aligned_sim(dr.a, i), aligned_sim(dr.b, i)
        vals.append((dr.blend_aligned(a, b), a, b))
    return vals


def _sim_settings(dr: _Draw, levels: int, params: dict) -> dict[str, Any]:
    """[sim]: per-stem-level lists aligned like the Weber & Penn ones, scalars blended (no colours)."""
    A, B, st, vary = dr.a, dr.b, dr.st, dr.vary
    sim: dict[str, Any] = {"color_jitter": 0.0}
    for key in ("sides", "max_segments"):
        sim[key] = [max(3 if key == "sides" else 1, int(round(x))) for x, _, _ in _sim_row(dr, key, levels)]
    us = st.uniform("sim/radius_scale", MAX_ENTRIES)
    rows = _sim_row(dr, "radius_scale", levels)
    sim["radius_scale"] = [_move(x, SIM_SPREADS["radius_scale"], float(us[i]), vary) for i, (x, _, _) in enumerate(rows)]
    params["sim.radius_scale"] = {"a": [a for _, a, _ in rows], "b": [b for _, _, b in rows],
                                  "blend": [_r(x) for x, _, _ in rows], "value": sim["radius_scale"]}
    for key in ("leaf_factor", "leaf_count_factor"):
        a, b = getattr(A.sim, key), getattr(B.sim, key)
        x = dr.blend(a, b)
        sim[key] = _move(x, SIM_SPREADS[key], st.uniform(f"sim/{key}"), vary)
        params[f"sim.{key}"] = {"a": a, "b": b, "blend": _r(x), "value": sim[key]}
    sim["min_radius"] = _r(dr.blend(A.sim.min_radius, B.sim.min_radius))
    lo, hi = (dr.blend(x, y) for x, y in zip(A.sim.height, B.sim.height))
    u = st.uniform("sim/height")
    hs = SIM_SPREADS["height"]
    shift = hs.amount * vary * u
    sim["height"] = [_r(min(max(lo + shift, hs.lo), hs.hi)), _r(min(max(hi + shift, hs.lo), hs.hi))]
    params["sim.height"] = {"a": list(A.sim.height), "b": list(B.sim.height), "blend": [_r(lo), _r(hi)],
                            "value": sim["height"]}
    return sim


def _sample_colors(dr: _Draw) -> dict[str, Any]:
    """Bark, leaf and ground colours: the presets' blend mixed towards a palette colour."""
    A, B, w = dr.a, dr.b, dr.w
    colors: dict[str, Any] = {}
    for key, base in (("bark", _lerp3(A.sim.bark_color, B.sim.bark_color, w)),
                      ("leaf", _lerp3(A.sim.leaf_color, B.sim.leaf_color, w)),
                      ("ground", GROUND_COLOR)):
        r = dr.st.rng(f"color/{key}")
        palette = _hsv_color(r, PALETTES[key])
        m = _r(float(r.random()) * min(dr.vary, 1.0))
        colors[key] = {"preset": list(base), "palette": list(palette), "mix": m,
                       "value": list(_lerp3(base, palette, m))}
    return colors


def _apply_stem_budget(dr: _Draw, d: dict, params: dict, instance: int) -> tuple[Species, dict]:
    """The species, its branch counts and leaf count factor scaled down where the drawn tree would
    grow more stems or leaves than ``BUDGET_SLACK`` x the larger of its presets; and the budget record."""
    levels, sim = d["levels"], d["sim"]
    sp = species_from_dict(d, f"sampled tree {instance}")
    (sa, la), (sb, lb) = stem_estimate(dr.a), stem_estimate(dr.b)
    stems, leaves = stem_estimate(sp)
    cap_s, cap_l = BUDGET_SLACK * max(sa, sb), BUDGET_SLACK * max(la, lb)
    budget = {"stems": {"a": _r(sa), "b": _r(sb), "drawn": _r(stems), "cap": _r(cap_s), "scale": 1.0},
              "leaves": {"a": _r(la), "b": _r(lb), "drawn": _r(leaves), "cap": _r(cap_l), "scale": 1.0}}
    if stems > cap_s and levels > 1:
        f = (cap_s / stems) ** (1.0 / (levels - 1))
        d["branches"] = [d["branches"][0]] + [max(1, int(round(n * f))) for n in d["branches"][1:]]
        budget["stems"]["scale"] = _r(f)
        params["branches"]["value"] = d["branches"]
        sp = species_from_dict(d, f"sampled tree {instance}")
        leaves = stem_estimate(sp)[1]
    if leaves > cap_l:
        f = cap_l / leaves
        sim["leaf_count_factor"] = _r(max(sim["leaf_count_factor"] * f, 1e-3))
        budget["leaves"]["scale"] = _r(f)
        params["sim.leaf_count_factor"]["value"] = sim["leaf_count_factor"]
        sp = species_from_dict(d, f"sampled tree {instance}")
    return sp, budget


def sample_tree(cfg: Sampling, seed: int, instance: int) -> SampledTree:
    """The species, look and draw record of sampled tree ``instance`` of dataset ``seed``."""
    pool = cfg.presets()
    vary = float(cfg.vary)
    draw_seed = instance_seed(seed, f"{SAMPLED}/parameters", instance)
    st = _Streams(draw_seed)
    rec: dict[str, Any] = {"pool": [p.name for p in pool], "vary": vary, "draw_seed": draw_seed}
    dr = _choose_presets(pool, st, vary, rec)
    d = _pick_discrete(dr)
    params: dict[str, Any] = {}
    rec["params"] = params
    _blend_tree_params(dr, d, params)
    if cfg.weeping:
        _weeping_habit(dr, cfg.weeping, d, params)
    _match_levels(dr, d["levels"], d, params)
    sim = _sim_settings(dr, d["levels"], params)
    colors = _sample_colors(dr)
    rec["colors"] = colors
    sim["bark_color"] = colors["bark"]["value"]
    sim["leaf_color"] = colors["leaf"]["value"]
    d["sim"] = sim
    sp, rec["budget"] = _apply_stem_budget(dr, d, params, instance)
    look, rec["look"] = sample_look(st, vary, colors["ground"]["value"])
    rec["species"] = species_dict(sp)
    return SampledTree(sp, look, rec)


def sample_look(st: _Streams, vary: float, ground_color) -> tuple[SceneLook, dict]:
    """Sun, sky and clouds of one tree (the ground colour comes with the other colours)."""
    val = {}
    for key, r in LOOK_RANGES.items():
        val[key] = _r(min(max(r.centre + r.half * vary * st.uniform(f"look/{key}"), r.lo), r.hi))
    val["sun_azimuth_deg"] = _r(180.0 + 180.0 * st.uniform("look/sun_azimuth_deg"))
    k = val["sun_warmth"]
    sun_color = _lerp3((1.0, 1.0, 1.0), WARM_SUN if k >= 0 else COOL_SUN, abs(k))
    haze, bright = val["sky_haze"], val["sky_brightness"]
    zenith, horizon = (tuple(_r(min(c * bright, 1.0)) for c in _lerp3(clear, hazy, haze))
                       for clear, hazy in zip(CLEAR_SKY, HAZY_SKY))
    lighting = Lighting(sun_elevation_deg=val["sun_elevation_deg"], sun_azimuth_deg=val["sun_azimuth_deg"],
                        sun_intensity=val["sun_intensity"], ambient=val["ambient"], sun_color=sun_color)
    sky = Sky(zenith=zenith, horizon=horizon, cloud_threshold=val["cloud_threshold"],
              cloud_opacity=val["cloud_opacity"])
    ground = tuple(float(c) for c in ground_color)
    rec = {"draws": val, "sun_color": list(sun_color), "sky_zenith": list(zenith), "sky_horizon": list(horizon),
           "ground_color": list(ground)}
    return SceneLook(lighting, ground, sky), rec


def support(cfg: Sampling) -> dict[str, tuple[float, float]]:
    """The range each tree-wide numeric parameter can take in sampled trees (the pool's span widened
    by the spread at its ends, clipped): to check that a species is inside the training distribution."""
    pool = cfg.presets()
    out = {}
    for key, s in TREE_SPREADS.items():
        vals = [getattr(p, key) for p in pool]
        lo, hi = min(vals), max(vals)
        if s.kind == "abs":
            lo, hi = lo - s.amount * cfg.vary, hi + s.amount * cfg.vary
        else:
            lo, hi = lo * math.exp(-s.amount * cfg.vary), hi * math.exp(s.amount * cfg.vary)
        out[key] = (max(lo, s.lo), min(hi, s.hi))
    if cfg.weeping and cfg.vary:
        lo, hi = out["attraction_up"]
        out["attraction_up"] = (min(lo, WEEPING_ATTRACTION[0]), max(hi, WEEPING_ATTRACTION[1]))
    return out
