"""Triangle meshes of a generated tree: tubes for stems, alpha-cut quads for leaves.

Pure numpy; the renderer only uploads these arrays. Every vertex carries its class id
(edge.classes), so labels come out of the rasteriser exactly. Leaf quads carry (u, v) in
[0, 1]^2 (v from base to tip); the leaf outline is :func:`leaf_mask`, the same function the
fragment shader evaluates (and that the tests' ray cast evaluates), so an alpha-cut leaf has
one definition.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .tree import LEAF, Tree, cross3

#: material ids (vertex attribute): bark is 0, leaves are 1 + leaf shape index
BARK = 0


@dataclass
class Mesh:
    positions: np.ndarray  # (V, 3) float32, world metres
    normals: np.ndarray  # (V, 3) float32
    uv: np.ndarray  # (V, 2) float32: leaves (across, along) in [0, 1]; bark (angle, length)
    labels: np.ndarray  # (V,) uint8 class id
    material: np.ndarray  # (V,) uint8: 0 bark, 1 + leaf shape
    colors: np.ndarray  # (V, 3) float32 linear RGB
    indices: np.ndarray  # (T, 3) uint32

    @property
    def triangles(self) -> int:
        return int(self.indices.shape[0])


def leaf_mask(u: np.ndarray, v: np.ndarray, shape: int) -> np.ndarray:
    """True inside the leaf outline. u across (0..1, midrib at 0.5), v along (0 base .. 1 tip).

    Shapes (sim_sources.species.LEAF_SHAPES): 0 elliptic, 1 ovate, 2 lanceolate, 3 lobed,
    4 mitten, 5 deltoid, 6 palmate. Half-width w(v) as a fraction of the quad's half-width;
    palmate (maple, plane) is polar instead: five lobes radiating from a point 0.32 up the
    blade, the basal pair smaller, a notch at the petiole. Mirrored in the GLSL of
    sim_sources.render (keep both in step).
    """
    u = np.asarray(u, np.float64)
    v = np.asarray(v, np.float64)
    x = np.abs(2.0 * u - 1.0)
    if shape == 6:
        dy = (v - 0.32) / 0.68
        t = np.arctan2(x, dy) / math.pi  # 0 towards the tip, 1 towards the petiole
        c = np.cos(2.5 * math.pi * t)
        return np.hypot(x, dy) <= (1.0 - 0.95 * t ** 3.2) * (0.4 + 0.6 * c * c)
    s = np.sqrt(np.clip(v * (1.0 - v), 0.0, None)) * 2.0  # 0 at both ends, 1 in the middle
    if shape == 0:
        w = s
    elif shape == 1:
        w = s * (1.25 - 0.5 * v)
    elif shape == 2:
        w = np.sqrt(np.clip(v * (1.0 - v) ** 3, 0.0, None)) * 3.08
    elif shape == 3:
        w = s * (0.72 + 0.28 * np.cos(v * 6.0 * math.pi))
    elif shape == 4:
        w = s * (0.8 + 0.25 * np.cos(v * 3.0 * math.pi + 0.6))
    else:
        w = np.clip((1.0 - v) * 1.25, 0.0, 1.0) * np.clip(v * 5.0, 0.0, 1.0)
    return x <= w


def _tube(points: np.ndarray, radii: np.ndarray, frames: np.ndarray, sides: int, radial=None):
    """Ring vertices and normals for a polyline; ``radial(z_frac, phi)`` scales the radius."""
    n = points.shape[0]
    # ring frames: segment frames, the last point reuses the last segment's
    F = np.concatenate([frames, frames[-1:]], axis=0)
    # average neighbouring frames at inner joints so rings do not pinch
    if n > 2:
        xs = F[:, :, 0].copy()
        xs[1:-1] = F[:-2, :, 0] + F[1:-1, :, 0]
        zs = F[:, :, 2].copy()
        zs[1:-1] = F[:-2, :, 2] + F[1:-1, :, 2]
        zs /= np.linalg.norm(zs, axis=1, keepdims=True)
        xs -= zs * (xs * zs).sum(1, keepdims=True)
        xs /= np.maximum(np.linalg.norm(xs, axis=1, keepdims=True), 1e-12)
        ys = cross3(zs, xs)
    else:
        xs, ys = F[:, :, 0], F[:, :, 1]
    phi = np.linspace(0, 2 * math.pi, sides, endpoint=False)
    c, s = np.cos(phi), np.sin(phi)
    dirs = xs[:, None, :] * c[None, :, None] + ys[:, None, :] * s[None, :, None]  # (n, k, 3)
    r = np.broadcast_to(radii[:, None], (n, sides)).copy()
    if radial is not None:
        zf = np.linspace(0.0, 1.0, n)
        r *= radial(zf[:, None], phi[None, :])
    pos = points[:, None, :] + dirs * r[..., None]
    ring = np.arange(sides)
    a = (np.arange(n - 1)[:, None] * sides + ring[None, :])
    b = (np.arange(n - 1)[:, None] * sides + (ring[None, :] + 1) % sides)
    tri = np.concatenate([np.stack([a, b, a + sides], -1), np.stack([b, b + sides, a + sides], -1)], axis=1)
    return pos.reshape(-1, 3), dirs.reshape(-1, 3), tri.reshape(-1, 3), phi, n


def _subdivide(points, radii, frames, max_len: float):
    """Split long segments (the trunk) so flare and lobes have rings to act on."""
    out_p, out_r, out_f = [points[0]], [radii[0]], []
    for j in range(frames.shape[0]):
        seg = np.linalg.norm(points[j + 1] - points[j])
        m = max(1, int(math.ceil(seg / max_len)))
        for q in range(1, m + 1):
            t = q / m
            out_p.append(points[j] * (1 - t) + points[j + 1] * t)
            out_r.append(radii[j] * (1 - t) + radii[j + 1] * t)
            out_f.append(frames[j])
    return np.array(out_p), np.array(out_r), np.array(out_f)


def _decimate(points, radii, frames, max_seg: int):
    """Keep at most ``max_seg`` segments of a polyline (first and last point stay)."""
    n = frames.shape[0]
    if n <= max_seg:
        return points, radii, frames
    keep = np.unique(np.rint(np.linspace(0, n, max_seg + 1)).astype(int))
    return points[keep], radii[keep], frames[np.minimum(keep[:-1], n - 1)]


def build_mesh(tree: Tree, sides: tuple[int, ...], flare: float = 0.0, lobes: int = 0, lobe_depth: float = 0.0,
               trunk_length: float | None = None, max_segments: tuple[int, ...] = (64, 10, 4, 2)) -> Mesh:
    parts_p, parts_n, parts_uv, parts_l, parts_m, parts_i = [], [], [], [], [], []
    base = 0
    trunk_len = trunk_length or max((float(np.linalg.norm(np.diff(s.points, axis=0), axis=1).sum())
                                     for s in tree.stems if s.is_trunk), default=1.0)
    for stem in tree.stems:
        k = sides[min(stem.level, len(sides) - 1)]
        pts, rad, frm = _decimate(stem.points, stem.radii, stem.frames,
                                  max_segments[min(stem.level, len(max_segments) - 1)])
        radial = None
        if stem.is_trunk:
            pts, rad, frm = _subdivide(pts, rad, frm, max_len=0.15)
            z0 = float(stem.points[0, 2])

            def radial(zf, phi, _p=pts, _z0=z0):
                h = (_p[:, 2:3] - 0.0) / max(trunk_len, 1e-6)  # height fraction above ground
                y = np.clip(1.0 - 8.0 * h, 0.0, None)
                flare_z = flare * (np.power(100.0, y) - 1.0) / 100.0 + 1.0
                lobe = 1.0 + lobe_depth * np.sin(lobes * phi) if lobes else 1.0
                return flare_z * lobe if _z0 < 0.05 else lobe

        pos, nrm, tri, phi, nring = _tube(pts, rad, frm, k, radial)
        length = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        uv = np.stack([np.tile(phi / (2 * math.pi), nring), np.repeat(length, k)], axis=1)
        parts_p.append(pos)
        parts_n.append(nrm)
        parts_uv.append(uv)
        parts_l.append(np.full(pos.shape[0], stem.label, np.uint8))
        parts_m.append(np.full(pos.shape[0], BARK, np.uint8))
        parts_i.append(tri + base)
        base += pos.shape[0]
    n_stem_vertices = base
    lv = tree.leaves
    if lv.count:
        half = (lv.width / 2.0)[:, None] * lv.across
        tip = lv.along * lv.length[:, None]
        corners = np.stack([lv.base - half, lv.base + half, lv.base + half + tip, lv.base - half + tip], axis=1)
        nrm = cross3(lv.across, lv.along)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        quad_uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
        parts_p.append(corners.reshape(-1, 3))
        parts_n.append(np.repeat(nrm, 4, axis=0))
        parts_uv.append(np.tile(quad_uv, (lv.count, 1)))
        parts_l.append(np.full(lv.count * 4, LEAF, np.uint8))
        parts_m.append(np.full(lv.count * 4, 1 + tree.leaf_shape, np.uint8))
        q = base + 4 * np.arange(lv.count)[:, None]
        parts_i.append(np.concatenate([np.stack([q[:, 0], q[:, 0] + 1, q[:, 0] + 2], 1),
                                       np.stack([q[:, 0], q[:, 0] + 2, q[:, 0] + 3], 1)], axis=0))
        base += lv.count * 4
    positions = np.concatenate(parts_p).astype(np.float32)
    colors = np.empty((positions.shape[0], 3), np.float32)
    colors[:n_stem_vertices] = tree.bark_color
    if lv.count:
        colors[n_stem_vertices:] = np.repeat(np.outer(lv.tint, tree.leaf_color), 4, axis=0)
    return Mesh(
        positions=positions,
        normals=np.concatenate(parts_n).astype(np.float32),
        uv=np.concatenate(parts_uv).astype(np.float32),
        labels=np.concatenate(parts_l),
        material=np.concatenate(parts_m),
        colors=colors,
        indices=np.concatenate(parts_i).astype(np.uint32),
    )


def tree_mesh(tree: Tree, species) -> Mesh:
    """The mesh of a generated tree with its species' tube sides, flare and lobes."""
    return build_mesh(tree, species.sim.sides, flare=species.flare, lobes=species.lobes,
                      lobe_depth=species.lobe_depth, trunk_length=tree.height, max_segments=species.sim.max_segments)
