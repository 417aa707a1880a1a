"""Small labelled recordings of the analytic scene (edge.synthetic) for tests and smoke runs.

Each "species" is the analytic tree seen along a different orbit (distance, height, pitch),
each "instance" a different start along it. It is not the sim dataset: it exists so the
whole training stack can run end to end before, and independently of, the renderer.
"""
from __future__ import annotations

from pathlib import Path

from edge.recording import RecordingWriter
from edge.stages.scene import AnalyticSceneSource, SceneConfig
from edge.stage import StageContext


def make_toy_dataset(root: str | Path, species: int = 2, instances: int = 2, frames: int = 3,
                     width: int = 45, height: int = 37) -> Path:
    root = Path(root)
    for s in range(species):
        for i in range(instances):
            cfg = SceneConfig(width=width, height=height, frames=frames * instances * 7,
                              distance_min=2.0 + s, distance_max=4.0 + s, pitch_deg=5.0 * s)
            src = AnalyticSceneSource(cfg)
            src.open(StageContext("toy"))
            src.k = i * frames * 7  # each instance starts at another point of the orbit
            out = root / f"species{s}" / f"inst{i}"
            with RecordingWriter(out, src.intr, source_id="toy",
                                 extra_meta={"species": f"species{s}", "instance": f"inst{i}"}) as w:
                for _ in range(frames):
                    f = src.read()
                    w.write(f)
                    src.k += 6  # spread the frames along the orbit
    return root

