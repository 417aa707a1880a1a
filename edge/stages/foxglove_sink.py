"""Sink 'foxglove': a live Foxglove WebSocket server (foxglove-sdk) with the frame stream's
channels: colour, depth, camera calibration, predicted and ground-truth labels (ids and coloured);
topics in edge.foxglove.channels and docs/foxglove.md.

Open Foxglove, "Open connection", ws://HOST:PORT. A stream no client subscribes to is not
encoded, so a server without viewers costs next to nothing; a slow viewer loses the oldest
messages of its own queue (the server's backlog), it never holds the graph.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..classes import TABLES
from ..frame import Frame
from ..stage import NEWEST, StageContext


@dataclass
class FoxgloveConfig:
    #: interface to serve on: loopback by default; 0.0.0.0 serves every network interface
    host: str = "127.0.0.1"
    #: TCP port (8765 is Foxglove's default; 0 = any free port, logged at start)
    port: int = 8765
    #: server name shown in Foxglove
    name: str = "arborseg"
    #: topic prefix
    prefix: str = "/arborseg"
    #: frame_id of every message
    frame_id: str = "camera"
    #: colour image: jpeg (default: a tenth of the bandwidth), png or raw
    image_format: str = "jpeg"
    jpeg_quality: int = 80
    #: 16UC1 (mm) or 32FC1 (m)
    depth_encoding: str = "16UC1"
    #: class table of the label ids (tree6 or tree4)
    classes: str = "tree6"
    #: frames per second sent at most (0 = every frame); a limit for thin radio links
    max_rate_hz: float = 0.0
    #: messages queued per client before the oldest are dropped
    backlog: int = 64

    def validate(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port: expected 0..65535 (0 = any free port), got {self.port}")
        if not self.host:
            raise ValueError("host: expected an address such as 127.0.0.1")
        if self.classes not in TABLES:
            raise ValueError(f"classes: expected one of {', '.join(TABLES)}, got {self.classes!r}")
        if not 0 <= self.max_rate_hz <= 1000:
            raise ValueError(f"max_rate_hz: expected 0..1000 (0 = every frame), got {self.max_rate_hz}")
        if not 1 <= self.backlog <= 100000:
            raise ValueError(f"backlog: expected 1..100000 messages, got {self.backlog}")
        self.channel_settings().validate()

    def channel_settings(self):
        from ..foxglove.channels import ChannelSettings

        return ChannelSettings(prefix=self.prefix, frame_id=self.frame_id, image_format=self.image_format,
                               jpeg_quality=self.jpeg_quality, depth_encoding=self.depth_encoding)


class FoxgloveSink:
    ROLE = "sink"
    Config = FoxgloveConfig
    READS = ("rgb", "depth")
    #: a viewer wants the newest frame; encoding runs beside the chain, on spare CPU
    input = NEWEST
    background = True

    def __init__(self, config: FoxgloveConfig) -> None:
        self.cfg = config
        self.server = None
        self.channels = None
        self._last_sent_ns: int | None = None

    @property
    def port(self) -> int | None:
        return None if self.server is None else self.server.port

    def open(self, ctx: StageContext) -> None:
        from ..foxglove.channels import FrameChannels, foxglove

        self.ctx = ctx
        fg = foxglove()
        context = fg.Context()
        try:
            self.server = fg.start_server(name=self.cfg.name, host=self.cfg.host, port=self.cfg.port,
                                          context=context, message_backlog_size=self.cfg.backlog)
        except RuntimeError as exc:  # FoxgloveError: the port is taken, the host is not an address here
            raise ValueError(f"cannot serve Foxglove on {self.cfg.host}:{self.cfg.port}: {exc} "
                             f"(set {ctx.name}.port, 0 = any free port)") from None
        self.channels = FrameChannels(context, self.cfg.channel_settings(), TABLES[self.cfg.classes])
        # advertised at once, so a viewer sees the stream's channels before the first frame
        self.channels.advertise(("rgb", "depth", "calibration", "labels", "labels_color"))
        self._last_sent_ns = None
        ctx.log.info("Foxglove WebSocket server on ws://%s:%d", self.cfg.host, self.server.port)

    def consume(self, frame: Frame) -> None:
        if self.cfg.max_rate_hz > 0 and self._last_sent_ns is not None \
                and frame.t_capture_ns - self._last_sent_ns < 1e9 / self.cfg.max_rate_hz:
            self.ctx.count("rate_limited", 1)
            return
        self._last_sent_ns = frame.t_capture_ns
        self.channels.log(t_ns=frame.t_wall_ns, intrinsics=frame.intrinsics, rgb=frame.rgb, depth=frame.best_depth,
                          labels=frame.labels, gt_labels=frame.gt_labels, only_subscribed=True)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self.channels is not None:
            self.channels.close()
            self.channels = None
        if self.server is not None:
            self.server.stop()
            self.server = None
