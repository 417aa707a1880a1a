"""One TOML file per run: [run] [data] [split] [model] [augment] [schedule].

Every key has a default; an unknown section or key is an error that names it, so a typo
cannot silently fall back to a default.
"""
from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

from .augment import AugmentConfig
from .data import SplitConfig
from .depth_encoding import CHANNELS, ENCODERS, NOISES
from .model_spec import ARCHS, LATE_FUSION, ModelSpec


@dataclass
class RunSection:
    name: str = "run"
    #: runs are written to OUT/NAME
    out: str = "runs"
    seed: int = 0
    #: auto = cuda when available, else cpu
    device: str = "auto"
    #: torch intra-op threads (0 = torch's default, one per core)
    threads: int = 0
    #: a checkpoint inside an epoch once this many minutes have passed since the last one
    #: (0 = none), so a stopped session loses at most this much training; resuming continues
    #: at the next batch and ends with the same weights as a run never stopped
    checkpoint_minutes: float = 10.0
    #: also one every this many batches (0 = none)
    checkpoint_batches: int = 0
    #: the layout of activations and weights: channels_last, contiguous (NCHW), or auto =
    #: channels_last for edge_lite on the CPU (measured faster there), contiguous otherwise (the
    #: SegNet family measured several times slower in channels_last). The same model either way;
    #: its float rounding differs, so a run keeps one layout for bit-identical resumes.
    memory_format: str = "auto"
    #: torch.compile the training forward (compiles once per phase and process, then faster
    #: steps where the backend pays; validation runs the plain model)
    compile: bool = False


@dataclass
class DataSection:
    root: str = ""
    width: int = 256
    height: int = 212
    num_classes: int = 6
    #: depth encoding of the depth input (see training.depth_encoding); "" = the architecture's default
    depth_encoding: str = ""
    #: noise applied to training depth on the fly: none or kinect
    noise: str = "none"
    #: noise applied to the evaluation depth (table3 trains and tests on noisy depth)
    eval_noise: str = "none"
    #: a folder (outside the repository) for the clean depth encoding of each frame, computed
    #: once and read back in later epochs and runs ("" = encode every time). Used only where no
    #: noise is drawn per sample: with data.noise the training encodings are computed afresh.
    cache: str = ""


#: ModelSpec's fields that a run derives rather than reads from [model]: num_classes from
#: data.num_classes, depth_channels from the depth encoding
SPEC_FROM_RUN = ("num_classes", "depth_channels")


def _model_spec(section, num_classes: int, depth_channels: int) -> ModelSpec:
    """The network a [model] section describes, for a run of these classes and depth channels."""
    return ModelSpec(num_classes=num_classes, depth_channels=depth_channels,
                     **{f.name: getattr(section, f.name) for f in dataclasses.fields(ModelSpec)
                        if f.name not in SPEC_FROM_RUN})


def _model_section() -> type:
    """[model] as a dataclass derived from ModelSpec, where its keys are typed and documented:
    the spec's fields less SPEC_FROM_RUN, arch with a default, then init_from, which says where
    the weights start rather than what the network is."""
    hints = typing.get_type_hints(ModelSpec)
    defaults = {"arch": "edge_lite"}
    keys = [(f.name, hints[f.name], field(default=defaults.get(f.name, f.default)))
            for f in dataclasses.fields(ModelSpec) if f.name not in SPEC_FROM_RUN]
    # a model.pt or a checkpoint whose tensors start the fused (async) or full (sync) model,
    # e.g. to fine-tune a finished run with a fine head; tensors the file lacks start fresh
    keys.append(("init_from", str, field(default="")))
    return dataclasses.make_dataclass("ModelSection", keys, namespace={
        "__module__": __name__, "__doc__": _model_section.__doc__, "spec": _model_spec})


ModelSection = _model_section()


