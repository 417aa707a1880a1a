"""Weber & Penn (1995) recursive stems: trunk, branch levels, twigs and leaves, as numpy data.

Written from the paper's description ("Creation and rendering of realistic trees", SIGGRAPH 95):
each stem is a chain of ``curve_res`` straight segments whose direction turns by ``curve`` /
``curve_back`` (+- ``curve_v``) per segment, bends towards (or away from) the sky by
``attraction_up``, and may fork (``base_splits``, ``seg_splits``, ``split_angle``). Children grow
from the parent above its bare base, turned about it by ``rotate`` (phyllotaxis) and tilted by
``down_angle``; level-1 length follows the crown ``shape``; radii follow ``ratio`` and
``ratio_power``. Leaves hang on the last stem level.

World frame: z up, the trunk base at the origin, ground at z = 0. No GL here: the mesh is built
by :mod:`sim_sources.mesh`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from edge.classes import SIX

from .species import LEAF_SHAPES, Species

TRUNK, BRANCH, TWIG, LEAF = (SIX.index(n) for n in ("trunk", "branch", "twig", "leaf"))
#: stems and leaves are kept this far (m) above the ground
GROUND_CLEARANCE = 0.15


def shape_ratio(shape: int, r: float) -> float:
    """Weber & Penn's ShapeRatio: relative length of level-1 branches at relative position r."""
    r = min(max(r, 0.0), 1.0)
    if shape == 0:
        return 0.2 + 0.8 * r
    if shape == 1:
        return 0.2 + 0.8 * math.sin(math.pi * r)
    if shape == 2:
        return 0.2 + 0.8 * math.sin(0.5 * math.pi * r)
    if shape == 3:
        return 1.0
    if shape == 4:
        return 0.5 + 0.5 * r
    if shape == 5:
        return r / 0.7 if r <= 0.7 else (1.0 - r) / 0.3
    if shape == 6:
        return 1.0 - 0.8 * r
    if shape == 7:
        return 0.5 + 0.5 * r / 0.7 if r <= 0.7 else 0.5 + 0.5 * (1.0 - r) / 0.3
    return 1.0  # 8 (envelope/pruning) is not modelled: full length


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of (..., 3) arrays: the same products and differences, so the same bits, without
    np.cross's per-call axis handling, which cost a third of a tree's generation (thousands of
    calls on a few vectors each)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), np.result_type(a, b))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def rot_axis(axis: np.ndarray, a: float) -> np.ndarray:
    """Rotation by ``a`` about unit ``axis`` (Rodrigues)."""
    x, y, z = axis
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * (k @ k)


@dataclass
class Stem:
    level: int
    label: int
    points: np.ndarray  # (n+1, 3)
    radii: np.ndarray  # (n+1,)
    frames: np.ndarray  # (n, 3, 3): columns x, y, z (z = segment direction)
    is_trunk: bool = False


@dataclass
class Leaves:
    base: np.ndarray  # (N, 3) attachment point
    along: np.ndarray  # (N, 3) unit, from base to tip
    across: np.ndarray  # (N, 3) unit, the leaf's width direction
    length: np.ndarray  # (N,)
    width: np.ndarray  # (N,)
    tint: np.ndarray  # (N,) per-leaf brightness factor

    @property
    def count(self) -> int:
        return int(self.base.shape[0])


@dataclass
class Tree:
    species: str
    seed: int
    height: float
    stems: list[Stem]
    leaves: Leaves
    bark_color: tuple[float, float, float]
    leaf_color: tuple[float, float, float]
    leaf_shape: int
    stats: dict = field(default_factory=dict)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lv = self.leaves
        pts = np.concatenate([s.points for s in self.stems] + [lv.base, lv.base + lv.along * lv.length[:, None]])
        return pts.min(axis=0), pts.max(axis=0)


@dataclass
class _StemPlan:
    """What a stem needs to grow: where, which way, how long and thick, and its parent."""

    level: int
    start: np.ndarray
    frame: np.ndarray
    length: float  # full length of the stem this is (a clone continues its parent's)
    radius: float  # radius at the stem base
    offset: float  # position along the parent (m)
    parent_length: float
    seg_from: int = 0  # clones start at this segment
    is_clone: bool = False
    child_share: float = 1.0


