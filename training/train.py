"""Training: synchronous and the paper's asynchronous schedule, checkpoints, resume, DDP.

Run directory (OUT/NAME):
  config.toml           the run's configuration, as resolved (every key)
  class_weights.json    median-frequency weights and the pixel counts behind them
  metrics.json          one record per epoch and phase (loss, validation summary)
  confusion/PHASE-eNNN.json   validation confusion matrix per epoch
  checkpoints/PHASE-last.pt   written every epoch; PHASE-final.pt once the phase is done
  model.pt              the final model with everything export needs

Phases: sync = ["full"]; async = ["rgb", "depth", "fused"]. Resume skips finished phases
and restarts a phase after its last completed epoch. Every random draw is seeded from
(seed, phase, epoch[, index]), so a resumed run ends with the same weights as an
uninterrupted one.

DDP: started by torchrun (WORLD_SIZE > 1), gloo on CPU and nccl on CUDA. Each rank sees its
share of every epoch (DistributedSampler); rank 0 validates and writes.
"""
from __future__ import annotations

import json
import logging
import os
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from edge.progress import Progress

from . import models
from .config import TrainConfig, to_toml
from .data import SampleConfig, class_table, index_frames, split, summarize_refs
from .dataset import SegDataset
from .depth_encoding import depth_encoder, depth_noise, encoder_ranges
from .metrics import Evaluator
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


def spec_of(cfg: TrainConfig) -> models.ModelSpec:
    return models.ModelSpec(cfg.model.arch, cfg.data.num_classes, cfg.depth_channels, cfg.model.width_mult,
                            cfg.model.pretrained, cfg.model.depth_pool, cfg.model.fine_head,
                            cfg.model.fusion_kernel, cfg.model.rgb_scale)


def phases_of(cfg: TrainConfig) -> list[tuple[str, int]]:
    s = cfg.schedule
    if s.mode == "sync":
        return [("full", s.epochs)]
    return [("rgb", s.epochs_rgb), ("depth", s.epochs_depth), ("fused", s.epochs_fused)]


def param_groups(phase: str, model, cfg: TrainConfig) -> list[dict]:
    s = cfg.schedule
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