@dataclass
class ScheduleSection:
    #: sync: the whole model at one rate; async: RGB net, depth net, then fused with 3 rates
    mode: str = "sync"
    epochs: int = 10
    epochs_rgb: int = 10
    epochs_depth: int = 10
    epochs_fused: int = 5
    batch_size: int = 4
    lr: float = 0.01
    #: fused phase of the asynchronous schedule: depth branch very small, RGB encoder small, rest larger
    lr_depth: float = 1e-4
    lr_rgb_encoder: float = 1e-3
    lr_rest: float = 1e-2
    #: sync mode with model.init_from: the rate of the tensors the file does not hold as they are
    #: (layers new to the model, and those made from a tensor of another shape: a kxk conv summed
    #: into 1x1, a 3x3 stem spread into 6x6), which start afresh while the rest is trained; 0 = lr
    lr_fresh: float = 0.0
    #: a step decay: from this epoch of each phase on, counting from 0 (0 = never; 3 = the fourth
    #: epoch on), every rate is multiplied by lr_drop_factor. A function of the epoch, so a resumed
    #: or extended run gets the same rates.
    lr_drop_epoch: int = 0
    lr_drop_factor: float = 0.1
    momentum: float = 0.9
    weight_decay: float = 1e-4
    #: median_frequency or none
    weighting: str = "median_frequency"
    num_workers: int = 0
    #: stop an epoch after this many steps (0 = the whole training set)
    max_steps_per_epoch: int = 0
    #: validate on at most this many of the validation frames per epoch, evenly spaced over the split
    #: so that every species and instance is in them (0 = all)
    val_frames: int = 0
    #: BatchNorm layers keep their running statistics and train only their affine part: for
    #: fine-tuning a trained model (e.g. one recovered from a bundle) with small batches
    freeze_bn: bool = False
    #: what trains: "all", or "fine_head": the full-resolution head alone (model.fine_head), every
    #: other layer keeping model.init_from's weights and BatchNorm statistics. A head whose widths
    #: or options differ from the file's starts fresh (a residual one then adds nothing yet to the
    #: stride-4 classifier's logits).
    trainable: str = "all"
    #: a trained model to learn from besides the labels ("" = labels only): a run's model.pt, or
    #: the file of `arborseg recover`. The loss is (1 - distill_weight) x cross-entropy +
    #: distill_weight x T^2 x KL(teacher || student) of the softmax at temperature T, per pixel.
    distill_from: str = ""
    distill_weight: float = 0.5
    distill_temperature: float = 2.0


TRAINABLE = ("all", "fine_head")


@dataclass
class TrainConfig:
    run: RunSection = field(default_factory=RunSection)
    data: DataSection = field(default_factory=DataSection)
    split: SplitConfig = field(default_factory=SplitConfig)
    model: ModelSection = field(default_factory=ModelSection)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    schedule: ScheduleSection = field(default_factory=ScheduleSection)

    @property
    def depth_encoding(self) -> str:
        if self.data.depth_encoding:
            return self.data.depth_encoding
        return {"rgb": "", "rgbd_early": "inverse_depth", "rgb_ha": "ha"}.get(self.model.arch, "hha")

    @property
    def depth_channels(self) -> int:
        return CHANNELS[self.depth_encoding] if self.depth_encoding else 0

    @property
    def model_spec(self) -> ModelSpec:
        return self.model.spec(self.data.num_classes, self.depth_channels)

    def validate(self) -> None:
        if not self.data.root:
            raise ValueError("data.root: missing: the dataset folder (a recording or a folder of recordings)")
        if self.schedule.lr_drop_epoch < 0 or not 0 < self.schedule.lr_drop_factor <= 1:
            raise ValueError(f"schedule.lr_drop_epoch: expected an epoch >= 0 (0 = never) and 0 < lr_drop_factor <= 1, "
                             f"got {self.schedule.lr_drop_epoch} and {self.schedule.lr_drop_factor}")
        if self.model.arch not in ARCHS:
            raise ValueError(f"model.arch: unknown {self.model.arch!r}; choose one of {', '.join(ARCHS)}")
        if self.model.depth_pool not in (1, 2, 4):
            raise ValueError(f"model.depth_pool: expected 1, 2 or 4, got {self.model.depth_pool}")
        if self.model.depth_pool != 1 and self.model.arch != "edge_lite":
            raise ValueError(f"model.depth_pool: only edge_lite's depth branch can be pooled, not {self.model.arch!r}'s")
        if self.model.fusion_kernel not in (1, 3):
            raise ValueError(f"model.fusion_kernel: expected 1 or 3, got {self.model.fusion_kernel}")
        if self.model.rgb_scale not in (1.0, 0.5) or (self.model.rgb_scale != 1.0 and not self.model.fine_head):
            raise ValueError(f"model.rgb_scale: expected 1.0, or 0.5 with model.fine_head = true; "
                             f"got {self.model.rgb_scale} (fine_head {str(self.model.fine_head).lower()})")
        if self.model.fine_head and self.model.arch != "edge_lite":
            raise ValueError(f"model.fine_head: only edge_lite has a stride-4 output to refine, not {self.model.arch!r}")
        if self.model.init_from and not Path(self.model.init_from).is_file():
            raise ValueError(f"model.init_from: {self.model.init_from} is not a file (a run's model.pt or a checkpoint)")
        if self.data.num_classes not in (4, 6):
            raise ValueError(f"data.num_classes: expected 6 or 4, got {self.data.num_classes}")
        if self.run.checkpoint_minutes < 0 or self.run.checkpoint_batches < 0:
            raise ValueError(f"run.checkpoint_minutes: expected >= 0 (0 = none), and checkpoint_batches >= 0; "
                             f"got {self.run.checkpoint_minutes} and {self.run.checkpoint_batches}")
        if self.run.memory_format not in ("auto", "channels_last", "contiguous"):
            raise ValueError(f"run.memory_format: expected auto, channels_last or contiguous, "
                             f"got {self.run.memory_format!r}")
        if self.run.threads < 0:
            raise ValueError(f"run.threads: expected >= 0 (0 = torch's default), got {self.run.threads}")
        if self.schedule.num_workers < 0:
            raise ValueError(f"schedule.num_workers: expected >= 0 (0 = load in the training process), "
                             f"got {self.schedule.num_workers}")
        if self.data.width < 8 or self.data.height < 8:
            raise ValueError(f"data.width: frames must be at least 8x8, got {self.data.width}x{self.data.height}")
        if self.depth_encoding and self.depth_encoding not in ENCODERS:
            raise ValueError(f"data.depth_encoding: unknown {self.depth_encoding!r}; choose one of {', '.join(ENCODERS)}")
        for key in ("noise", "eval_noise"):
            if getattr(self.data, key) not in NOISES:
                raise ValueError(f"data.{key}: unknown {getattr(self.data, key)!r}; choose one of {', '.join(NOISES)}")
        s = self.schedule
        if s.mode not in ("sync", "async"):
            raise ValueError(f"schedule.mode: expected sync or async, got {s.mode!r}")
        if s.mode == "async" and self.model.arch not in LATE_FUSION:
            raise ValueError(f"schedule.mode: async needs a late-fusion arch ({', '.join(LATE_FUSION)}), "
                             f"got {self.model.arch!r}")
        if s.trainable not in TRAINABLE:
            raise ValueError(f"schedule.trainable: expected {' or '.join(TRAINABLE)}, got {s.trainable!r}")
        if s.trainable == "fine_head" and not (self.model.fine_head and s.mode == "sync"):
            raise ValueError("schedule.trainable: fine_head trains the head of a trained model: it needs "
                             "model.fine_head = true and schedule.mode = \"sync\" (and model.init_from to run)")
        if s.distill_from and not Path(s.distill_from).is_file():
            raise ValueError(f"schedule.distill_from: {s.distill_from} is not a file (a run's model.pt or the "
                             f"file of arborseg recover)")
        if not (0 <= s.distill_weight <= 1 and s.distill_temperature > 0):
            raise ValueError(f"schedule.distill_weight: expected 0..1 and distill_temperature > 0, got "
                             f"{s.distill_weight} and {s.distill_temperature}")
        if s.weighting not in ("median_frequency", "none"):
            raise ValueError(f"schedule.weighting: expected median_frequency or none, got {s.weighting!r}")
        if s.batch_size < 1:
            raise ValueError(f"schedule.batch_size: expected >= 1, got {s.batch_size}")
        for k in ("lr", "lr_depth", "lr_rgb_encoder", "lr_rest", "lr_fresh"):
            if getattr(s, k) < 0:
                raise ValueError(f"schedule.{k}: must be >= 0, got {getattr(s, k)}")
        if s.lr_fresh and (s.mode != "sync" or not self.model.init_from):
            raise ValueError("schedule.lr_fresh: the rate of the tensors a start file lacks; it needs "
                             "schedule.mode = \"sync\" and model.init_from")
        try:
            self.model_spec.validate()
        except ValueError as exc:
            raise ValueError(f"model.{exc}") from None
        try:
            self.augment.validate()
        except ValueError as exc:
            raise ValueError(f"augment.{exc}") from None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _section(cls, data, name: str):
    """One [section], through the edge's schema reader (edge.config.build_dataclass): every key
    checked against the dataclass's type hints, unknown keys named, all mistakes at once."""
    from edge.config import ConfigError, build_dataclass

    if not isinstance(data, dict):
        raise ConfigError(f"[{name}]: expected a table of keys, got {data!r}")
    return build_dataclass(name, cls, data)


