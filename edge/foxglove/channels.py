"""The Foxglove channels of a frame stream, shared by the MCAP export and the live sink.

Topics (``prefix`` defaults to /arborseg; docs/foxglove.md):

    {prefix}/rgb               foxglove.RawImage rgb8, or foxglove.CompressedImage jpeg / png
    {prefix}/depth             foxglove.RawImage 16UC1 (mm, 0 = invalid) or 32FC1 (m, NaN = invalid)
    {prefix}/calibration       foxglove.CameraCalibration of the pixel grid (pinhole, no distortion)
    {prefix}/labels            foxglove.RawImage mono8, predicted class ids (255 = void)
    {prefix}/labels/color      the same coloured with the class palette (RawImage rgb8, or png)
    {prefix}/gt_labels         ground-truth class ids, when the frames carry them
    {prefix}/gt_labels/color

Every message of one frame carries the same timestamp and frame_id, so Foxglove pairs an
image with its calibration and overlays one on another.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from ..classes import ClassTable
from ..frame import Intrinsics
from ..optional import require

IMAGE_FORMATS = ("raw", "jpeg", "png")
DEPTH_ENCODINGS = ("16UC1", "32FC1")
STREAMS = ("rgb", "depth", "calibration", "labels", "labels_color", "gt_labels", "gt_labels_color")


def foxglove():
    return require("foxglove", "foxglove", "foxglove-sdk")


@dataclass(frozen=True)
class ChannelSettings:
    #: topic prefix, a ROS-style absolute name
    prefix: str = "/arborseg"
    #: frame_id of every message (the camera's coordinate frame)
    frame_id: str = "camera"
    #: colour image: raw (RawImage rgb8, exact), jpeg or png (CompressedImage)
    image_format: str = "raw"
    #: JPEG quality 1-100 (image_format = jpeg)
    jpeg_quality: int = 85
    #: 16UC1 (millimetres, the ROS depth convention) or 32FC1 (metres)
    depth_encoding: str = "16UC1"

    def validate(self) -> None:
        if not self.prefix.startswith("/") or self.prefix.endswith("/") or " " in self.prefix:
            raise ValueError(f"prefix: expected an absolute topic name such as /arborseg, got {self.prefix!r}")
        if not self.frame_id:
            raise ValueError("frame_id: expected a name, got an empty string")
        if self.image_format not in IMAGE_FORMATS:
            raise ValueError(f"image_format: expected one of {', '.join(IMAGE_FORMATS)}, got {self.image_format!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality: expected 1..100, got {self.jpeg_quality}")
        if self.depth_encoding not in DEPTH_ENCODINGS:
            raise ValueError(f"depth_encoding: expected one of {', '.join(DEPTH_ENCODINGS)}, got {self.depth_encoding!r}")


def topic_names(prefix: str) -> dict[str, str]:
    """Stream name -> topic."""
    return {s: f"{prefix}/{s.replace('_color', '/color')}" for s in STREAMS}


def depth_bytes(depth_m: np.ndarray, encoding: str) -> tuple[bytes, int]:
    """Depth in metres (NaN = invalid) as the bytes of a RawImage, and its step (bytes per row)."""
    from ..recording.codec import depth_to_png16

    if encoding == "16UC1":
        a = depth_to_png16(depth_m, 1000.0).astype("<u2", copy=False)
    else:
        a = np.ascontiguousarray(depth_m, dtype="<f4")
    return a.tobytes(), a.shape[1] * a.itemsize


def calibration_matrices(intr: Intrinsics) -> dict[str, list[float]]:
    """K, R, P of a pinhole camera in the ROS CameraInfo layout (row-major), no distortion."""
    k = [intr.fx, 0.0, intr.cx, 0.0, intr.fy, intr.cy, 0.0, 0.0, 1.0]
    r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    p = [intr.fx, 0.0, intr.cx, 0.0, 0.0, intr.fy, intr.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return {"K": k, "R": r, "P": p}


class FrameChannels:
    """The channels of one stream in a foxglove Context; each is created (advertised) on first use
    or by advertise(). ``log`` writes one frame's messages."""

    def __init__(self, context, settings: ChannelSettings, classes: ClassTable) -> None:
        self.fg = foxglove()
        import foxglove.channels as fch
        import foxglove.messages as fmsg

        self._fch, self.msg = fch, fmsg
        self.context = context
        self.settings = settings
        self.classes = classes
        self.topics = topic_names(settings.prefix)
        self.channels: dict[str, object] = {}
        self.messages = 0

    def _kind(self, stream: str) -> str:
        if stream == "calibration":
            return "CameraCalibration"
        if stream == "rgb" and self.settings.image_format != "raw":
            return "CompressedImage"
        if stream.endswith("_color") and self.settings.image_format != "raw":
            return "CompressedImage"
        return "RawImage"

    def channel(self, stream: str):
        ch = self.channels.get(stream)
        if ch is None:
            meta = {"producer": "arborseg"}
            if stream.startswith(("labels", "gt_labels")):
                meta |= {"class_table": self.classes.id, "classes": json.dumps(list(self.classes.names)),
                         "palette": json.dumps([list(c) for c in self.classes.palette]), "void": "255"}
            if stream == "depth":
                meta["units"] = "mm, 0 = invalid" if self.settings.depth_encoding == "16UC1" else "m, NaN = invalid"
            cls = getattr(self._fch, f"{self._kind(stream)}Channel")
            ch = cls(self.topics[stream], metadata=meta, context=self.context)
            self.channels[stream] = ch
        return ch

    def advertise(self, streams) -> None:
        for s in streams:
            self.channel(s)

    def subscribed(self, stream: str) -> bool:
        """Has some client (or file) subscribed to this stream? A channel not yet advertised is
        advertised now, so a client can subscribe to it for the next frame."""
        return self.channel(stream).has_sinks()

    def _stamp(self, t_ns: int):
        t_ns = max(0, int(t_ns))
        return self.msg.Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000)

    def _image(self, stream: str, img: np.ndarray, encoding: str, stamp, t_ns: int) -> None:
        ch = self.channel(stream)
        fid = self.settings.frame_id
        if self._kind(stream) == "CompressedImage":
            fmt = "jpeg" if stream == "rgb" and self.settings.image_format == "jpeg" else "png"
            ch.log(self.msg.CompressedImage(timestamp=stamp, frame_id=fid, format=fmt, data=encode_colour(img, fmt, self.settings.jpeg_quality)),
                   log_time=t_ns)
        else:
            img = np.ascontiguousarray(img)
            ch.log(self.msg.RawImage(timestamp=stamp, frame_id=fid, width=img.shape[1], height=img.shape[0],
                                     encoding=encoding, step=img.shape[1] * (img.shape[2] if img.ndim == 3 else 1),
                                     data=img.tobytes()), log_time=t_ns)
        self.messages += 1

    def log(self, *, t_ns: int, intrinsics: Intrinsics, rgb: np.ndarray, depth: np.ndarray | None = None,
            labels: np.ndarray | None = None, gt_labels: np.ndarray | None = None,
            only_subscribed: bool = False) -> None:
        """One frame's messages. ``only_subscribed``: skip (do not encode) the streams that no client
        has subscribed to, so a live sink without viewers costs next to nothing."""
        stamp = self._stamp(t_ns)
        t_ns = max(0, int(t_ns))

        def wanted(stream: str) -> bool:
            return not only_subscribed or self.subscribed(stream)

        if wanted("calibration"):
            self.channel("calibration").log(self.msg.CameraCalibration(
                timestamp=stamp, frame_id=self.settings.frame_id, width=intrinsics.width, height=intrinsics.height,
                distortion_model="plumb_bob", D=[0.0] * 5, **calibration_matrices(intrinsics)), log_time=t_ns)
            self.messages += 1
        if wanted("rgb"):
            self._image("rgb", rgb, "rgb8", stamp, t_ns)
        if depth is not None and wanted("depth"):
            data, step = depth_bytes(depth, self.settings.depth_encoding)
            self.channel("depth").log(self.msg.RawImage(
                timestamp=stamp, frame_id=self.settings.frame_id, width=depth.shape[1], height=depth.shape[0],
                encoding=self.settings.depth_encoding, step=step, data=data), log_time=t_ns)
            self.messages += 1
        for stream, lab in (("labels", labels), ("gt_labels", gt_labels)):
            if lab is None:
                continue
            if wanted(stream):
                self._image(stream, lab, "mono8", stamp, t_ns)
            if wanted(f"{stream}_color"):
                self._image(f"{stream}_color", self.classes.colorize(lab), "rgb8", stamp, t_ns)

    def close(self) -> None:
        for ch in self.channels.values():
            ch.close()
        self.channels = {}


def encode_colour(rgb: np.ndarray, fmt: str, quality: int = 85) -> bytes:
    """RGB uint8 HxWx3 as JPEG or PNG bytes."""
    import cv2

    from ..recording.codec import encode_png

    if fmt == "png":
        return encode_png(rgb)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"JPEG encoding failed for an array of {rgb.dtype} {rgb.shape}")
    return buf.tobytes()
