"""Stage kinds by name. Modules are imported only when a config names their kind, and a
stage module imports its heavy dependencies (onnxruntime, zenoh, depthai) in open(), so
validating a config or printing --help stays fast and light.
"""
from __future__ import annotations

import importlib

KINDS: dict[str, str] = {
    # sources
    "recorded": "edge.stages.recorded:RecordedSource",
    "scene": "edge.stages.scene:AnalyticSceneSource",
    "synthetic": "edge.stages.synthetic_replay:SyntheticReplaySource",
    "oakd": "edge.stages.oakd:OakdSource",
    "kinect2": "edge.stages.kinect2:Kinect2Source",
    "flaky_scene": "edge.stages.flaky_scene:FlakySceneSource",
    "rosbag": "edge.stages.rosbag:RosbagSource",
    # stages
    "infer": "edge.stages.infer:InferenceStage",
    "cleanup": "edge.stages.cleanup:CleanupStage",
    "hha": "edge.stages.hha:HhaStage",
    # sinks
    "recorder": "edge.stages.recorder:RecorderSink",
    "null": "edge.stages.null:NullSink",
    "zenoh": "edge.zenoh.publisher:ZenohPublisherSink",
    "mavlink": "edge.stages.mavlink_sink:MavlinkSink",
    "overlay": "edge.stages.overlay:OverlaySink",
    "foxglove": "edge.stages.foxglove_sink:FoxgloveSink",
}


def resolve(kind: str) -> type:
    module, _, name = KINDS[kind].partition(":")
    return getattr(importlib.import_module(module), name)