def merge_config(base: dict, over: dict) -> dict:
    """A copy of config dict ``base`` with ``over`` laid on it, section by section and key by key."""
    import copy

    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = merge_config(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def from_dict(d: dict, where: str = "config") -> TrainConfig:
    sections = {f.name: f.type for f in dataclasses.fields(TrainConfig)}
    types = {"run": RunSection, "data": DataSection, "split": SplitConfig, "model": ModelSection,
             "augment": AugmentConfig, "schedule": ScheduleSection}
    from edge.config import ConfigError

    for k in d:
        if k not in sections:
            raise ValueError(f"{where}: [{k}]: unknown section; known: {', '.join(sections)}")
    built, problems = {}, []
    for k, v in d.items():
        try:
            built[k] = _section(types[k], v, k)
        except ConfigError as exc:
            problems.extend(exc.messages)
    if problems:
        raise ValueError("\n".join(f"{where}: {m}" for m in problems))
    cfg = TrainConfig(**built)
    try:
        cfg.validate()
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    return cfg


def load(path: str | Path) -> TrainConfig:
    path = Path(path)
    try:
        d = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such config file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from None
    return from_dict(d, str(path))


def to_toml(d: dict) -> str:
    """Write the nested config dict back as TOML (flat sections of scalars and lists)."""
    import json

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        raise TypeError(f"cannot write {type(v).__name__} to TOML")

    out = []
    for sec, body in d.items():
        out.append(f"[{sec}]")
        for k, v in body.items():
            if v is not None:
                out.append(f"{k} = {val(v)}")
        out.append("")
    return "\n".join(out)
