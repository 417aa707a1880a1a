"""A scene instance: one tree of a species on a textured ground under a sky and a sun.

Everything random about an instance (tree shape, bark and leaf colour, sun elevation and
azimuth, light levels, ground colour) comes from one seed, so a (species, instance, seed)
triple always builds the same scene. A sampled tree (sim_sources.sampling) brings its own
look instead (sun colour, sky and ground drawn with its parameters). No wind, flowers or
fruit (as in the paper).
"""
from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass

import numpy as np

from .mesh import Mesh, tree_mesh
from .render import Lighting, Sky
from .species import Species
from .tree import Tree, generate


@dataclass(frozen=True)
class SunLimits:
    elevation_deg: tuple[float, float] = (25.0, 70.0)
    azimuth_deg: tuple[float, float] = (0.0, 360.0)
    intensity: tuple[float, float] = (0.85, 1.15)
    ambient: tuple[float, float] = (0.35, 0.55)


def instance_seed(seed: int, species: str, instance: int) -> int:
    """A stable 63-bit seed per (dataset seed, species, instance), independent of Python's hash()."""
    h = hashlib.sha256(f"{seed}/{species}/{instance}".encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


@dataclass
class SceneInstance:
    species: Species
    instance: int
    seed: int
    tree: Tree
    mesh: Mesh
    lighting: Lighting
    ground_color: tuple[float, float, float]
    sky: Sky = Sky()

    def describe(self) -> dict:
        return {
            "species": self.species.name,
            "instance": self.instance,
            "instance_seed": self.seed,
            "tree_height_m": round(self.tree.height, 4),
            "stems_per_level": self.tree.stats["stems_per_level"],
            "leaves": self.tree.leaves.count,
            "triangles": self.mesh.triangles,
            "bark_color": [round(c, 4) for c in self.tree.bark_color],
            "leaf_color": [round(c, 4) for c in self.tree.leaf_color],
            "ground_color": [round(c, 4) for c in self.ground_color],
            "sun": _rounded(asdict(self.lighting)),
            "sky": _rounded(asdict(self.sky)),
        }


@dataclass(frozen=True)
class SceneLook:
    """What a scene shows around its tree: the light, the ground's tint and the sky."""

    lighting: Lighting
    ground_color: tuple[float, float, float]
    sky: Sky = Sky()


def _rounded(d: dict) -> dict:
    return {k: [round(x, 4) for x in v] if isinstance(v, (tuple, list)) else round(v, 4) for k, v in d.items()}


def build_scene(species: Species, instance: int, seed: int, sun: SunLimits = SunLimits(),
                look: SceneLook | None = None) -> SceneInstance:
    """The scene of one tree; ``look`` (a sampled tree's) replaces the drawn sun and ground."""
    s = instance_seed(seed, species.name, instance)
    if look is None:
        look = default_look(s, sun)
    tree = generate(species, s)
    return SceneInstance(species, instance, s, tree, tree_mesh(tree, species), look.lighting, look.ground_color,
                         look.sky)


def default_look(s: int, sun: SunLimits = SunLimits()) -> SceneLook:
    """A preset tree's look: white sun in ``sun``'s ranges, the default sky, grass tinted +-20 %."""
    rng = np.random.default_rng(s ^ 0x5EED)
    lighting = Lighting(
        sun_elevation_deg=float(rng.uniform(*sun.elevation_deg)),
        sun_azimuth_deg=float(rng.uniform(*sun.azimuth_deg)),
        sun_intensity=float(rng.uniform(*sun.intensity)),
        ambient=float(rng.uniform(*sun.ambient)),
    )
    ground = tuple(float(c) for c in np.array([0.25, 0.33, 0.12]) * rng.uniform(0.8, 1.2, 3))
    return SceneLook(lighting, ground)
