"""Training: synchronous and the paper's asynchronous schedule, checkpoints, resume, DDP.

Run directory (OUT/NAME):
  config.toml           the run's configuration, as resolved (every key)
  class_weights.json    median-frequency weights and the pixel counts behind them
  metrics.json          one record per epoch and phase (loss, validation summary)
  confusion/PHASE-eNNN.json   validation confusion matrix per epoch
  checkpoints/PHASE-last.pt   written every epoch, and inside an epoch every run.checkpoint_minutes
                        (or run.checkpoint_batches) with the position in it; PHASE-final.pt once
                        the phase is done
  model.pt              the final model with everything export needs

A stop signal (SIGTERM as a service manager or a machine's shutdown sends it, SIGINT as Ctrl-C) is
honoured at the next batch boundary: the position is checkpointed and the run raises TrainingStopped, so
a stopped session loses the batch in flight, not the minutes since the last checkpoint. A signal within
StopSignals.REPEAT_S of the first is the same stop; a later one acts as it would have without the run
(the default: the process ends at once).

Phases: sync = ["full"]; async = ["rgb", "depth", "fused"]. Resume skips finished phases
and continues a phase where its last checkpoint stopped: after its last completed epoch,
or at the next batch of the epoch it stopped in. Every random draw is seeded from
(seed, phase, epoch[, index]) and the batch order of an epoch is a function of the same, so
a resumed run ends with the same weights as an uninterrupted one.

Throughput: each epoch's record in metrics.json has frames/s and the split of its time into
waiting for data and computing (forward, backward, step), summed over the sessions it took. A batch
during which the process was paused (SIGSTOP, Ctrl-Z) and continued is left out of the rate, its
time counted apart as paused_s.

DDP: started by torchrun (WORLD_SIZE > 1), gloo on CPU and nccl on CUDA. Each rank sees its
share of every epoch (DistributedSampler); rank 0 validates and writes.
"""
from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from edge.atomic import atomic_open, atomic_write
from edge.progress import Progress

from . import models
from .config import TrainConfig, to_toml
from .data import SampleConfig, class_table, index_frames, split, spread, summarize_refs
from .dataset import DepthCache, SegDataset
from .depth_encoding import depth_encoder, depth_noise, encoder_ranges
from .metrics import Evaluator
from .models.efficientnet_lite import stem_from_pooled
from .stopping import PauseCounter, StopSignals, TrainingStopped
from .weights import PixelCounter, median_frequency_weights

log = logging.getLogger("arborseg.train")
PHASE_SEED = {"full": 0, "rgb": 1, "depth": 2, "fused": 3}


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device_kind: str) -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist
    from datetime import timedelta

    if not dist.is_initialized():
        dist.init_process_group("nccl" if device_kind == "cuda" else "gloo", timeout=timedelta(minutes=10))
    return Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def pick_device(name: str, d: Dist) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("run.device: cuda requested but torch sees no CUDA device")
        return torch.device("cuda", d.local_rank)
    return torch.device(name)


def source_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or None
    except (OSError, subprocess.TimeoutExpired):
        return None


def memory_format(cfg: TrainConfig, device: torch.device) -> torch.memory_format:
    """run.memory_format as torch's; auto picks channels_last only where it was measured to pay:
    edge_lite (EfficientNet-Lite0's depthwise blocks) on the CPU."""
    name = cfg.run.memory_format
    if name == "auto":
        name = "channels_last" if cfg.model.arch == "edge_lite" and device.type == "cpu" else "contiguous"
    return torch.channels_last if name == "channels_last" else torch.contiguous_format


def phases_of(cfg: TrainConfig) -> list[tuple[str, int]]:
    s = cfg.schedule
    if s.mode == "sync":
        return [("full", s.epochs)]
    return [("rgb", s.epochs_rgb), ("depth", s.epochs_depth), ("fused", s.epochs_fused)]


def param_groups(phase: str, model, cfg: TrainConfig, fresh: frozenset = frozenset()) -> list[dict]:
    """The optimizer's groups. ``fresh``: names of the parameters model.init_from did not supply
    as they are, which train at schedule.lr_fresh when it is set."""
    s = cfg.schedule
    params = [(n, p) for n, p in model.named_parameters() if p.requires_grad or s.trainable != "fine_head"]
    if phase != "fused" and s.lr_fresh and any(n in fresh for n, _ in params):
        name = "fine_head" if s.trainable == "fine_head" else "all"
        return [g for g in ({"params": [p for n, p in params if n not in fresh], "lr": s.lr, "name": name},
                            {"params": [p for n, p in params if n in fresh], "lr": s.lr_fresh, "name": "fresh"})
                if g["params"]]
    if s.trainable == "fine_head":
        return [{"params": [p for _, p in params], "lr": s.lr, "name": "fine_head"}]
    if phase != "fused":
        return [{"params": list(model.parameters()), "lr": s.lr, "name": "all"}]
    g = model.lr_groups()
    rates = {"depth": s.lr_depth, "rgb_encoder": s.lr_rgb_encoder, "rest": s.lr_rest}
    return [{"params": g[k], "lr": rates[k], "name": k} for k in ("depth", "rgb_encoder", "rest") if g[k]]


