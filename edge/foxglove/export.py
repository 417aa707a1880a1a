"""MCAP export of a recording with Foxglove schemas (channels: edge.foxglove.channels).

The file is written under a hidden partial name beside the target and renamed into place at
the end, so an interrupted export never leaves a truncated FILE.mcap.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from ..recording import RecordingError, open_recording
from .channels import ChannelSettings, FrameChannels, foxglove


@dataclass
class ExportSummary:
    out: Path
    frames: int = 0
    messages: int = 0
    bad: list[str] = field(default_factory=list)
    topics: list[str] = field(default_factory=list)
    size_bytes: int = 0


def export_mcap(recording: str | Path, out: str | Path, settings: ChannelSettings = ChannelSettings(), *,
                skip_bad: bool = False, overwrite: bool = False,
                progress: Callable[[int, int], None] | None = None) -> ExportSummary:
    """Write every frame of ``recording`` (arborseg format or TUM) to ``out`` as MCAP.

    Raises RecordingError naming the file for a bad recording (with ``skip_bad`` a bad frame is
    skipped and listed in ``.bad`` instead) or an unusable target.
    """
    settings.validate()
    out = Path(out)
    if out.is_dir():
        raise RecordingError(f"{out}: is a directory; --out is the .mcap file to write")
    if out.exists() and not overwrite:
        raise RecordingError(f"{out}: exists already (--force replaces it)")
    if not out.parent.is_dir():
        raise RecordingError(f"{out.parent}: no such directory for --out")
    reader = open_recording(recording, "auto", skip_bad=skip_bad)
    summary = ExportSummary(out=out, bad=[f"{b.where}: {b.reason}" for b in reader.bad])
    fg = foxglove()
    partial = out.with_name(f".{out.name}.partial")
    ctx = fg.Context()
    writer = fg.open_mcap(partial, allow_overwrite=True, context=ctx)
    try:
        channels = FrameChannels(ctx, settings, reader.classes)
        for i in range(len(reader)):
            try:
                rec = reader.load(i)
            except RecordingError as exc:
                if not skip_bad:
                    raise
                summary.bad.append(str(exc))
                continue
            f = rec.frame
            channels.log(t_ns=f.t_wall_ns, intrinsics=f.intrinsics, rgb=f.rgb, depth=f.depth,
                         labels=rec.pred, gt_labels=f.gt_labels)
            summary.frames += 1
            if progress is not None:
                progress(i + 1, len(reader))
        intr = reader.intrinsics
        writer.write_metadata("arborseg", {
            "source_id": reader.source_id,
            "recording": str(Path(recording)),
            "frames": str(summary.frames),
            "depth_scale": f"{reader.depth_scale:g}",
            "intrinsics": json.dumps(intr.to_dict() | {"pixel_origin": 0}) if intr is not None else "",
            "classes": json.dumps(reader.classes.to_dict()),
        })
        summary.messages = channels.messages
        summary.topics = [channels.topics[s] for s in channels.channels]
        writer.close()
        channels.close()
        os.replace(partial, out)
    except BaseException:
        writer.close()
        partial.unlink(missing_ok=True)
        raise
    summary.size_bytes = out.stat().st_size
    return summary
