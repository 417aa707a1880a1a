"""`arborseg export-mcap`: a recording as an MCAP file with Foxglove schemas."""
from __future__ import annotations

import sys

from .common import error


def register(sub) -> None:
    from ..foxglove.channels import DEPTH_ENCODINGS, IMAGE_FORMATS

    p = sub.add_parser("export-mcap", help="export a recording as an MCAP file for Foxglove",
                       description="Write a recording (arborseg format or a TUM sequence) to one MCAP file: "
                                   "colour, depth, camera calibration, and the ground-truth and predicted labels "
                                   "(class ids and a coloured image), stamped with the recorded capture times. "
                                   "Topics: docs/foxglove.md.")
    p.add_argument("recording", metavar="RECORDING", help="recording directory")
    p.add_argument("--out", required=True, metavar="FILE.mcap", help="MCAP file to write")
    p.add_argument("--force", action="store_true", help="replace FILE.mcap if it exists")
    p.add_argument("--images", choices=IMAGE_FORMATS, default="raw",
                   help="colour images as raw rgb8 (exact, default), jpeg or png (smaller)")
    p.add_argument("--jpeg-quality", type=int, default=90, metavar="Q", help="JPEG quality 1-100 (--images jpeg)")
    p.add_argument("--depth-encoding", choices=DEPTH_ENCODINGS, default="16UC1",
                   help="16UC1 millimetres (ROS convention, default) or 32FC1 metres")
    p.add_argument("--prefix", default="/arborseg", metavar="TOPIC", help="topic prefix (default /arborseg)")
    p.add_argument("--frame-id", default="camera", metavar="NAME", help="frame_id of the messages (default camera)")
    p.add_argument("--skip-bad", action="store_true", help="skip (and count) bad frames instead of stopping")
    p.set_defaults(func=main)


def main(args) -> int:
    from ..foxglove.channels import ChannelSettings
    from ..optional import ExtraMissing
    from ..recording import RecordingError

    settings = ChannelSettings(prefix=args.prefix, frame_id=args.frame_id, image_format=args.images,
                               jpeg_quality=args.jpeg_quality, depth_encoding=args.depth_encoding)
    try:
        settings.validate()
    except ValueError as exc:
        error(f"export-mcap: {exc}")
        return 2
    try:
        from ..foxglove.export import export_mcap

        s = export_mcap(args.recording, args.out, settings, skip_bad=args.skip_bad, overwrite=args.force)
    except (RecordingError, ExtraMissing) as exc:
        error(f"export-mcap: {exc}")
        return 2
    except OSError as exc:
        error(f"export-mcap: {args.out}: {exc.strerror or exc}")
        return 2
    for bad in s.bad:
        print(f"arborseg: warning: skipped bad frame: {bad}", file=sys.stderr)
    print(f"wrote {s.out}: {s.frames} frames, {s.messages} messages, {s.size_bytes / 1e6:.1f} MB"
          + (f", {len(s.bad)} bad frames skipped" if s.bad else "") + "\n  topics: " + " ".join(s.topics))
    return 0