def count_pixels(refs, readers, num_classes: int) -> PixelCounter:
    from edge.classes import six_to_four
    from edge.recording.codec import read_png

    pc = PixelCounter(num_classes)
    for r in refs:
        reader = readers[r.recording]
        lab = read_png(reader.path / reader.entries[r.index]["labels"], "label8")
        pc.add(six_to_four(lab) if num_classes == 4 else lab)
    return pc


class TrainingData:
    """The frames of a run and how a sample is made of them: the recordings, the train/test
    split, the depth encoding and noise, the depth cache and the input normalisation."""

    def __init__(self, cfg: TrainConfig, encoder=None, noise=None, eval_noise=None) -> None:
        self.cfg = cfg
        self.norm = models.input_normalisation(cfg.model.arch)
        enc_name = cfg.depth_encoding
        self.encoder = encoder if encoder is not None else (depth_encoder(enc_name) if enc_name else None)
        self.noise = noise if noise is not None else depth_noise(cfg.data.noise)
        self.eval_noise = eval_noise if eval_noise is not None else depth_noise(cfg.data.eval_noise)
        refs, self.readers = index_frames(cfg.data.root)
        self.train_refs, self.test_refs = split(refs, cfg.split)
        if not self.train_refs:
            raise ValueError(f"split: no training frames left in {cfg.data.root} "
                             f"(train_species={cfg.split.train_species}, test_instances={cfg.split.test_instances})")
        self.sample_cfg = SampleConfig(cfg.data.width, cfg.data.height, cfg.data.num_classes)
        # a cache keyed by the encoding's name: an encoder passed in as a callable has none
        self.depth_cache = (DepthCache(cfg.data.cache, self.readers, enc_name, encoder_ranges(enc_name),
                                       (cfg.data.width, cfg.data.height))
                            if cfg.data.cache and enc_name and encoder is None else None)
        if self.depth_cache is not None and self.noise is not None:
            log.info("data.cache: data.noise = %s draws new noise per sample, so training encodes its depth "
                     "afresh; validation reads the cache", cfg.data.noise)

    def dataset(self, refs, train: bool) -> SegDataset:
        return SegDataset(refs, self.readers, self.sample_cfg, self.encoder,
                          self.noise if train else self.eval_noise, self.norm,
                          self.cfg.augment if train else None, self.cfg.run.seed, self.depth_cache)


