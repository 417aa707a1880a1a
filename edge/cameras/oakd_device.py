"""depthai 3 plumbing: find a device fast, build its pipeline, record/replay MCAP sessions.

- ``find_devices`` uses ``Device.getAllAvailableDevices()`` (about 0.5 s). Opening a
  pipeline with no device attached would instead block ~11 s before failing.
- ``build_device_pipeline`` is the one function that needs hardware: device nodes
  (Camera, StereoDepth, IMU) cannot even be created in a host-only pipeline.
- A recorded OAK session is a directory of depthai's own MCAP files (one per stream,
  written by RecordMessage host nodes) plus the device calibration and a session.json;
  ``build_replay_pipeline`` plays it back through ReplayMessage nodes, host-only.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

SESSION_FORMAT = "arborseg-oakd-mcap"
STREAMS = ("rgb", "depth", "imu")


class NoDeviceError(RuntimeError):
    """No OAK device is attached (or not the one asked for)."""


class DeviceLost(RuntimeError):
    """The device stopped delivering (unplugged, crashed, or its pipeline stopped)."""


def depthai_version() -> str | None:
    try:
        from importlib.metadata import version

        return version("depthai")
    except Exception:  # noqa: BLE001 - not installed
        return None


def find_devices(device_id: str = "") -> list[Any]:
    """Available OAK devices (DeviceInfo), optionally only the one with this id or name."""
    import depthai as dai

    found = list(dai.Device.getAllAvailableDevices())
    if device_id:
        found = [d for d in found if device_id in (d.getDeviceId(), d.name)]
    return found


def describe_device(info: Any) -> dict:
    def s(v):
        return str(v).split(".")[-1]

    return {"id": info.getDeviceId(), "name": info.name, "state": s(info.state), "protocol": s(info.protocol),
            "platform": s(info.platform)}


def no_device_message(device_id: str) -> str:
    which = f"OAK device {device_id!r}" if device_id else "OAK device"
    return (f"oakd: no {which} found (depthai {depthai_version()} probed USB and network in under a second). "
            f"Plug the camera in (USB 3 cable), check with `arborseg probe`, choose one with oakd.device_id, "
            f"or replay a recorded session with --set oakd.replay=DIR")


@dataclass
class OakStreams:
    """A started pipeline and its host queues: synced colour+depth groups, IMU batches."""

    pipeline: Any
    sync_queue: Any
    imu_queue: Any | None
    calibration: Any
    platform: str = ""
    device: Any = None
    meta: dict = field(default_factory=dict)

    def next_group(self, timeout_s: float):
        """(rgb, depth) ImgFrames, or None after ``timeout_s`` without one; DeviceLost if it died."""
        import depthai as dai

        try:
            group = self.sync_queue.get(timeout=timedelta(seconds=timeout_s))
        except dai.MessageQueue.QueueException as exc:
            raise DeviceLost(f"oakd: the device pipeline stopped ({exc})") from None
        except RuntimeError as exc:  # XLink errors surface as RuntimeError
            raise DeviceLost(f"oakd: device error: {exc}") from None
        if group is None:
            if not self.pipeline.isRunning():
                raise DeviceLost("oakd: the device pipeline stopped")
            return None
        return group["rgb"], group["depth"]

    def imu_messages(self, wait_s: float = 0.0) -> list:
        """IMU batches queued so far; with ``wait_s``, wait that long for a first one if none is queued."""
        if self.imu_queue is None:
            return []
        try:
            got = list(self.imu_queue.tryGetAll())
            if not got and wait_s > 0:
                first = self.imu_queue.get(timeout=timedelta(seconds=wait_s))
                got = ([first] if first is not None else []) + list(self.imu_queue.tryGetAll())
            return got
        except Exception:  # noqa: BLE001 - a closed IMU queue only means no new samples
            return []

    def close(self) -> None:
        try:
            if self.pipeline.isRunning():
                self.pipeline.stop()
            self.pipeline.wait()
        except Exception:  # noqa: BLE001 - closing a dead device must not raise
            pass
        if self.device is not None:
            try:
                self.device.close()
            except Exception:  # noqa: BLE001
                pass


def _add_sync(pipeline: Any, fps: float, rgb_out: Any, depth_out: Any):
    import depthai as dai

    sync = pipeline.create(dai.node.Sync)
    sync.setRunOnHost(True)
    # half a frame period: the pair from one exposure, never neighbours
    sync.setSyncThreshold(timedelta(seconds=1.0 / (2.0 * max(fps, 1.0))))
    rgb_out.link(sync.inputs["rgb"])
    depth_out.link(sync.inputs["depth"])
    return sync.out.createOutputQueue(maxSize=4, blocking=False)


def add_mcap_recorders(pipeline: Any, outputs: dict[str, Any], directory: Path) -> None:
    """Tee each named output into ``directory/NAME.mcap`` with a RecordMessage host node."""
    import depthai as dai

    directory.mkdir(parents=True, exist_ok=True)
    for name, out in outputs.items():
        rec = pipeline.create(dai.node.RecordMessage)
        rec.setRecordFile(directory / f"{name}.mcap")
        out.link(rec.input)


def write_session_info(directory: Path, calibration: Any, *, width: int, height: int, fps: float,
                       socket: str = "CAM_A", has_imu: bool = True) -> None:
    """The calibration and what a replay needs to know, next to the MCAP files."""
    directory.mkdir(parents=True, exist_ok=True)
    calibration.eepromToJsonFile(str(directory / "calibration.json"))
    info = {
        "format": SESSION_FORMAT, "version": 1, "width": int(width), "height": int(height), "fps": float(fps),
        "socket": socket, "has_imu": bool(has_imu), "depthai": depthai_version(),
        # wall clock minus host monotonic clock when recording began: recovers t_wall_ns on replay
        "mono_to_wall_ns": time.time_ns() - time.monotonic_ns(),
    }
    (directory / "session.json").write_text(json.dumps(info, indent=2) + "\n")


def read_session_info(directory: Path) -> dict:
    p = directory / "session.json"
    if not directory.is_dir():
        raise FileNotFoundError(f"oakd.replay: {directory} is not a directory")
    try:
        info = json.loads(p.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"oakd.replay: {p} not found; a recorded OAK session holds session.json, "
                                f"calibration.json and {', '.join(s + '.mcap' for s in STREAMS)}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not valid JSON: {exc}") from None
    if info.get("format") != SESSION_FORMAT:
        raise ValueError(f"{p}: format: expected {SESSION_FORMAT!r}, got {info.get('format')!r}")
    for key in ("width", "height", "fps"):
        if key not in info:
            raise ValueError(f"{p}: missing key {key!r}")
    for name in ("rgb", "depth") + (("imu",) if info.get("has_imu", True) else ()):
        if not (directory / f"{name}.mcap").is_file():
            raise FileNotFoundError(f"oakd.replay: {directory / (name + '.mcap')} not found")
    if not (directory / "calibration.json").is_file():
        raise FileNotFoundError(f"oakd.replay: {directory / 'calibration.json'} not found")
    return info


def build_replay_pipeline(directory: str | Path) -> OakStreams:
    """A host-only pipeline replaying a recorded session (no device needed)."""
    import depthai as dai

    d = Path(directory)
    info = read_session_info(d)
    calib = dai.CalibrationHandler(str(d / "calibration.json"))
    pipeline = dai.Pipeline(False)
    replays = {}
    for name in STREAMS:
        if name == "imu" and not info.get("has_imu", True):
            continue
        r = pipeline.create(dai.node.ReplayMessage)
        r.setReplayFile(d / f"{name}.mcap")
        r.setLoop(False)
        replays[name] = r
    queue = _add_sync(pipeline, info["fps"], replays["rgb"].out, replays["depth"].out)
    imu_q = replays["imu"].out.createOutputQueue(maxSize=256, blocking=False) if "imu" in replays else None
    pipeline.start()
    return OakStreams(pipeline=pipeline, sync_queue=queue, imu_queue=imu_q, calibration=calib, platform="replay", meta=info)


def build_device_pipeline(info: Any, cfg: Any) -> OakStreams:  # pragma: no cover - needs an OAK device
    """Colour + stereo depth aligned to colour, synced, + IMU accelerometer, on a real device.

    ``cfg`` is the oakd source config (width, height, fps, imu_rate_hz, subpixel,
    lr_check, extended_disparity, record_mcap).
    """
    import depthai as dai

    device = dai.Device(info)
    pipeline = dai.Pipeline(device)
    fps = float(cfg.fps)
    cam = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A)
    rgb_out = cam.requestOutput(size=(cfg.width, cfg.height), type=dai.ImgFrame.Type.BGR888i, fps=fps,
                                enableUndistortion=True)
    stereo = pipeline.create(dai.node.StereoDepth).build(autoCreateCameras=True, fps=fps)
    stereo.setLeftRightCheck(cfg.lr_check)
    stereo.setSubpixel(cfg.subpixel)
    stereo.setExtendedDisparity(cfg.extended_disparity)
    platform = device.getPlatform()
    if platform == dai.Platform.RVC2:
        # RVC2 aligns on the device: depth comes out on the colour camera's grid
        rgb_out.link(stereo.inputAlignTo)
        depth_out = stereo.depth
    else:
        align = pipeline.create(dai.node.ImageAlign)
        stereo.depth.link(align.input)
        rgb_out.link(align.inputAlignTo)
        depth_out = align.outputAligned
    queue = _add_sync(pipeline, fps, rgb_out, depth_out)
    has_imu = str(device.getConnectedIMU()).upper() not in ("", "NONE")
    imu_q = None
    imu_out = None
    if has_imu:
        imu = pipeline.create(dai.node.IMU)
        imu.enableIMUSensor(dai.IMUSensor.ACCELEROMETER_RAW, int(cfg.imu_rate_hz))
        imu.setBatchReportThreshold(1)
        imu.setMaxBatchReports(10)
        imu_out = imu.out
        imu_q = imu_out.createOutputQueue(maxSize=256, blocking=False)
    calib = device.readCalibration()
    if cfg.record_mcap:
        d = Path(cfg.record_mcap)
        write_session_info(d, calib, width=cfg.width, height=cfg.height, fps=fps, has_imu=has_imu)
        add_mcap_recorders(pipeline, {"rgb": rgb_out, "depth": depth_out, **({"imu": imu_out} if has_imu else {})}, d)
    pipeline.start()
    return OakStreams(pipeline=pipeline, sync_queue=queue, imu_queue=imu_q, calibration=calib,
                      platform=str(platform).split(".")[-1], device=device,
                      meta={"width": cfg.width, "height": cfg.height, "fps": fps, "has_imu": has_imu})


class UsbBackend:
    """Where the oakd source gets devices from: the real depthai device search."""

    def find(self, device_id: str) -> Any | None:
        found = find_devices(device_id)
        return found[0] if found else None

    def open(self, info: Any, cfg: Any) -> OakStreams:  # pragma: no cover - needs an OAK device
        return build_device_pipeline(info, cfg)