class Trainer:
    def __init__(self, cfg: TrainConfig, run_dir: str | Path | None = None, encoder=None, noise=None,
                 eval_noise=None, progress: bool = True) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir or Path(cfg.run.out) / cfg.run.name)
        self.dist = init_distributed("cuda" if cfg.run.device == "cuda" or (
            cfg.run.device == "auto" and torch.cuda.is_available()) else "cpu")
        self.device = pick_device(cfg.run.device, self.dist)
        if cfg.run.threads:
            torch.set_num_threads(cfg.run.threads)
        self.spec = spec_of(cfg)
        self.table = class_table(cfg.data.num_classes)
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
        self.progress = progress and self.dist.main
        self.history: list[dict] = []
        self.ddp_checksums: dict[str, list[float]] = {}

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
            pc = count_pixels(self.train_refs, self.readers, self.cfg.data.num_classes)
            w = median_frequency_weights(pc.class_pixels, pc.image_pixels).tolist()
            if self.dist.main:
                _atomic_json(path, {"classes": list(self.table.names), "weights": w,
                                    "class_pixels": pc.class_pixels.tolist(),
                                    "image_pixels": pc.image_pixels.tolist()})
        return torch.tensor(w, dtype=torch.float32, device=self.device)

    # -- data ----------------------------------------------------------------------------
    def dataset(self, refs, train: bool) -> SegDataset:
        return SegDataset(refs, self.readers, self.sample_cfg, self.encoder,
                          self.noise if train else self.eval_noise, self.norm,
                          self.cfg.augment if train else None, self.cfg.run.seed)

    def loader(self, ds: SegDataset, phase: str, epoch: int):
        from torch.utils.data import DataLoader, DistributedSampler

        seed = self.cfg.run.seed * 1000 + PHASE_SEED[phase]
        ds.set_epoch(epoch)
        if self.dist.world > 1:
            sampler = DistributedSampler(ds, self.dist.world, self.dist.rank, shuffle=True, seed=seed)
            sampler.set_epoch(epoch)
            return DataLoader(ds, self.cfg.schedule.batch_size, sampler=sampler,
                              num_workers=self.cfg.schedule.num_workers)
        g = torch.Generator().manual_seed(seed * 100_003 + epoch)
        return DataLoader(ds, self.cfg.schedule.batch_size, shuffle=True, generator=g,
                          num_workers=self.cfg.schedule.num_workers)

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
        if phase in ("fused", "full") and self.cfg.model.init_from:
            fresh = init_from_file(model, Path(self.cfg.model.init_from))
            log.info("model.init_from %s: %d tensors start fresh%s", self.cfg.model.init_from, len(fresh),
                     f" ({', '.join(fresh[:6])}{' ...' if len(fresh) > 6 else ''})" if fresh else "")
        return model

    def ckpt(self, phase: str, kind: str) -> Path:
        return self.run_dir / "checkpoints" / f"{phase}-{kind}.pt"

    def run(self) -> dict:
        self.prepare_run_dir()
        weights = self.class_weights()
        done: dict = {}
        model = None
        for phase, epochs in phases_of(self.cfg):
            model = self.start_model(phase, done)
            final = self.ckpt(phase, "final")
            if final.exists() and self.phase_complete(phase, epochs):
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
        self.barrier()
        return {"run_dir": str(self.run_dir), "final": final_report}

    def phase_complete(self, phase: str, epochs: int) -> bool:
        """A finished phase is trained further when the config now asks for more epochs than it has."""
        last = self.ckpt(phase, "last")
        if not last.exists():
            return True
        done_epochs = int(torch.load(last, map_location="cpu", weights_only=True)["epoch"]) + 1
        if done_epochs < epochs:
            log.info("phase %s has %d of %d epochs: training it further", phase, done_epochs, epochs)
            return False
        # An extension stopped before its end leaves the shorter phase's final behind: the
        # final must hold the last epoch's weights, else it is written again from the last.
        final = self.ckpt(phase, "final")
        held = torch.load(final, map_location="cpu", weights_only=True).get("epochs")
        if held is not None:
            return int(held) == done_epochs
        return final.stat().st_mtime >= last.stat().st_mtime  # finals written before "epochs" was kept

    def barrier(self) -> None:
        if self.dist.world > 1:
            import torch.distributed as dist

            dist.barrier()

    def train_phase(self, phase: str, model, epochs: int, weights):
        model.to(self.device)
        groups = param_groups(phase, model, self.cfg)
        s = self.cfg.schedule
        opt = torch.optim.SGD([{k: v for k, v in g.items()} for g in groups], lr=s.lr, momentum=s.momentum,
                              weight_decay=s.weight_decay)
        base_lr = [g["lr"] for g in opt.param_groups]
        start = 0
        last = self.ckpt(phase, "last")
        if last.exists():
            state = torch.load(last, map_location="cpu", weights_only=True)
            model.load_state_dict(state["model"])
            opt.load_state_dict(state["optimizer"])
            start = int(state["epoch"]) + 1
            log.info("resuming phase %s after epoch %d", phase, start - 1)
        net = model
        if self.dist.world > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP

            net = DDP(model, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        ds = self.dataset(self.train_refs, train=True)
        for epoch in range(start, epochs):
            # from the config, not the checkpoint: a resumed run may change the schedule
            drop = s.lr_drop_factor if s.lr_drop_epoch and epoch >= s.lr_drop_epoch else 1.0
            for g, lr in zip(opt.param_groups, base_lr):
                g["lr"] = lr * drop
            t0 = time.monotonic()
            loss, steps, seen = self.train_epoch(net, opt, ds, phase, epoch, epochs, weights)
            record = {"phase": phase, "epoch": epoch, "train_loss": loss, "steps": steps, "samples": seen,
                      "lr": {g.get("name", str(i)): g["lr"] for i, g in enumerate(opt.param_groups)},
                      "seconds": round(time.monotonic() - t0, 3)}
            if self.dist.main:
                record["val"] = self.validate(model, phase, epoch)
                state = {"phase": phase, "epoch": epoch, "model": model.state_dict(), "optimizer": opt.state_dict()}
                _atomic_torch(last, state)
                self.history = [h for h in self.history if (h["phase"], h["epoch"]) != (phase, epoch)] + [record]
                self.write_metrics()
            self.barrier()
        if self.dist.world > 1:
            self.ddp_checksums[phase] = self.gather_checksums(model)
        if self.dist.main:
            _atomic_torch(self.ckpt(phase, "final"), {"phase": phase, "model": model.state_dict(),
                                                      "epochs": max(start, epochs)})
            self.write_metrics({"ddp_param_checksums": self.ddp_checksums} if self.ddp_checksums else None)
        self.barrier()
        return model.cpu()

    def gather_checksums(self, model) -> list[float]:
        """Every rank's parameter checksum: DDP keeps the replicas identical, so they must agree."""
        import torch.distributed as dist

        local = torch.tensor([float(sum(p.detach().double().sum() for p in model.parameters()))],
                             dtype=torch.float64, device=self.device)
        out = [torch.zeros_like(local) for _ in range(self.dist.world)]
        dist.all_gather(out, local)
        return [float(t.item()) for t in out]

    def train_epoch(self, net, opt, ds, phase, epoch, epochs, weights):
        net.train()
        if self.cfg.schedule.freeze_bn:
            for m in net.modules():
                if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                    m.eval()
        total, steps, seen = 0.0, 0, 0
        dl = self.loader(ds, phase, epoch)
        limit = self.cfg.schedule.max_steps_per_epoch
        n = min(len(dl), limit) if limit else len(dl)
        bar = Progress(n, label=f"{phase} {epoch + 1}/{epochs}", unit="batches", enabled=self.progress,
                       min_interval_s=1.0, leave=False)
        for batch in dl:
            if limit and steps >= limit:
                break
            labels = batch["labels"].to(self.device)
            if not (labels != 255).any():
                continue  # an all-void batch has no loss (0/0)
            logits = net(batch["rgb"].to(self.device), batch["depth"].to(self.device))
            loss = F.cross_entropy(logits, labels, weight=weights, ignore_index=255)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach())
            steps += 1
            seen += labels.shape[0]
            bar.set_postfix(loss=f"{total / steps:.3f}")
            bar.update(1)
        bar.close()
        return (total / steps if steps else None), steps, seen

    # -- validation ------------------------------------------------------------------------
    @torch.no_grad()
    def predict(self, model, batch) -> np.ndarray:
        model.eval()
        logits = model(batch["rgb"].to(self.device), batch["depth"].to(self.device))
        return logits.argmax(1).cpu().numpy().astype(np.uint8)

    def validate(self, model, phase: str, epoch: int, save: bool = True, refs=None) -> dict | None:
        from torch.utils.data import DataLoader

        refs = self.test_refs if refs is None else refs
        if self.cfg.schedule.val_frames:
            refs = refs[: self.cfg.schedule.val_frames]
        if not refs:
            return None
        model.to(self.device)
        ev = Evaluator(list(self.table.names))
        train_species = {r.species for r in self.train_refs}
        ds = self.dataset(refs, train=False)
        for batch in DataLoader(ds, self.cfg.schedule.batch_size, shuffle=False):
            pred = self.predict(model, batch)
            for k, i in enumerate(batch["index"].tolist()):
                group = "in_species" if refs[i].species in train_species else "out_of_species"
                ev.add(batch["labels"][k].numpy().astype(np.uint8), pred[k], group)
        rep = ev.report()
        if save and self.dist.main:
            _atomic_json(self.run_dir / "confusion" / f"{phase}-e{epoch:03d}.json",
                         {"phase": phase, "epoch": epoch, "classes": list(self.table.names),
                          "confusion": rep["confusion"]})
        return rep

    def save_model(self, model, report: dict | None) -> None:
        enc = self.cfg.depth_encoding
        meta = {
            "spec": vars(self.spec),
            "inputs": list(self.spec.inputs),
            "classes": self.table.to_dict(),
            "normalisation": self.norm,
            "train_size": [self.cfg.data.width, self.cfg.data.height],
            "depth_encoding": {"name": enc or None, "channels": self.cfg.depth_channels,
                               "ranges": encoder_ranges(enc) if enc else None},
            "noise": self.cfg.data.noise,
            "schedule": self.cfg.schedule.mode,
            "weighting": self.cfg.schedule.weighting,
            "training_data": {"root": str(self.cfg.data.root), "train": summarize_refs(self.train_refs),
                              "test": summarize_refs(self.test_refs)},
            "metrics": _brief(report),
            "source_commit": source_commit(),
            "run": self.cfg.run.name,
        }
        _atomic_torch(self.run_dir / "model.pt", {"meta": meta, "model": model.state_dict()})


def _brief(rep: dict | None) -> dict | None:
    if rep is None:
        return None
    return {k: rep[k] for k in ("recall", "iou", "miou", "total_accuracy_tree", "pixel_accuracy", "images")}


def _atomic_json(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def _atomic_torch(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def init_from_file(model: torch.nn.Module, path: Path) -> list[str]:
    """Copy the tensors of ``path`` (a run's model.pt, a PHASE-*.pt checkpoint or a bare state
    dict) into ``model``; returns the model's keys the file lacks, which keep their fresh
    values. A key the model does not have, or a shape that differs, is an error that names it:
    the file is then of another architecture."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated or foreign file: torch raises pickle/zip errors of many kinds
        raise ValueError(f"model.init_from: {path} is not a readable torch file ({type(exc).__name__}: {exc})") from None
    if isinstance(state, dict) and isinstance(state.get("model"), dict):
        state = state["model"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"model.init_from: {path} holds no state dict (expected a model.pt or a checkpoint)")
    own = model.state_dict()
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
            log.info("model.init_from: %s: %dx%d kernel summed into 1x1", k, v.shape[2], v.shape[3])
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