class Trainer:
    def __init__(self, cfg: TrainConfig, run_dir: str | Path | None = None, encoder=None, noise=None,
                 eval_noise=None, progress: bool = True) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir or Path(cfg.run.out) / cfg.run.name)
        self.dist = init_distributed("cuda" if cfg.run.device == "cuda" or (
            cfg.run.device == "auto" and torch.cuda.is_available()) else "cpu")
        self.device = pick_device(cfg.run.device, self.dist)
        self.memory_format = memory_format(cfg, self.device)
        if cfg.run.threads:
            torch.set_num_threads(cfg.run.threads)
        self.spec = cfg.model_spec
        self.table = class_table(cfg.data.num_classes)
        self.data = TrainingData(cfg, encoder, noise, eval_noise)
        self.train_refs, self.test_refs = self.data.train_refs, self.data.test_refs
        self.progress = progress and self.dist.main
        #: per phase, the parameters model.init_from did not supply as they are (schedule.lr_fresh)
        self.fresh: dict[str, frozenset] = {}
        s = cfg.schedule
        if s.trainable == "fine_head" and not cfg.model.init_from:
            raise ValueError("schedule.trainable: fine_head trains the head of a trained model: set model.init_from")
        self.teacher = Teacher(Path(s.distill_from), s.distill_weight, s.distill_temperature, self.device,
                               self.memory_format) if s.distill_from else None
        self.history: list[dict] = []
        self.ddp_checksums: dict[str, list[float]] = {}
        self.stop = StopSignals()
        self.pauses = PauseCounter()

    # -- files -------------------------------------------------------------------------
    def prepare_run_dir(self) -> None:
        if not self.dist.main:
            return
        (self.run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
        (self.run_dir / "confusion").mkdir(exist_ok=True)
        (self.run_dir / "config.toml").write_text(to_toml(self.cfg.to_dict()))
        mp = self.run_dir / "metrics.json"
        if mp.exists():
            self.history = json.loads(mp.read_text()).get("epochs", [])

    def write_metrics(self, extra: dict | None = None) -> None:
        if not self.dist.main:
            return
        body = {"run": self.cfg.run.name, "world_size": self.dist.world, "epochs": self.history, **(extra or {})}
        _atomic_json(self.run_dir / "metrics.json", body)

    def class_weights(self) -> torch.Tensor | None:
        if self.cfg.schedule.weighting == "none":
            return None
        path = self.run_dir / "class_weights.json"
        if path.exists():
            w = json.loads(path.read_text())["weights"]
        else:
            pc = count_pixels(self.train_refs, self.data.readers, self.cfg.data.num_classes)
            w = median_frequency_weights(pc.class_pixels, pc.image_pixels).tolist()
            if self.dist.main:
                _atomic_json(path, {"classes": list(self.table.names), "weights": w,
                                    "class_pixels": pc.class_pixels.tolist(),
                                    "image_pixels": pc.image_pixels.tolist()})
        return torch.tensor(w, dtype=torch.float32, device=self.device)

    def ckpt(self, phase: str, kind: str) -> Path:
        return self.run_dir / "checkpoints" / f"{phase}-{kind}.pt"

    def save_model(self, model, report: dict | None) -> None:
        meta = model_meta(self.cfg, self.spec, self.table, self.data, report)
        _atomic_torch(self.run_dir / "model.pt", {"meta": meta, "model": model.state_dict()})

    # -- data ----------------------------------------------------------------------------
    def dataset(self, refs, train: bool) -> SegDataset:
        return self.data.dataset(refs, train)

    def loader(self, ds: SegDataset, phase: str, epoch: int, skip_batches: int = 0):
        """The epoch's batches in their seeded order, the first ``skip_batches`` left out
        (resuming inside an epoch) without loading them."""
        return epoch_loader(ds, self.cfg, self.dist, self.device, phase, epoch, skip_batches)

    # -- phases --------------------------------------------------------------------------
    def new_model(self, phase: str, done: dict):
        torch.manual_seed(self.cfg.run.seed * 1000 + PHASE_SEED[phase])
        if phase == "full":
            return models.build(self.spec)
        if phase in ("rgb", "depth"):
            return models.build_single(self.spec, phase)
        return models.fuse(self.spec, done["rgb"], done["depth"])

    def start_model(self, phase: str, done: dict):
        """The phase's model before training; model.init_from seeds the fused or full model
        (a checkpoint of this phase, when there is one, replaces it afterwards)."""
        model = self.new_model(phase, done)
        head_only = self.cfg.schedule.trainable == "fine_head"
        if phase in ("fused", "full") and self.cfg.model.init_from:
            reshaped: list[str] = []
            fresh = init_from_file(model, Path(self.cfg.model.init_from), fresh_prefix=FINE_HEAD if head_only else "",
                                   reshaped=reshaped)
            # a tensor made from one of another shape is a new layer's start, not a trained layer
            self.fresh[phase] = frozenset(fresh) | frozenset(reshaped)
            log.info("model.init_from %s: %d tensors start fresh%s", self.cfg.model.init_from, len(fresh),
                     f" ({', '.join(fresh[:6])}{' ...' if len(fresh) > 6 else ''})" if fresh else "")
        if head_only:
            for name, p in model.named_parameters():
                p.requires_grad_(name.startswith(FINE_HEAD))
        return model

    def run(self) -> dict:
        self.prepare_run_dir()
        drop, longest = self.cfg.schedule.lr_drop_epoch, max(n for _, n in phases_of(self.cfg))
        if drop >= longest > 0 and self.dist.main:
            log.warning("schedule.lr_drop_epoch = %d counts epochs from 0, and the longest phase has %d: "
                        "the rate never drops", drop, longest)
        weights = self.class_weights()
        done: dict = {}
        model = None
        self.stop.install(enabled=self.dist.world == 1)
        self.pauses.install()
        try:
            for phase, epochs in phases_of(self.cfg):
                model = self.start_model(phase, done)
                final = self.ckpt(phase, "final")
                if final.exists() and phase_complete(phase, self.ckpt(phase, "last"), final, epochs):
                    model.load_state_dict(torch.load(final, map_location="cpu", weights_only=True)["model"])
                    done[phase] = model
                    continue
                model = self.train_phase(phase, model, epochs, weights)
                done[phase] = model
            final_report = self.validate(model, "final", -1, save=False) if self.dist.main else None
            if self.dist.main:
                self.save_model(model, final_report)
                self.write_metrics({"final": final_report, **({"ddp_param_checksums": self.ddp_checksums}
                                                              if self.ddp_checksums else {})})
        finally:
            self.stop.restore()
            self.pauses.restore()
        if self.stop.signum is not None:
            # asked to stop during the last batch: the run is whole now, and the stop goes on to the caller
            signal.raise_signal(self.stop.signum)
        self.barrier()
        return {"run_dir": str(self.run_dir), "final": final_report}

    def barrier(self) -> None:
        if self.dist.world > 1:
            import torch.distributed as dist

            dist.barrier()

    def train_phase(self, phase: str, model, epochs: int, weights):
        model.to(self.device)
        model.to(memory_format=self.memory_format)
        opt = phase_optimizer(phase, model, self.cfg, self.fresh.get(phase, frozenset()))
        base_lr = [g["lr"] for g in opt.param_groups]
        last = self.ckpt(phase, "last")
        start, position = resume_phase(phase, last, model, opt)
        net = training_wrapper(model, self.cfg, self.dist, self.device)
        ds = self.dataset(self.train_refs, train=True)
        for epoch in range(start, epochs):
            set_epoch_rates(opt, base_lr, self.cfg.schedule, epoch)
            pos = self.train_epoch(net, opt, ds, phase, epoch, epochs, weights, model,
                                   position if position and position["epoch"] == epoch else None)
            position = None
            record = epoch_record(phase, epoch, pos, opt, self.dist.world)
            if self.dist.main:
                t0 = time.monotonic()
                record["val"] = self.validate(model, phase, epoch)
                record["val_seconds"] = round(time.monotonic() - t0, 3)
                log_epoch(record, epochs)
                _atomic_torch(last, {"phase": phase, "epoch": epoch, "model": model.state_dict(),
                                     "optimizer": opt.state_dict(), "rng": rng_state()})
                self.history = [h for h in self.history if (h["phase"], h["epoch"]) != (phase, epoch)] + [record]
                self.write_metrics()
            self.barrier()
        if self.dist.world > 1:
            self.ddp_checksums[phase] = gather_checksums(model, self.device, self.dist.world)
        if self.dist.main:
            _atomic_torch(self.ckpt(phase, "final"), {"phase": phase, "model": model.state_dict(),
                                                      "epochs": max(start, epochs)})
            self.write_metrics({"ddp_param_checksums": self.ddp_checksums} if self.ddp_checksums else None)
        self.barrier()
        return model.cpu()

    def train_epoch(self, net, opt, ds, phase, epoch, epochs, weights, model=None, resume: dict | None = None):
        """One epoch, or its rest from ``resume`` (a checkpoint's position); returns the
        position at its end: batches, steps, loss sum, samples and the seconds it took."""
        net.train()
        if self.cfg.schedule.freeze_bn:
            for m in net.modules():
                if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                    m.eval()
        if self.cfg.schedule.trainable == "fine_head":
            for name, m in (model or net).named_children():
                if name != FINE_HEAD.rstrip("."):
                    m.eval()  # frozen layers keep their BatchNorm statistics too
        pos = epoch_start(epoch, resume, self.cfg.schedule.batch_size, self.dist.world)
        dl = self.loader(ds, phase, epoch, skip_batches=pos["batches"])
        full = pos["batches"] + len(dl)
        limit = self.cfg.schedule.max_steps_per_epoch
        n = min(len(dl), max(0, limit - pos["steps"])) if limit else len(dl)
        bar = Progress(n, label=f"{phase} {epoch + 1}/{epochs}", unit="batches", enabled=self.progress,
                       min_interval_s=1.0, leave=False)
        clock = EpochClock(pos, lambda: self.pauses.count)
        for batch in dl:
            if limit and pos["steps"] >= limit:
                break
            clock.batch_ready()
            pos["batches"] += 1
            loss, samples = train_step(net, opt, batch, weights, self.device, self.memory_format, self.teacher)
            if loss is not None:  # an all-void batch has no loss (0/0) and no step
                pos.update(loss_sum=pos["loss_sum"] + loss, steps=pos["steps"] + 1,
                           samples=pos["samples"] + samples)
                bar.set_postfix(loss=f"{pos['loss_sum'] / pos['steps']:.3f}")
                bar.update(1)
            clock.step_done(samples)
            written = self.checkpoint_if_due(net if model is None else model, opt, phase, pos, clock, full, limit)
            if self.stop.signum is not None and not epoch_done(pos, full, limit):
                if not written:
                    self.checkpoint_position(net if model is None else model, opt, phase, pos, clock, full)
                bar.close()
                raise TrainingStopped(self.stop.signum, phase, pos["epoch"], epochs, pos["batches"], full,
                                      self.ckpt(phase, "last"))
        bar.close()
        clock.store(pos)
        return pos

    def checkpoint_if_due(self, model, opt, phase: str, pos: dict, clock: EpochClock, full: int, limit: int) -> bool:
        """A checkpoint inside the epoch, holding the position after the batch just done, when
        run.checkpoint_batches or run.checkpoint_minutes says so (not at the epoch's end, which
        writes its own); whether it wrote one."""
        r = self.cfg.run
        if not self.dist.main or epoch_done(pos, full, limit):
            return False
        by_batches = r.checkpoint_batches and pos["batches"] % r.checkpoint_batches == 0
        by_time = r.checkpoint_minutes and clock.since_checkpoint() >= 60 * r.checkpoint_minutes
        if not (by_batches or by_time):
            return False
        self.checkpoint_position(model, opt, phase, pos, clock, full)
        return True

    def checkpoint_position(self, model, opt, phase: str, pos: dict, clock: EpochClock, full: int) -> None:
        """PHASE-last.pt with the position after the batch just done."""
        clock.store(pos)
        _atomic_torch(self.ckpt(phase, "last"), {"phase": phase, "epoch": pos["epoch"] - 1,
                                                 "model": unwrapped(model).state_dict(),
                                                 "optimizer": opt.state_dict(), "position": dict(pos),
                                                 "rng": rng_state()})
        clock.checkpointed()
        tp = throughput(pos, self.dist.world)
        log.info("checkpoint: %s epoch %d, batch %d of %d (%.2f frames/s so far)", phase, pos["epoch"] + 1,
                 pos["batches"], full, tp["frames_per_s"] or 0.0)

    # -- validation ------------------------------------------------------------------------
    def validate(self, model, phase: str, epoch: int, save: bool = True, refs=None) -> dict | None:
        refs = self.test_refs if refs is None else refs
        if self.cfg.schedule.val_frames:
            refs = spread(refs, self.cfg.schedule.val_frames)
        if not refs:
            return None
        model.to(self.device)
        rep = evaluate_frames(model, self.dataset(refs, train=False), refs, {r.species for r in self.train_refs},
                              self.table.names, self.cfg.schedule.batch_size, self.device, self.memory_format)
        if save and self.dist.main:
            _atomic_json(self.run_dir / "confusion" / f"{phase}-e{epoch:03d}.json",
                         {"phase": phase, "epoch": epoch, "classes": list(self.table.names),
                          "confusion": rep["confusion"]})
        return rep


# -- the parts of a phase --------------------------------------------------------------------
def epoch_done(pos: dict, full: int, limit: int) -> bool:
    """Whether the batch just done was the epoch's last (its end writes its own checkpoint)."""
    return pos["batches"] >= full or bool(limit and pos["steps"] >= limit)


def phase_complete(phase: str, last: Path, final: Path, epochs: int) -> bool:
    """Whether a phase with a final checkpoint is done: a finished phase is trained further when
    the config now asks for more epochs than it has."""
    if not last.exists():
        return True
    done_epochs = int(torch.load(last, map_location="cpu", weights_only=True)["epoch"]) + 1
    if done_epochs < epochs:
        log.info("phase %s has %d of %d epochs: training it further", phase, done_epochs, epochs)
        return False
    # An extension stopped before its end leaves the shorter phase's final behind: the
    # final must hold the last epoch's weights, else it is written again from the last.
    held = torch.load(final, map_location="cpu", weights_only=True).get("epochs")
    if held is not None:
        return int(held) == done_epochs
    return final.stat().st_mtime >= last.stat().st_mtime  # finals written before "epochs" was kept


def phase_optimizer(phase: str, model, cfg: TrainConfig, fresh: frozenset = frozenset()) -> torch.optim.SGD:
    s = cfg.schedule
    groups = param_groups(phase, model, cfg, fresh)
    return torch.optim.SGD([{k: v for k, v in g.items()} for g in groups], lr=s.lr, momentum=s.momentum,
                           weight_decay=s.weight_decay)


def resume_phase(phase: str, last: Path, model, opt) -> tuple[int, dict | None]:
    """Load the phase's last checkpoint, when there is one, into ``model``, ``opt`` and torch's
    generators; returns the first epoch to train and the position inside it (None: from its start)."""
    if not last.exists():
        return 0, None
    state = torch.load(last, map_location="cpu", weights_only=True)
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    start = int(state["epoch"]) + 1
    position = state.get("position")
    set_rng_state(state.get("rng"))
    if position:
        log.info("resuming phase %s in epoch %d after batch %d", phase, start + 1, position["batches"])
    else:
        log.info("resuming phase %s after epoch %d", phase, start)
    return start, position


def training_wrapper(model, cfg: TrainConfig, d: Dist, device: torch.device):
    """What the epoch loop calls: the model, under DDP with several processes and under
    torch.compile with run.compile."""
    net = model
    if d.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        net = DDP(model, device_ids=[device.index] if device.type == "cuda" else None)
    if cfg.run.compile:
        net = torch.compile(net)
    return net


def unwrapped(model):
    """The plain model under a DDP or torch.compile wrapper, whose keys a checkpoint holds."""
    while hasattr(model, "_orig_mod") or hasattr(model, "module"):
        model = getattr(model, "_orig_mod", None) or model.module
    return model


def set_epoch_rates(opt, base_lr: list[float], s, epoch: int) -> None:
    """The step decay of schedule ``s`` at ``epoch``, from the config rather than the checkpoint:
    a resumed run may change the schedule."""
    drop = s.lr_drop_factor if s.lr_drop_epoch and epoch >= s.lr_drop_epoch else 1.0
    for g, lr in zip(opt.param_groups, base_lr):
        g["lr"] = lr * drop


def epoch_loader(ds: SegDataset, cfg: TrainConfig, d: Dist, device: torch.device, phase: str, epoch: int,
                 skip_batches: int = 0):
    """An epoch's batches in their seeded order, the first ``skip_batches`` left out without loading them."""
    from torch.utils.data import DataLoader, DistributedSampler, RandomSampler

    seed = cfg.run.seed * 1000 + PHASE_SEED[phase]
    ds.set_epoch(epoch)
    bs = cfg.schedule.batch_size
    kw = {"num_workers": cfg.schedule.num_workers, "pin_memory": device.type == "cuda"}
    if d.world > 1:
        sampler = DistributedSampler(ds, d.world, d.rank, shuffle=True, seed=seed)
        sampler.set_epoch(epoch)
        return DataLoader(ds, bs, sampler=SkipSampler(sampler, skip_batches * bs), **kw)
    g = torch.Generator().manual_seed(seed * 100_003 + epoch)
    # the loader draws its worker seed from g, then the sampler its permutation: the same
    # draws in the same order as DataLoader(shuffle=True, generator=g)
    return DataLoader(ds, bs, sampler=SkipSampler(RandomSampler(ds, generator=g), skip_batches * bs),
                      generator=g, **kw)


#: the pause totals of an epoch's position (EpochClock) before any pause
NO_PAUSES = {"paused_batches": 0, "paused_samples": 0, "paused_s": 0.0}


def epoch_start(epoch: int, resume: dict | None, batch_size: int, world: int) -> dict:
    """The position an epoch's loop starts from: its beginning, or a checkpoint's ``resume``
    (which must have been made with the same batch size and process count)."""
    if resume is None:
        return {"epoch": epoch, "batches": 0, "steps": 0, "loss_sum": 0.0, "samples": 0, "seconds": 0.0,
                "data_s": 0.0, "compute_s": 0.0, "checkpoint_s": 0.0, **NO_PAUSES, "sessions": 1,
                "batch_size": batch_size, "world": world}
    if (resume["batch_size"], resume["world"]) != (batch_size, world):
        raise ValueError(f"resume: the checkpoint stopped inside epoch {epoch} with schedule.batch_size "
                         f"{resume['batch_size']} on {resume['world']} process(es), this run has {batch_size} on "
                         f"{world}: the rest of the epoch would be other batches. Resume with the same batch size "
                         f"and process count (change them at an epoch's end)")
    # a checkpoint from a run of an earlier release holds no pause keys
    return {**NO_PAUSES, **resume, "sessions": int(resume["sessions"]) + 1}


def train_step(net, opt, batch, weights, device: torch.device, memory: torch.memory_format,
               teacher: "Teacher | None" = None) -> tuple[float | None, int]:
    """One optimiser step on ``batch``: its loss and number of samples; (None, 0) and no step
    for a batch whose labels are all void."""
    labels = batch["labels"].to(device)
    if not (labels != 255).any():
        return None, 0
    rgb, depth = batch["rgb"].to(device, memory_format=memory), batch["depth"].to(device, memory_format=memory)
    logits = net(rgb, depth)
    loss = F.cross_entropy(logits, labels, weight=weights, ignore_index=255)
    if teacher is not None:
        loss = (1 - teacher.weight) * loss + teacher.weight * teacher.loss(logits, rgb, depth)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return float(loss.detach()), labels.shape[0]


class Teacher:
    """A trained model whose softened predictions the student also learns (schedule.distill_from)."""

    def __init__(self, path: Path, weight: float, temperature: float, device: torch.device,
                 memory: torch.memory_format) -> None:
        state = torch.load(path, map_location="cpu", weights_only=True)
        spec = (state.get("meta") or {}).get("spec") if isinstance(state, dict) else None
        if not isinstance(spec, dict) or not isinstance(state.get("model"), dict):
            raise ValueError(f"schedule.distill_from: {path} has no model spec (expected a run's model.pt or "
                             f"the file of arborseg recover)")
        self.net = models.build(models.ModelSpec(**{**spec, "pretrained": False}))
        self.net.load_state_dict(state["model"])
        self.net.eval().requires_grad_(False).to(device).to(memory_format=memory)
        self.weight, self.temperature = float(weight), float(temperature)

    def loss(self, student_logits: torch.Tensor, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        t = self.temperature
        with torch.no_grad():
            target = F.log_softmax(self.net(rgb, depth) / t, dim=1)
        kl = F.kl_div(F.log_softmax(student_logits / t, dim=1), target, reduction="none", log_target=True)
        return kl.sum(dim=1).mean() * t * t


def epoch_record(phase: str, epoch: int, pos: dict, opt, world: int) -> dict:
    """An epoch's entry in metrics.json, before validation."""
    return {"phase": phase, "epoch": epoch,
            "train_loss": pos["loss_sum"] / pos["steps"] if pos["steps"] else None,
            "steps": pos["steps"], "samples": pos["samples"],
            "lr": {g.get("name", str(i)): g["lr"] for i, g in enumerate(opt.param_groups)},
            "seconds": round(pos["seconds"], 3), "throughput": throughput(pos, world)}


def log_epoch(record: dict, epochs: int) -> None:
    tp, val = record["throughput"], record.get("val") or {}
    loss = record["train_loss"]
    log.info("%s epoch %d/%d: %d frames in %.0f s, %.2f frames/s (data %.0f%% of the time), loss %s, "
             "validation total %s in %.0f s", record["phase"], record["epoch"] + 1, epochs, record["samples"],
             record["seconds"], tp["frames_per_s"] or 0.0, 100 * (tp["data_share"] or 0.0),
             "-" if loss is None else f"{loss:.4f}",
             "-" if val.get("total_accuracy_tree") is None else f"{val['total_accuracy_tree']:.3f}",
             record.get("val_seconds", 0.0))


def gather_checksums(model, device: torch.device, world: int) -> list[float]:
    """Every rank's parameter checksum: DDP keeps the replicas identical, so they must agree."""
    import torch.distributed as dist

    local = torch.tensor([float(sum(p.detach().double().sum() for p in model.parameters()))],
                         dtype=torch.float64, device=device)
    out = [torch.zeros_like(local) for _ in range(world)]
    dist.all_gather(out, local)
    return [float(t.item()) for t in out]


# -- validation and the final model ----------------------------------------------------------
@torch.no_grad()
def predict(model, batch, device: torch.device, memory: torch.memory_format) -> np.ndarray:
    model.eval()
    logits = model(batch["rgb"].to(device, memory_format=memory), batch["depth"].to(device, memory_format=memory))
    return logits.argmax(1).cpu().numpy().astype(np.uint8)


def evaluate_frames(model, ds: SegDataset, refs, train_species: set[str], class_names, batch_size: int,
                    device: torch.device, memory: torch.memory_format) -> dict:
    """The evaluation report of ``model`` on the frames ``refs`` (dataset ``ds``), their species
    grouped into those trained on and the rest."""
    from torch.utils.data import DataLoader

    ev = Evaluator(list(class_names))
    for batch in DataLoader(ds, batch_size, shuffle=False):
        pred = predict(model, batch, device, memory)
        for k, i in enumerate(batch["index"].tolist()):
            group = "in_species" if refs[i].species in train_species else "out_of_species"
            ev.add(batch["labels"][k].numpy().astype(np.uint8), pred[k], group)
    return ev.report()


def model_meta(cfg: TrainConfig, spec: models.ModelSpec, table, data: TrainingData, report: dict | None) -> dict:
    """What model.pt holds besides the weights: everything export needs."""
    enc = cfg.depth_encoding
    return {
        "spec": vars(spec),
        "inputs": list(spec.inputs),
        "classes": table.to_dict(),
        "normalisation": data.norm,
        "train_size": [cfg.data.width, cfg.data.height],
        "depth_encoding": {"name": enc or None, "channels": cfg.depth_channels,
                           "ranges": encoder_ranges(enc) if enc else None},
        "noise": cfg.data.noise,
        "schedule": cfg.schedule.mode,
        "weighting": cfg.schedule.weighting,
        "training_data": {"root": str(cfg.data.root), "train": summarize_refs(data.train_refs),
                          "test": summarize_refs(data.test_refs)},
        "metrics": _brief(report),
        "source_commit": source_commit(),
        "run": cfg.run.name,
    }


def _brief(rep: dict | None) -> dict | None:
    if rep is None:
        return None
    return {k: rep[k] for k in ("recall", "iou", "miou", "total_accuracy_tree", "pixel_accuracy", "images")}


class SkipSampler:
    """The indices of ``sampler`` after its first ``skip``: the rest of an epoch's order."""

    def __init__(self, sampler, skip: int) -> None:
        self.sampler, self.skip = sampler, skip

    def __iter__(self):
        import itertools

        return itertools.islice(iter(self.sampler), self.skip, None)

    def __len__(self) -> int:
        return max(0, len(self.sampler) - self.skip)


class EpochClock:
    """The seconds of an epoch's loop, split into waiting for a batch (loading, decoding,
    encoding, augmenting), computing (forward, backward, step) and writing checkpoints;
    continued from a resumed position's totals. ``pauses`` reads how often the process has been
    continued after a pause: a batch during which that count changed is paused time, and it and its
    samples stay out of the rate."""

    def __init__(self, pos: dict, pauses=lambda: 0) -> None:
        self.data_s, self.compute_s, self.checkpoint_s = pos["data_s"], pos["compute_s"], pos["checkpoint_s"]
        self.paused_batches, self.paused_samples, self.paused_s = (pos["paused_batches"], pos["paused_samples"],
                                                                   pos["paused_s"])
        self.seconds = pos["seconds"]
        self.start = self.mark = self.saved = time.monotonic()
        self._pauses, self._pauses_seen, self._batch_data_s = pauses, pauses(), 0.0

    def batch_ready(self) -> None:
        now = time.monotonic()
        self._batch_data_s = now - self.mark
        self.mark = now

    def step_done(self, samples: int) -> None:
        now = time.monotonic()
        compute_s, self.mark = now - self.mark, now
        seen = self._pauses()
        if seen != self._pauses_seen:
            self._pauses_seen = seen
            self.paused_batches += 1
            self.paused_samples += samples
            self.paused_s += self._batch_data_s + compute_s
        else:
            self.data_s += self._batch_data_s
            self.compute_s += compute_s

    def checkpointed(self) -> None:
        now = time.monotonic()
        self.checkpoint_s += now - self.mark
        self.mark = self.saved = now

    def since_checkpoint(self) -> float:
        return time.monotonic() - self.saved

    def store(self, pos: dict) -> None:
        pos.update(data_s=self.data_s, compute_s=self.compute_s, checkpoint_s=self.checkpoint_s,
                   paused_batches=self.paused_batches, paused_samples=self.paused_samples, paused_s=self.paused_s,
                   seconds=self.seconds + time.monotonic() - self.start)


def throughput(pos: dict, world: int = 1) -> dict:
    """Training frames/s of an epoch (all processes together) and where its time went; the batches
    the process was paused in are out of the rate (``paused_s``)."""
    busy = pos["data_s"] + pos["compute_s"]
    timed = pos["samples"] - pos.get("paused_samples", 0)
    return {"frames_per_s": round(timed * world / busy, 3) if busy > 0 and timed > 0 else None,
            "data_s": round(pos["data_s"], 3), "compute_s": round(pos["compute_s"], 3),
            "data_share": round(pos["data_s"] / busy, 3) if busy > 0 else None,
            "checkpoint_s": round(pos["checkpoint_s"], 3), "paused_batches": pos.get("paused_batches", 0),
            "paused_s": round(pos.get("paused_s", 0.0), 3), "sessions": pos["sessions"]}


def rng_state() -> dict:
    """torch's global generators: nothing in training draws from them today, but a model with
    dropout would, and a resumed run must continue their streams."""
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict | None) -> None:
    if not state:
        return
    torch.set_rng_state(state["torch"])
    cuda = state.get("cuda")
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)