class _Grower:
    def __init__(self, sp: Species, seed: int) -> None:
        self.sp = sp
        self.rng = np.random.default_rng(seed)
        self.stems: list[Stem] = []
        self.leaf_parts: list[tuple[np.ndarray, ...]] = []
        self.split_err = [0.0] * 5
        self.max_stems = 60000  # a guard against parameter files that explode

    def uni(self, v: float) -> float:
        """A uniform draw in [-v, v] (Weber & Penn's '+-')."""
        return float(self.rng.uniform(-1.0, 1.0)) * v

    def label(self, level: int) -> int:
        last = self.sp.levels - 1
        if level == 0:
            return TRUNK
        return TWIG if level >= last else BRANCH

    def grow_tree(self, scale: float) -> None:
        sp = self.sp
        length = (sp.level("length", 0) + self.uni(sp.level("length_v", 0))) * scale
        radius = length * sp.ratio
        self.trunk_length = length
        self.base_length = sp.base_size * length
        frame = rot_z(self.rng.uniform(0, 2 * math.pi))
        self.grow(_StemPlan(0, np.zeros(3), frame, length, radius, 0.0, length))

    def radius_at(self, plan: _StemPlan, z: float) -> float:
        taper = min(max(self.sp.level("taper", plan.level), 0.0), 1.0)
        return plan.radius * (1.0 - taper * z) + 1e-4

    def grow(self, plan: _StemPlan) -> None:
        if len(self.stems) >= self.max_stems:
            return
        sp, L = self.sp, plan.level
        res = int(sp.level("curve_res", L))
        seg_len = plan.length / res
        curve, back, cv = (math.radians(sp.level(k, L)) for k in ("curve", "curve_back", "curve_v"))
        R = plan.frame.copy()
        p = plan.start.copy()
        pts, radii, frames = [p.copy()], [self.radius_at(plan, plan.seg_from / res)], []
        for i in range(plan.seg_from, res):
            if i > plan.seg_from or not plan.is_clone:
                if back == 0:
                    a = curve / res
                else:
                    a = (curve if i < res / 2 else back) / max(res / 2, 1)
                a += self.uni(cv) / res
                R = R @ rot_x(a)
                if L >= 2 and sp.attraction_up != 0:
                    R = self._tropism(R, sp.attraction_up / res)
            splits = 0 if (plan.is_clone and i == plan.seg_from) else self._splits(L, i, res)
            if splits:
                R = self._fork(plan, R, p, i, res, splits)
            p = p + R[:, 2] * seg_len
            pts.append(p.copy())
            radii.append(self.radius_at(plan, (i + 1) / res))
            frames.append(R.copy())
        stem = Stem(L, self.label(L), np.array(pts), np.array(radii), np.array(frames), is_trunk=(L == 0))
        self.stems.append(stem)
        seg0 = plan.seg_from
        if L + 1 < sp.levels:
            self._children(plan, stem, seg0, res)
        elif sp.leaves != 0:
            self._leaves(plan, stem, seg0, res)

    def _tropism(self, R: np.ndarray, strength: float) -> np.ndarray:
        z = R[:, 2]
        up = np.array([0.0, 0.0, 1.0])
        decl = math.acos(min(max(z[2], -1.0), 1.0))
        axis = cross3(z, up)
        n = np.linalg.norm(axis)
        if n < 1e-9:
            return R
        a = strength * decl
        a = min(a, decl) if a > 0 else max(a, -(math.pi - decl))
        return rot_axis(axis / n, a) @ R

    def _splits(self, L: int, i: int, res: int) -> int:
        sp = self.sp
        if L == 0 and i == max(1, int(sp.base_size * res)) and sp.base_splits > 0:
            return sp.base_splits
        if i == 0:
            return 0
        v = sp.level("seg_splits", L) + self.split_err[L]
        n = int(round(v))
        self.split_err[L] = v - n
        return max(n, 0)

    def _fork(self, plan: _StemPlan, R: np.ndarray, p: np.ndarray, i: int, res: int, n: int) -> np.ndarray:
        """Split the stem at segment i into n+1 stems; return the frame the original continues with."""
        sp, L = self.sp, plan.level
        ang = math.radians(sp.level("split_angle", L) + self.uni(sp.level("split_angle_v", L)))
        if ang <= 0:
            return R
        phase = self.rng.uniform(0, 2 * math.pi)
        # the n+1 stems share the children the stem would have had (Weber & Penn clones)
        plan.child_share /= n + 1
        out = R
        for k in range(n + 1):
            az = phase + 2 * math.pi * k / (n + 1)
            Rk = R @ rot_z(az) @ rot_x(ang) @ rot_z(-az)
            if k == 0:
                out = Rk
                continue
            clone = _StemPlan(L, p.copy(), Rk, plan.length, plan.radius, plan.offset, plan.parent_length,
                              seg_from=i, is_clone=True, child_share=plan.child_share)
            self.grow(clone)
        return out

    def _frame_at(self, stem: Stem, t: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Point, frame and radius at fraction t of the stem's drawn polyline."""
        n = stem.frames.shape[0]
        x = min(max(t, 0.0), 1.0) * n
        j = min(int(x), n - 1)
        f = x - j
        pnt = stem.points[j] * (1 - f) + stem.points[j + 1] * f
        rad = stem.radii[j] * (1 - f) + stem.radii[j + 1] * f
        return pnt, stem.frames[j], rad

    def _child_positions(self, plan: _StemPlan, stem: Stem, seg0: int, res: int, count: float, lo: float):
        """Offsets (metres along the full stem) of ``count`` children between ``lo`` and the tip."""
        start = seg0 / res * plan.length
        lo = max(lo, start)
        n = int(count) + (1 if self.rng.random() < count - int(count) else 0)
        if n <= 0 or plan.length - lo <= 1e-6:
            return np.zeros(0)
        return lo + (plan.length - lo) * (np.arange(n) + self.rng.uniform(0.2, 0.8, n)) / n

    def _children(self, plan: _StemPlan, stem: Stem, seg0: int, res: int) -> None:
        sp, L = self.sp, plan.level
        C = L + 1
        nb = sp.level("branches", C)
        if L == 0:
            count = nb * plan.child_share * (1 - seg0 / res)
            lo = self.base_length
        elif L == 1:
            lmax = sp.level("length", L) + sp.level("length_v", L)
            count = nb * plan.child_share * (0.2 + 0.8 * (plan.length / plan.parent_length) / max(lmax, 1e-6))
            lo = 0.0
        else:
            count = nb * plan.child_share * (1.0 - 0.5 * plan.offset / plan.parent_length)
            lo = 0.0
        offsets = self._child_positions(plan, stem, seg0, res, count * (1 - seg0 / res) if L > 0 else count, lo)
        rot = self.rng.uniform(0, 2 * math.pi)
        side = 1.0
        start = seg0 / res * plan.length
        span = plan.length - start
        for off in offsets:
            t = (off - start) / span
            pnt, F, r_here = self._frame_at(stem, t)
            if C == 1:
                denom = max(plan.length - self.base_length, 1e-6)
                length = plan.length * (sp.level("length", C) + self.uni(sp.level("length_v", C))) * \
                    shape_ratio(sp.shape, (plan.length - off) / denom)
            else:
                length = (sp.level("length", C) + self.uni(sp.level("length_v", C))) * (plan.length - 0.6 * off)
            if length <= 1e-3:
                continue
            radius = min(plan.radius * (length / plan.length) ** sp.ratio_power, r_here)
            rv = sp.level("rotate", C)
            if rv >= 0:
                rot += math.radians(rv + self.uni(sp.level("rotate_v", C)))
            else:
                side = -side
                rot += side * math.radians(180 + rv + self.uni(sp.level("rotate_v", C)))
            down = self._down_angle(C, plan, off)
            frame = F @ rot_z(rot) @ rot_x(down)
            self.grow(_StemPlan(C, pnt, frame, length, max(radius, 1e-4), off, plan.length))

    def _down_angle(self, C: int, plan: _StemPlan, off: float) -> float:
        sp = self.sp
        d, dv = sp.level("down_angle", C), sp.level("down_angle_v", C)
        if dv >= 0:
            return math.radians(d + self.uni(dv))
        base = self.base_length if C == 1 else 0.0
        r = (plan.length - off) / max(plan.length - base, 1e-6)
        return math.radians(d + dv * (1 - 2 * shape_ratio(0, r)))

    def _leaves(self, plan: _StemPlan, stem: Stem, seg0: int, res: int) -> None:
        sp = self.sp
        C = plan.level + 1
        count = abs(sp.leaves) * sp.sim.leaf_count_factor * plan.child_share * \
            shape_ratio(4, plan.offset / max(plan.parent_length, 1e-6))
        count *= (1 - seg0 / res)
        offsets = self._child_positions(plan, stem, seg0, res, count, 0.0)
        n = offsets.size
        if n == 0:
            return
        start = seg0 / res * plan.length
        span = plan.length - start
        ts = np.clip((offsets - start) / span, 0, 1)
        nseg = stem.frames.shape[0]
        x = ts * nseg
        j = np.minimum(x.astype(int), nseg - 1)
        f = (x - j)[:, None]
        base = stem.points[j] * (1 - f) + stem.points[j + 1] * f
        F = stem.frames[j]  # (n, 3, 3)
        rv = math.radians(sp.level("rotate", C))
        rot = np.cumsum(np.full(n, abs(rv)) + np.radians(self.rng.uniform(-1, 1, n) * sp.level("rotate_v", C)))
        if rv < 0:
            rot = np.where(np.arange(n) % 2 == 0, rot, -rot)
        down = np.radians(sp.level("down_angle", C) + self.rng.uniform(-1, 1, n) * abs(sp.level("down_angle_v", C)))
        # leaf direction: parent frame turned by rot about its z, then tilted by down about x
        cr, sr, cd, sd = np.cos(rot), np.sin(rot), np.cos(down), np.sin(down)
        x_loc = np.stack([cr, sr, np.zeros(n)], axis=1)
        y_loc = np.stack([-sr * cd, cr * cd, np.full(n, 0.0) + sd], axis=1)
        z_loc = np.stack([sr * sd, -cr * sd, cd], axis=1)
        along = np.einsum("nij,nj->ni", F, z_loc)
        across = np.einsum("nij,nj->ni", F, x_loc)
        normal = np.einsum("nij,nj->ni", F, y_loc)
        # leaf_bend turns the blade about its own axis so that its face looks up
        up = np.array([0.0, 0.0, 1.0])
        up_p = up - along * (along @ up)[:, None]
        ok = np.linalg.norm(up_p, axis=1) > 1e-6
        ang = np.arctan2(np.einsum("ni,ni->n", cross3(normal, up_p), along), np.einsum("ni,ni->n", normal, up_p))
        ang = np.where(ok, ang * sp.leaf_bend, 0.0)
        c, s = np.cos(ang)[:, None], np.sin(ang)[:, None]
        across = across * c + cross3(along, across) * s + along * (along * across).sum(1, keepdims=True) * (1 - c)
        size = sp.leaf_scale * sp.sim.leaf_factor * np.exp(self.rng.normal(0, 0.12, n))
        tint = self.rng.uniform(0.8, 1.15, n)
        self.leaf_parts.append((base, along, across, size, size * sp.leaf_scale_x, tint))


def generate(sp: Species, seed: int) -> Tree:
    """One instance of species ``sp``; the same (species, seed) always gives the same tree."""
    g = _Grower(sp, seed)
    height = float(g.rng.uniform(*sp.sim.height))
    # colours of this instance, drawn before the stems so they do not depend on the stem count
    j = sp.sim.color_jitter
    bark = tuple(float(np.clip(c * (1 + g.rng.uniform(-j, j)), 0, 1)) for c in sp.sim.bark_color)
    leaf = tuple(float(np.clip(c * (1 + g.rng.uniform(-j, j)), 0, 1)) for c in sp.sim.leaf_color)
    g.grow_tree(scale=1.0)
    top = max(float(s.points[:, 2].max()) for s in g.stems)
    parts = list(zip(*g.leaf_parts)) if g.leaf_parts else [np.zeros((0, 3))] * 3 + [np.zeros(0)] * 3
    base = np.concatenate(parts[0]) if g.leaf_parts else np.zeros((0, 3))
    along = np.concatenate(parts[1]) if g.leaf_parts else np.zeros((0, 3))
    # scale the stems to the drawn height; leaves keep their metric size
    k = height / max(top, 1e-6)
    stems = []
    for s in g.stems:
        s.points *= k
        rs = sp.sim.radius_scale[min(s.level, len(sp.sim.radius_scale) - 1)]
        s.radii = np.maximum(s.radii * k * rs, sp.sim.min_radius)
        if s.level > 0:
            # hanging stems (willow) end just above the ground instead of growing into it
            low = np.nonzero(s.points[1:, 2] < GROUND_CLEARANCE)[0]
            if low.size:
                n = int(low[0]) + 1
                if n < 1 or s.points[0, 2] < GROUND_CLEARANCE:
                    continue
                s.points, s.radii, s.frames = s.points[: n + 1], s.radii[: n + 1], s.frames[:n]
                s.points[-1] = s.points[-2] + (s.points[-1] - s.points[-2]) * \
                    max(0.0, (s.points[-2, 2] - GROUND_CLEARANCE) / max(s.points[-2, 2] - s.points[-1, 2], 1e-9))
        stems.append(s)
    g.stems = stems
    leaves = Leaves(
        base=base * k,
        along=along,
        across=np.concatenate(parts[2]) if g.leaf_parts else np.zeros((0, 3)),
        length=np.concatenate(parts[3]) if g.leaf_parts else np.zeros(0),
        width=np.concatenate(parts[4]) if g.leaf_parts else np.zeros(0),
        tint=np.concatenate(parts[5]) if g.leaf_parts else np.zeros(0),
    )
    keep = leaves.base[:, 2] > GROUND_CLEARANCE
    if not keep.all():
        leaves = Leaves(*(a[keep] for a in (leaves.base, leaves.along, leaves.across, leaves.length, leaves.width, leaves.tint)))
    tips = leaves.base + leaves.along * leaves.length[:, None]
    height = max(max(float(s.points[:, 2].max()) for s in stems), float(tips[:, 2].max()) if tips.size else 0.0)
    per_level = [sum(1 for s in g.stems if s.level == L) for L in range(sp.levels)]
    return Tree(species=sp.name, seed=seed, height=height, stems=g.stems, leaves=leaves, bark_color=bark,
                leaf_color=leaf, leaf_shape=LEAF_SHAPES.index(sp.leaf_shape),
                stats={"stems_per_level": per_level, "leaves": leaves.count})
