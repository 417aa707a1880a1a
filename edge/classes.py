"""The class tables: the paper's 6 classes and its 4-class (wood/leaf) clustering.

Label images hold these ids as uint8; VOID (255) marks pixels without ground truth and
is ignored by losses and metrics.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

VOID = 255


@dataclass(frozen=True)
class ClassTable:
    name: str
    version: int
    names: tuple[str, ...]
    palette: tuple[tuple[int, int, int], ...]  # RGB per id

    @property
    def id(self) -> str:
        return f"{self.name}/v{self.version}"

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"class '{name}' not in table {self.id} ({', '.join(self.names)})") from None

    def to_dict(self) -> dict:
        return {"name": self.name, "version": self.version, "names": list(self.names),
                "palette": [list(c) for c in self.palette], "void": VOID}

    def colorize(self, labels: np.ndarray) -> np.ndarray:
        """RGB image of a label map (void is black)."""
        lut = np.zeros((256, 3), np.uint8)
        lut[: len(self.palette)] = np.asarray(self.palette, np.uint8)
        return np.take(lut, labels, axis=0)  # 4x faster than lut[labels] for a 2-D label map


SIX = ClassTable(
    name="tree6",
    version=1,
    names=("ground", "sky", "trunk", "branch", "twig", "leaf"),
    palette=((139, 119, 101), (135, 206, 235), (101, 67, 33), (205, 133, 63), (255, 215, 0), (34, 139, 34)),
)

FOUR = ClassTable(
    name="tree4",
    version=1,
    names=("ground", "sky", "wood", "leaf"),
    palette=((139, 119, 101), (135, 206, 235), (101, 67, 33), (34, 139, 34)),
)

TABLES = {t.name: t for t in (SIX, FOUR)}

# trunk, branch, twig -> wood; ground, sky, leaf keep their meaning
_SIX_TO_FOUR = np.full(256, VOID, np.uint8)
_SIX_TO_FOUR[[0, 1, 2, 3, 4, 5]] = [0, 1, 2, 2, 2, 3]


def six_to_four(labels: np.ndarray) -> np.ndarray:
    return _SIX_TO_FOUR[labels]


def table_from_dict(d: dict) -> ClassTable:
    return ClassTable(name=str(d["name"]), version=int(d["version"]), names=tuple(d["names"]),
                      palette=tuple(tuple(int(x) for x in c) for c in d["palette"]))
