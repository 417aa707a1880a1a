"""Contact sheet: each species' instance rendered whole, RGB above its label image."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from edge.classes import SIX
from edge.recording.codec import encode_png

from .camera import camera_intrinsics, look_at_level


def contact_sheet(species: list, out: str | Path, instance: int = 0, seed: int = 0, size=(384, 318)) -> Path:
    import cv2

    from .render import Renderer
    from .scene import build_scene

    intr = camera_intrinsics("kinect_v2", size)
    r = Renderer(intr)
    tiles = []
    half_vfov = math.atan((intr.height / 2) / intr.fy)
    for sp in species:
        sc = build_scene(sp, instance, seed)
        r.set_scene(sc.mesh, sc.lighting, ground_color=sc.ground_color)
        h = sc.tree.height
        d = max(h * 0.55 / math.tan(half_vfov), 6.0)  # far enough to see the whole tree
        rgb, _, lab = r.render(look_at_level(np.array([d, 0.0, h * 0.5]), (0.0, 0.0)))
        rgb = rgb.copy()
        cv2.putText(rgb, sp.name.replace("_", " "), (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
        tiles.append(np.concatenate([rgb, SIX.colorize(lab)], axis=0))
    r.release()
    per_row = 3 if len(tiles) > 3 else len(tiles)
    rows = [np.concatenate(tiles[i:i + per_row] + [np.zeros_like(tiles[0])] * (per_row - len(tiles[i:i + per_row])), 1)
            for i in range(0, len(tiles), per_row)]
    sheet = np.concatenate(rows, axis=0)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(encode_png(sheet, 9))
    return out
