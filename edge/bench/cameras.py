"""`arborseg bench cameras`: host-side cost of the camera sources, no device needed.

1. oakd conversion: real depthai ImgFrames (BGR888i colour + RAW16 depth) and an IMU
   batch -> Frame (colour swap, mm -> m, gravity update), at --size;
2. kinect2 conversion: registered BGRX + undistorted float32 mm depth at 512x424 -> Frame;
3. the baseline for both: copying colour and depth once out of a driver buffer into a
   Frame (the least any source does), so the ratio is what the conversion costs beyond that;
4. the fast OAK probe (getAllAvailableDevices) that stands between a missing camera and
   an error message.
Medians over --repeat runs in this process.
"""
from __future__ import annotations

import datetime
import os
import time

import numpy as np

from . import parse_size, stats, timings_ms


def add_arguments(p) -> None:
    p.add_argument("--size", default="640x400", help="OAK output size WxH (default 640x400)")
    p.add_argument("--repeat", type=int, default=200, help="conversions per measurement (default 200)")
    p.add_argument("--probes", type=int, default=3, help="OAK device probes to time (default 3; 0 = skip)")


def run(args) -> dict:
    os.environ.setdefault("DEPTHAI_LEVEL", "error")
    from ..cameras.gravity import GravityFilter
    from ..cameras.kinect2_convert import HEIGHT, WIDTH, frame_from_registration
    from ..frame import Frame, Intrinsics

    w, h = parse_size(args.size)
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    mm = rng.integers(200, 12000, (h, w)).astype(np.uint16)
    intr = Intrinsics(w * 0.8, w * 0.8, (w - 1) / 2, (h - 1) / 2, w, h)
    rgb_ready = np.ascontiguousarray(bgr[..., ::-1])
    depth_ready = mm.astype(np.float32) / 1000

    def baseline():
        Frame.create(seq=0, source_id="b", intrinsics=intr, rgb=rgb_ready.copy(), depth=depth_ready.copy(),
                     t_capture_ns=0, t_wall_ns=0)

    base = timings_ms(baseline, args.repeat)
    result = {"name": "cameras", "size": f"{w}x{h}", "baseline_copy_median_ms": float(np.median(base))}

    try:
        import depthai as dai
    except ImportError:
        dai = None
    oak = None
    if dai is not None:
        from ..cameras.oakd_convert import accel_samples, frame_from_messages

        t = datetime.timedelta(seconds=1)
        rgb_msg, depth_msg = dai.ImgFrame(), dai.ImgFrame()
        rgb_msg.setCvFrame(bgr, dai.ImgFrame.Type.BGR888i)
        depth_msg.setCvFrame(mm, dai.ImgFrame.Type.RAW16)
        imu = dai.IMUData()
        pkts = []
        for _ in range(7):  # 100 Hz IMU at 15 fps: ~7 samples per frame
            rep = dai.IMUReportAccelerometer()
            rep.x, rep.y, rep.z = 0.0, -9.81, 0.0
            p = dai.IMUPacket()
            p.acceleroMeter = rep
            pkts.append(p)
        imu.packets = pkts
        imu.setTimestamp(t)
        gf = GravityFilter(0.5)

        def oak_convert():
            for ts, a in accel_samples([imu]):
                gf.update(a, ts)
            frame_from_messages(rgb_msg, depth_msg, intr, seq=0, source_id="oakd", t_capture_ns=0, t_wall_ns=0,
                                gravity=gf.gravity, min_depth_m=0.2, max_depth_m=15.0)

        oak = timings_ms(oak_convert, args.repeat)
        result["oakd_convert_ratio_vs_baseline"] = float(np.median(oak) / np.median(base))

    k_intr = Intrinsics(365.0, 365.0, 255.5, 211.5, WIDTH, HEIGHT)
    k_mm = rng.integers(500, 8000, (HEIGHT, WIDTH)).astype(np.float32)
    k_bgrx = rng.integers(0, 256, (HEIGHT, WIDTH, 4), dtype=np.uint8)

    def kinect_convert():
        frame_from_registration(k_mm, k_bgrx, k_intr, seq=0, source_id="kinect2", t_capture_ns=0, t_wall_ns=0,
                                gravity=(0, 1, 0), min_depth_m=0.5, max_depth_m=8.0)

    kin = timings_ms(kinect_convert, args.repeat)
    result["kinect2_convert_median_ms"] = float(np.median(kin))
    if dai is not None and args.probes > 0:
        probe_ms = []
        for _ in range(args.probes):
            t0 = time.perf_counter_ns()
            dai.Device.getAllAvailableDevices()
            probe_ms.append((time.perf_counter_ns() - t0) / 1e6)
        result["oakd_probe_median_ms"] = float(np.median(probe_ms))
    head = stats("cameras", oak if oak is not None else kin)
    head["measured"] = "oakd conversion per frame" if oak is not None else "kinect2 conversion per frame (no depthai)"
    return {**head, **result, "name": "cameras"}
