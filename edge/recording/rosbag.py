"""ROS 2 bags as frames: sensor_msgs/Image colour + depth and sensor_msgs/CameraInfo, read with
`rosbags` (pure Python, no ROS install; extra ``rosbag``).

A bag is a rosbag2 directory (metadata.yaml with .mcap or .db3 files), a single .mcap or .db3
file, or a ROS 1 .bag file. Reading takes two passes over the image topics: the first
decodes only what pairing needs (header stamps) and the camera calibration, the second
decodes the paired images in stream order, so memory holds a few frames whatever the bag's size.

Conventions (REP 118 and the ROS image encodings): 16UC1 / mono16 depth is millimetres, 32FC1
is metres; 0, NaN and infinities are invalid. The depth topic must be registered (aligned) to
the colour camera: the frame's pixel grid is the depth image's, and a colour image of another
size with the same aspect ratio is resized onto it, the CameraInfo scaled with it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from ..frame import Frame, FrameError, Intrinsics
from ..optional import require
from .codec import RecordingError
from .reader import BadFrame

IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
RGB_ENCODINGS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
DEPTH_ENCODINGS = {"16UC1": 2, "mono16": 2, "32FC1": 4}


@dataclass(frozen=True)
class TopicSet:
    rgb: str
    depth: str
    info: str


#: default topic names of the camera drivers' ROS 2 wrappers, with depth aligned to colour
#: (realsense2_camera 4.5x with align_depth.enable:=true, depthai_ros_driver, zed_wrapper 4.x)
PRESETS = {
    "realsense": TopicSet("/camera/camera/color/image_raw", "/camera/camera/aligned_depth_to_color/image_raw",
                          "/camera/camera/color/camera_info"),
    "oak": TopicSet("/oak/rgb/image_raw", "/oak/stereo/image_raw", "/oak/rgb/camera_info"),
    "zed": TopicSet("/zed/zed_node/rgb/image_rect_color", "/zed/zed_node/depth/depth_registered",
                    "/zed/zed_node/rgb/camera_info"),
}


def stamp_ns(msg, log_time: int) -> int:
    """The header stamp in ns; the bag's log time where a driver left the stamp at zero."""
    s = msg.header.stamp
    t = int(s.sec) * 1_000_000_000 + int(s.nanosec)
    return t if t > 0 else int(log_time)


def _pixels(msg, bytes_per_pixel: int, what: str) -> np.ndarray:
    """The rows of an Image message as an HxWx(bytes per pixel) uint8 view, after checking its sizes."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise FrameError(f"{what}: empty image ({w}x{h})")
    if step < w * bytes_per_pixel:
        raise FrameError(f"{what}: step {step} is shorter than a row of {w} pixels of {bytes_per_pixel} bytes")
    data = np.asarray(msg.data, np.uint8).reshape(-1)
    if data.size < step * h:
        raise FrameError(f"{what}: {data.size} bytes of data, {w}x{h} with step {step} needs {step * h}")
    return data[: step * h].reshape(h, step)[:, : w * bytes_per_pixel].reshape(h, w, bytes_per_pixel)


def image_to_rgb(msg) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) -> RGB uint8 HxWx3."""
    enc = str(msg.encoding)
    if enc not in RGB_ENCODINGS:
        raise FrameError(f"colour encoding {enc!r} not supported (supported: {', '.join(RGB_ENCODINGS)})")
    px = _pixels(msg, RGB_ENCODINGS[enc], "colour")
    if enc == "mono8":
        return np.repeat(px, 3, axis=2)
    if enc.startswith("bgr"):
        return np.ascontiguousarray(px[:, :, 2::-1])
    return np.ascontiguousarray(px[:, :, :3])


def image_to_depth(msg) -> np.ndarray:
    """sensor_msgs/Image (16UC1 / mono16 mm, 32FC1 m) -> float32 metres, NaN where invalid."""
    enc = str(msg.encoding)
    if enc not in DEPTH_ENCODINGS:
        raise FrameError(f"depth encoding {enc!r} not supported (supported: {', '.join(DEPTH_ENCODINGS)})")
    px = _pixels(msg, DEPTH_ENCODINGS[enc], "depth")
    order = ">" if msg.is_bigendian else "<"
    if enc == "32FC1":
        d = np.ascontiguousarray(px).view(f"{order}f4")[:, :, 0].astype(np.float32)
        d[~np.isfinite(d) | (d <= 0)] = np.nan
        return d
    mm = np.ascontiguousarray(px).view(f"{order}u2")[:, :, 0]
    d = mm.astype(np.float32) / np.float32(1000)
    d[mm == 0] = np.nan
    return d


