"""Stage 'infer': runs a model bundle (model.onnx + model.json) in onnxruntime.

Reads frame.rgb and, for RGB-D models, frame.hha (made by the 'hha' stage with the
bundle's encoding and ranges); writes frame.labels (class ids of the bundle's table,
at frame size) and optionally frame.confidence. With ground truth on the frame it
counts tree-pixel accuracy (total accuracy excluding ground and sky, as in the paper)
and predicted class fractions into the stage's counters.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..classes import TABLES
from ..frame import Frame
from ..infer.bundle import BundleError, check_onnx_io, load_bundle
from ..infer.selftest import MIN_AGREEMENT, PROBE_FILE, check_output, run_probe
from ..infer.tensors import labels_from_logits, to_frame_size, to_input
from ..stage import StageContext

TREE_FIRST = 2  # ids >= 2 are tree parts in both class tables (ground 0, sky 1)
SELF_TEST_CHOICES = ("fallback", "refuse", "off")


@dataclass
class InferConfig:
    #: model bundle directory (model.onnx + model.json)
    bundle: str = "models/default"
    #: intra-op threads for the CPU provider
    threads: int = 2
    #: idle intra-op threads busy-wait for the next frame (lower latency on a machine with cores to spare)
    spin: bool = False
    #: execution providers in order of preference; empty = TensorRT, CUDA, CPU (what is installed)
    providers: list[str] = field(default_factory=list)
    #: also write frame.confidence (max softmax probability)
    confidence: bool = False
    #: the class table the rest of the pipeline expects
    classes: str = "tree6"
    #: the bundle's probe disagrees with its reference on this CPU: fallback = run the graph unfused
    #: (faithful, slower) and say so; refuse = do not start; off = do not run the probe
    self_test: str = "fallback"
    #: onnxruntime's graph optimisation: all = QDQ pairs fused into int8 kernels (the fast path);
    #: basic or disabled = the graph as written, numerically faithful on every CPU (about twice the
    #: CPU time): to score a bundle the faithful way on a new CPU
    optimization: str = "all"

    def validate(self) -> None:
        from ..infer.session import OPTIMIZATION

        if not 1 <= self.threads <= 256:
            raise ValueError(f"threads: expected 1..256, got {self.threads}")
        if self.optimization not in OPTIMIZATION:
            raise ValueError(f"optimization: expected one of {', '.join(OPTIMIZATION)}, got {self.optimization!r}")
        if self.self_test not in SELF_TEST_CHOICES:
            raise ValueError(f"self_test: expected one of {', '.join(SELF_TEST_CHOICES)}, got {self.self_test!r}")
        if self.classes not in TABLES:
            raise ValueError(f"classes: expected one of {', '.join(TABLES)}, got {self.classes!r}")


class InferenceStage:
    ROLE = "stage"
    Config = InferConfig
    WRITES = ("labels", "confidence")

    @staticmethod
    def reads(config: InferConfig):
        """rgb, and the depth encoding (frame.hha) for an RGB-D bundle."""
        b = load_bundle(config.bundle)
        return ("rgb", "hha") if b.depth is not None else ("rgb",)

    def __init__(self, config: InferConfig) -> None:
        self.cfg = config
        self.session = None
        #: the probe's result on this CPU (None: not run)
        self.self_test = None

    @staticmethod
    def check_inputs(config: InferConfig, facts: dict[str, dict]) -> None:
        """At config time: the bundle exists and has the configured class table, and the HHA it is
        fed has the encoding and ranges it was trained on."""
        b = load_bundle(config.bundle)
        want = TABLES[config.classes]
        if b.classes.id != want.id or tuple(b.classes.names) != want.names:
            raise BundleError(f"{b.path}/model.json has classes {b.classes.id} {list(b.classes.names)}; "
                              f"this stage's classes is {want.id} {list(want.names)}")
        hha = facts.get("hha")
        if b.depth is None or hha is None or "bundle" in hha:
            return  # an hha stage that reads a bundle takes its encoding and ranges from it
        writer = hha["stage"]
        if hha.get("encoding") not in (None, b.depth_encoding):
            raise BundleError(f"{writer}.encoding is {hha['encoding']!r}, but {b.path}/model.json wants depth "
                              f"encoding {b.depth_encoding!r} (or set {writer}.bundle)")
        if b.depth_ranges is not None and hha.get("ranges") is not None:
            theirs = {k: float(v) for k, v in b.depth_ranges.items()}
            if hha["ranges"] != theirs:
                raise BundleError(f"{writer} ranges {hha['ranges']} differ from the training ranges in "
                                  f"{b.path}/model.json {theirs} (set {writer}.bundle to use the model's)")

    def open(self, ctx: StageContext) -> None:
        from ..infer.session import create_session

        self.ctx = ctx
        self.bundle = load_bundle(self.cfg.bundle)
        self.session, self.providers = create_session(self.bundle.onnx_path, self.cfg.providers or None,
                                                         self.cfg.threads, self.cfg.spin, self.cfg.optimization)
        check_onnx_io(self.bundle, self.session)
        wanted = self.cfg.providers or []
        if wanted and self.providers[0] != wanted[0]:
            ctx.count("provider_fallback", 1)
            ctx.log.warning("%s not available; running on %s", wanted[0], self.providers[0])
        self.names = self.bundle.classes.names
        self._warm_up()
        if self.cfg.self_test != "off":
            self._self_test()

    def _warm_up(self) -> None:
        """One run on zeros before the first frame: onnxruntime allocates its buffers and
        picks kernels on the first run (several times a normal run), which would otherwise
        land on the first camera frame as a latency spike. Its output is checked against the
        bundle's promises (class count, size, finite values)."""
        b = self.bundle
        inputs = [b.rgb] + ([b.depth] if b.depth is not None else [])
        feeds = {i.name: np.zeros([1, i.channels, b.height, b.width], np.float32) for i in inputs}
        check_output(b, self.session.run([b.output_name], feeds)[0])

    def _self_test(self) -> None:
        """Run the bundle's probe on this CPU; a session that labels it differently from the
        bundle's reference is replaced by the unfused one, or refused."""
        from .. import cpu
        from ..infer.session import create_session

        b = self.bundle
        result = run_probe(b, self.session)
        if result is None:
            self.ctx.count("self_test_missing", 1)
            self.ctx.log.warning("%s: the bundle carries no self-test probe (%s); its numerics on this CPU are "
                                 "unchecked", b.path, PROBE_FILE)
            return
        self.self_test = result
        if result.ok:
            return
        what = (f"{b.onnx_path}: self-test failed on this CPU ({cpu.describe()}): {100 * result.agreement:.1f} % of "
                f"the probe's pixels match the bundle's reference, {100 * MIN_AGREEMENT:.0f} % needed")
        remedy = "re-export the bundle with weights within +-64 (arborseg requantize BUNDLE --out DIR)"
        if self.cfg.self_test == "refuse":
            raise BundleError(f"{what}; {remedy}, or set {self.ctx.name}.self_test=\"fallback\" to run the graph "
                              "unfused")
        self.session, self.providers = create_session(b.onnx_path, self.cfg.providers or None, self.cfg.threads,
                                                      self.cfg.spin, optimization="basic")
        unfused = run_probe(b, self.session)
        if not unfused.ok:
            raise BundleError(f"{what}; unfused it still matches only {100 * unfused.agreement:.1f} %: the bundle "
                              "or this onnxruntime is broken")
        self.self_test = unfused
        self.ctx.count("self_test_fallback", 1)
        self.ctx.log.warning("%s; running the graph unfused instead (numerically faithful, about twice the CPU "
                             "time); %s", what, remedy)

    def process(self, frame: Frame) -> Frame | None:
        b = self.bundle
        feeds = {b.rgb.name: to_input(frame.rgb, b.width, b.height, b.rgb.mean, b.rgb.std, scale=b.rgb.scale)}
        if b.depth is not None:
            hha = frame.hha
            if hha is None:
                raise ValueError(f"model {b.model_id} needs a '{b.depth_encoding}' depth input but frame.hha is "
                                 "missing: put an 'hha' stage before this one")
            ch = 1 if hha.ndim == 2 else hha.shape[2]
            if ch != b.depth.channels:
                raise ValueError(f"frame.hha has {ch} channels, model {b.model_id} expects {b.depth.channels} "
                                 f"({b.depth_encoding})")
            feeds[b.depth.name] = to_input(hha, b.width, b.height, b.depth.mean, b.depth.std, nearest=True,
                                           scale=b.depth.scale)
        out = self.session.run([b.output_name], feeds)[0]
        if b.output_kind == "labels":
            if out.size and int(out.max()) >= len(self.names):
                self.ctx.count("labels_out_of_table", 1)  # a class id the table does not have: no labels
                return None
            labels, conf = out[0].astype(np.uint8), None
        else:
            if not np.isfinite(out).all():
                # no labels from this frame: the sinks keep the last good one until it is too old,
                # so the hints stop instead of reporting "clear"
                self.ctx.count("nonfinite_output", 1)
                return None
            labels, conf = labels_from_logits(out, self.cfg.confidence)
        h, w = frame.shape
        labels = to_frame_size(labels, w, h)
        if conf is not None:
            conf = to_frame_size(conf, w, h)
        self._count(labels, frame.gt_labels)
        return frame.derive(labels=labels, confidence=conf)

    def _count(self, labels: np.ndarray, gt: np.ndarray | None) -> None:
        counts = np.bincount(labels.ravel(), minlength=len(self.names))
        for i, n in enumerate(self.names):
            self.ctx.count(f"pred_px_{n}", int(counts[i]))
        if gt is not None:
            tree = (gt >= TREE_FIRST) & (gt < len(self.names))
            self.ctx.count("gt_tree_px", int(tree.sum()))
            self.ctx.count("gt_tree_correct", int((tree & (labels == gt)).sum()))

    def close(self) -> None:
        self.session = None
