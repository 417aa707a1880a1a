"""A scene instance: one tree of a species on a textured ground under a sky and a sun.

Everything random about an instance (tree shape, bark and leaf colour, sun elevation and
azimuth, light levels, ground colour) comes from one seed, so a (species, instance, seed)
triple always builds the same scene. No wind, flowers or fruit (as in the paper).
"""
from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass

import numpy as np

from .mesh import Mesh, tree_mesh
from .render import Lighting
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
            "sun": {k: round(v, 4) for k, v in asdict(self.lighting).items()},
        }


def build_scene(species: Species, instance: int, seed: int, sun: SunLimits = SunLimits()) -> SceneInstance:
    s = instance_seed(seed, species.name, instance)
    rng = np.random.default_rng(s ^ 0x5EED)
    lighting = Lighting(
        sun_elevation_deg=float(rng.uniform(*sun.elevation_deg)),
        sun_azimuth_deg=float(rng.uniform(*sun.azimuth_deg)),
        sun_intensity=float(rng.uniform(*sun.intensity)),
        ambient=float(rng.uniform(*sun.ambient)),
    )
    ground = tuple(float(c) for c in np.array([0.25, 0.33, 0.12]) * rng.uniform(0.8, 1.2, 3))
    tree = generate(species, s)
    return SceneInstance(species, instance, s, tree, tree_mesh(tree, species), lighting, ground)