def info_to_intrinsics(msg) -> Intrinsics:
    """sensor_msgs/CameraInfo -> pinhole intrinsics (K; ROS pixel centres are 0-based)."""
    k = [float(x) for x in msg.k]
    return Intrinsics(fx=k[0], fy=k[4], cx=k[2], cy=k[5], width=int(msg.width), height=int(msg.height))


def _same_aspect(a: tuple[int, int], b: tuple[int, int]) -> bool:
    return abs(a[0] / a[1] - b[0] / b[1]) <= 0.01 * (b[0] / b[1])


@dataclass
class RosbagReader:
    """Paired colour + depth frames of a bag; bad messages are skipped and listed in ``bad``."""

    path: Path
    topics: TopicSet
    #: colour and depth are paired by nearest header stamp within this many seconds
    max_dt: float = 0.02
    bad: list[BadFrame] = field(default_factory=list)
    #: colour images without a depth image within max_dt
    unpaired: int = 0

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        if not self.path.exists():
            raise RecordingError(f"{self.path}: no such bag (a rosbag2 folder, or a .mcap, .db3 or .bag file)")
        self._rosbags = require("rosbags.highlevel", "rosbag", "rosbags")
        self.source_id = f"rosbag:{self.path.stem}"
        #: intrinsics of the frames' grid (set with the first frame); info: the bag's CameraInfo
        self.intrinsics: Intrinsics | None = None
        self.info: Intrinsics | None = None
        self._index()

    # -- opening -----------------------------------------------------------------------------
    def _open(self):
        from rosbags.typesys import Stores, get_typestore

        try:
            # the typestore decodes bags that carry no message definitions (older .db3 bags)
            r = self._rosbags.AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            r.open()
        except Exception as exc:  # noqa: BLE001 - rosbags raises its own and yaml/sqlite errors
            raise RecordingError(f"{self.path}: not a readable bag ({type(exc).__name__}: {exc})") from None
        return r

    def _connections(self, r, topic: str, msgtype: str, key: str) -> list:
        conns = [c for c in r.connections if c.topic == topic]
        if not conns:
            have = ", ".join(f"{c.topic} ({c.msgtype})" for c in r.connections) or "none"
            raise RecordingError(f"{self.path}: no topic {topic!r} ({key}); the bag has: {have}")
        wrong = [c.msgtype for c in conns if c.msgtype != msgtype]
        if wrong:
            raise RecordingError(f"{self.path}: topic {topic!r} ({key}) is {wrong[0]}, expected {msgtype}")
        return conns

    def _decode(self, r, conn, raw: bytes, where: str):
        try:
            return r.deserialize(raw, conn.msgtype)
        except Exception as exc:  # noqa: BLE001 - a corrupt message is a counted skip
            self.bad.append(BadFrame(where, f"undecodable {conn.msgtype} ({type(exc).__name__}: {exc})"))
            return None

    def _index(self) -> None:
        """First pass: header stamps of the image topics, the first usable CameraInfo; pairing."""
        t = self.topics
        r = self._open()
        try:
            rgb_c = self._connections(r, t.rgb, IMAGE, "rgb_topic")
            dep_c = self._connections(r, t.depth, IMAGE, "depth_topic")
            info_c = self._connections(r, t.info, CAMERA_INFO, "info_topic")
            stamps: dict[str, list[tuple[int, int]]] = {t.rgb: [], t.depth: []}
            counts = {t.rgb: 0, t.depth: 0, t.info: 0}
            for conn, log_time, raw in r.messages(connections=rgb_c + dep_c + info_c):
                n = counts[conn.topic]
                counts[conn.topic] += 1
                if conn.topic == t.info and self.info is not None:
                    continue
                msg = self._decode(r, conn, raw, f"{conn.topic}[{n}]")
                if msg is None:
                    continue
                try:
                    if conn.topic == t.info:
                        self._set_info(msg, f"{conn.topic}[{n}]")
                    else:
                        stamps[conn.topic].append((stamp_ns(msg, log_time), n))
                except (AttributeError, TypeError, ValueError, IndexError) as exc:
                    self.bad.append(BadFrame(f"{conn.topic}[{n}]", f"malformed message ({type(exc).__name__}: {exc})"))
        finally:
            r.close()
        if self.info is None:
            raise RecordingError(f"{self.path}: no usable CameraInfo on {t.info!r} ({counts[t.info]} messages); "
                                 f"the intrinsics come from it (info_topic)")
        self.pairs = self._pair(stamps[t.rgb], stamps[t.depth])

    def _set_info(self, msg, where: str) -> None:
        try:
            self.info = info_to_intrinsics(msg)
        except (FrameError, IndexError) as exc:
            self.bad.append(BadFrame(where, f"unusable CameraInfo ({exc})"))

    def _pair(self, rgb: list[tuple[int, int]], depth: list[tuple[int, int]]) -> list[tuple[int, int, int]]:
        """(stamp, rgb ordinal, depth ordinal) per colour image that has a depth image within max_dt."""
        if not depth:
            self.unpaired = len(rgb)
            return []
        depth = sorted(depth)
        ds = np.array([s for s, _ in depth], np.int64)
        tol = int(round(self.max_dt * 1e9))
        pairs = []
        for s, n in rgb:
            j = int(np.searchsorted(ds, s))
            best = min((k for k in (j - 1, j) if 0 <= k < len(ds)), key=lambda k: abs(int(ds[k]) - s))
            if abs(int(ds[best]) - s) <= tol:
                pairs.append((s, n, depth[best][1]))
            else:
                self.unpaired += 1
        return pairs

    def __len__(self) -> int:
        return len(self.pairs)

    # -- reading -----------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Frame]:
        """Second pass: the paired frames in colour order; a bad pair is listed in ``bad``, skipped."""
        t = self.topics
        want_rgb = {n: i for i, (_, n, _) in enumerate(self.pairs)}
        want_depth: dict[int, list[int]] = {}
        for i, (_, _, d) in enumerate(self.pairs):
            want_depth.setdefault(d, []).append(i)
        last_use = {d: max(ix) for d, ix in want_depth.items()}
        pending: dict[int, dict] = {}
        depth_msgs: dict[int, object] = {}
        nxt = 0
        counts = {t.rgb: 0, t.depth: 0}
        r = self._open()
        try:
            conns = [c for c in r.connections if c.topic in (t.rgb, t.depth)]
            for conn, _, raw in r.messages(connections=conns):
                n = counts[conn.topic]
                counts[conn.topic] += 1
                if conn.topic == t.rgb and n in want_rgb:
                    pending.setdefault(want_rgb[n], {})["rgb"] = (n, raw, conn)
                elif conn.topic == t.depth and n in want_depth:
                    depth_msgs[n] = (n, raw, conn)
                else:
                    continue
                while nxt < len(self.pairs):
                    dn = self.pairs[nxt][2]
                    if "rgb" not in pending.get(nxt, {}) or dn not in depth_msgs:
                        break
                    frame = self._frame(r, nxt, pending.pop(nxt)["rgb"], depth_msgs[dn])
                    if last_use[dn] <= nxt:
                        del depth_msgs[dn]
                    nxt += 1
                    if frame is not None:
                        yield frame
        finally:
            r.close()

    def _frame(self, r, i: int, rgb_item, depth_item) -> Frame | None:
        stamp = self.pairs[i][0]
        rn, rraw, rconn = rgb_item
        dn, draw, dconn = depth_item
        where = f"{self.topics.rgb}[{rn}] + {self.topics.depth}[{dn}]"
        rmsg = self._decode(r, rconn, rraw, f"{self.topics.rgb}[{rn}]")
        dmsg = self._decode(r, dconn, draw, f"{self.topics.depth}[{dn}]")
        if rmsg is None or dmsg is None:
            return None
        try:
            rgb = image_to_rgb(rmsg)
            depth = image_to_depth(dmsg)
            intr = self._grid(depth.shape, rgb.shape[:2])
            if rgb.shape[:2] != depth.shape:
                import cv2

                rgb = cv2.resize(rgb, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_AREA)
            return Frame.create(seq=i, t_capture_ns=stamp, t_wall_ns=stamp, source_id=self.source_id,
                                intrinsics=intr, rgb=rgb, depth=depth)
        except (FrameError, AttributeError, TypeError, ValueError) as exc:
            self.bad.append(BadFrame(where, str(exc)))
            return None

    def _grid(self, depth_hw: tuple[int, int], rgb_hw: tuple[int, int]) -> Intrinsics:
        """Intrinsics of the depth image's grid: the CameraInfo, scaled where its size differs."""
        if self.intrinsics is not None and self.intrinsics.shape == depth_hw:
            return self.intrinsics
        info = self.info
        dwh, rwh = depth_hw[::-1], rgb_hw[::-1]
        if not (_same_aspect(rwh, dwh) and _same_aspect(info.size, dwh)):
            raise FrameError(f"depth {dwh[0]}x{dwh[1]}, colour {rwh[0]}x{rwh[1]} and CameraInfo "
                             f"{info.width}x{info.height} do not share one aspect ratio: is the depth topic "
                             f"aligned to the colour camera?")
        self.intrinsics = info if info.size == dwh else info.scaled(*dwh)
        return self.intrinsics