def _atomic_json(path: Path, obj) -> None:
    atomic_write(path, json.dumps(obj, indent=1))


def _atomic_torch(path: Path, obj) -> None:
    with atomic_open(path) as f:
        torch.save(obj, f)


#: the fine head's parameter prefix in FineLateFusion (schedule.trainable = "fine_head")
FINE_HEAD = "refine."


def init_from_file(model: torch.nn.Module, path: Path, fresh_prefix: str = "",
                   reshaped: list | None = None) -> list[str]:
    """Copy the tensors of ``path`` (a run's model.pt, a PHASE-*.pt checkpoint or a bare state
    dict) into ``model``; returns the model's keys the file lacks, which keep their fresh
    values. A key the model does not have, or a shape that differs, is an error that names it:
    the file is then of another architecture. With ``fresh_prefix``, the module under it is
    taken from the file only when every one of its tensors fits; otherwise all of it starts fresh
    (a head of other widths than the file's). ``reshaped``, when given, receives the keys made
    from a tensor of another shape (a kxk kernel summed into 1x1, a 3x3 stem spread into 6x6)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated or foreign file: torch raises pickle/zip errors of many kinds
        raise ValueError(f"model.init_from: {path} is not a readable torch file ({type(exc).__name__}: {exc})") from None
    if isinstance(state, dict) and isinstance(state.get("model"), dict):
        state = state["model"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"model.init_from: {path} holds no state dict (expected a model.pt or a checkpoint)")
    own = model.state_dict()
    if fresh_prefix:
        under = [k for k in state if k.startswith(fresh_prefix)]
        if any(k not in own or state[k].shape != own[k].shape for k in under):
            log.info("model.init_from: %s differs from this model's: it starts fresh", fresh_prefix.rstrip("."))
            state = {k: v for k, v in state.items() if not k.startswith(fresh_prefix)}
    extra = sorted(set(state) - set(own))
    if extra:
        raise ValueError(f"model.init_from: {path} has {len(extra)} tensors this model lacks "
                         f"({', '.join(extra[:4])}{' ...' if len(extra) > 4 else ''}): another architecture?")
    for k, v in list(state.items()):
        if v.shape == own[k].shape:
            continue
        if v.ndim == 4 and own[k].shape == (*v.shape[:2], 1, 1):
            # a kxk conv into a 1x1 slot: the sum over its taps answers a locally constant
            # input as the kxk did, so a model whose fusion conv shrinks starts close to the old one
            state[k] = v.sum(dim=(2, 3), keepdim=True)
            if reshaped is not None:
                reshaped.append(k)
            log.info("model.init_from: %s: %dx%d kernel summed into 1x1", k, v.shape[2], v.shape[3])
            continue
        if v.ndim == 4 and v.shape[-2:] == (3, 3) and own[k].shape == (*v.shape[:2], 6, 6):
            # the 3x3 stride-2 stem after a 2x2 block mean, as the 6x6 stride-4 stem that
            # replaces both (model.rgb_downsample = "conv"): the same function to start from
            state[k] = stem_from_pooled(v)
            if reshaped is not None:
                reshaped.append(k)
            log.info("model.init_from: %s: 3x3 stem after the 2x2 mean spread into 6x6", k)
            continue
        raise ValueError(f"model.init_from: {path}: {k} has shape {tuple(v.shape)}, this model {tuple(own[k].shape)}")
    model.load_state_dict(state, strict=False)
    return sorted(set(own) - set(state))


def load_model(run_dir: str | Path):
    """(model in eval mode, meta) from a run directory's model.pt."""
    path = Path(run_dir) / "model.pt"
    if not path.exists():
        raise ValueError(f"{path}: no model.pt (has the run finished? train it with 'arborseg train')")
    state = torch.load(path, map_location="cpu", weights_only=True)
    meta = state["meta"]
    spec = models.ModelSpec(**{**meta["spec"], "pretrained": False})
    model = models.build(spec)
    model.load_state_dict(state["model"])
    model.eval()
    return model, meta
