"""Saving received frames: DIR/<stream>/ for one source, DIR/<robot>/<camera>/<stream>/ for several."""
from __future__ import annotations

from pathlib import Path

from ..atomic import atomic_write
from .source import Source


class FrameSaver:
    def __init__(self, save_dir: str | Path | None, many: bool) -> None:
        self.save_dir = Path(save_dir) if save_dir else None
        self.many = many
        self.saved = 0
        self._made_dirs: set[Path] = set()

    def prepare(self) -> None:
        """The folders of a one-source station, made before the first frame."""
        if self.save_dir is not None and not self.many:
            for d in ("labels", "overlay", "masked_depth"):
                (self.save_dir / d).mkdir(parents=True, exist_ok=True)

    def save(self, src: Source, sub: str, name: str, data: bytes) -> None:
        if self.save_dir is None:
            return
        folder = (self.save_dir / src.robot / src.camera if self.many else self.save_dir) / sub
        if folder not in self._made_dirs:
            folder.mkdir(parents=True, exist_ok=True)
            self._made_dirs.add(folder)
        path = folder / name
        k = 1
        while path.exists():
            # an edge that restarted counts seq from 0 again: keep what an earlier frame wrote
            path = folder / f"{Path(name).stem}-{k}{Path(name).suffix}"
            k += 1
        atomic_write(path, data)  # a reader never sees half a file
        self.saved += 1
