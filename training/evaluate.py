"""Evaluate a trained run (or any model.pt) on a dataset: the metrics of training.metrics."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from edge.atomic import atomic_write
from edge.progress import Progress, track

from . import config as config_mod
from .data import SampleConfig, index_frames, select_split
from .dataset import SegDataset
from .depth_encoding import depth_encoder, depth_noise
from .metrics import Evaluator
from .train import load_model


def onnx_predictor(path: str | Path, names: list[str], size: tuple[int, int]):
    """predict(rgb, depth) -> labels (N, H, W) from an exported network in onnxruntime (batch 1 each)."""
    from .export import ort_session

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"--onnx: {p}: file not found")
    sess = ort_session(p)
    want = [i.name for i in sess.get_inputs()]
    if sorted(want) != sorted(names):
        raise ValueError(f"--onnx: {p} takes inputs {want}, the run's model takes {names}")
    shape = list(sess.get_inputs()[0].shape[2:])
    if shape != [size[1], size[0]]:
        raise ValueError(f"--onnx: {p} takes {shape[1]}x{shape[0]} inputs; the evaluation data is "
                         f"{size[0]}x{size[1]} (export the bundle at the training size to evaluate it)")

    def predict(rgb, depth):
        out = []
        for k in range(rgb.shape[0]):
            feeds = {"rgb": rgb[k:k + 1].numpy()} | ({"depth": depth[k:k + 1].numpy()} if "depth" in names else {})
            out.append(sess.run(None, feeds)[0].argmax(1)[0])
        return np.stack(out)

    return predict


def evaluate(run_dir: str | Path, data: str | None = None, which: str = "test", noise: str | None = None,
             batch_size: int = 4, limit: int = 0, encoder=None, progress: bool = False,
             onnx: str | Path | None = None) -> dict:
    """Metrics of the run's model (or, with ``onnx``, of an exported network) on a split of the data."""
    run_dir = Path(run_dir)
    cfg = config_mod.load(run_dir / "config.toml")
    model, meta = load_model(run_dir)
    if onnx is not None:
        predict = onnx_predictor(onnx, list(meta["inputs"]), (cfg.data.width, cfg.data.height))
    else:
        def predict(rgb, depth):
            return model(rgb, depth).argmax(1).numpy()
    refs, readers = index_frames(data or cfg.data.root)
    chosen = select_split(refs, which, cfg.split)
    if limit:
        chosen = chosen[:limit]
    if not chosen:
        raise ValueError(f"{data or cfg.data.root}: the {which} split holds no labelled frames")
    enc_name = meta["depth_encoding"]["name"]
    enc = encoder if encoder is not None else (depth_encoder(enc_name) if enc_name else None)
    noise_name = noise if noise is not None else cfg.data.eval_noise
    ds = SegDataset(chosen, readers, SampleConfig(cfg.data.width, cfg.data.height, cfg.data.num_classes), enc,
                    depth_noise(noise_name), meta["normalisation"], None, cfg.run.seed)
    train_species = set(meta["training_data"]["train"]["species"])
    ev = Evaluator(list(meta["classes"]["names"]))
    with torch.no_grad():
        for batch in track(DataLoader(ds, batch_size), label="eval", unit="batches", enabled=progress):
            pred = predict(batch["rgb"], batch["depth"]).astype(np.uint8)
            for k, i in enumerate(batch["index"].tolist()):
                sp = chosen[i].species
                groups = ("in_species" if sp in train_species else "out_of_species", f"species:{sp}")
                ev.add(batch["labels"][k].numpy().astype(np.uint8), pred[k], groups)
    rep = ev.report()
    rep.update({"run": meta["run"], "data": str(data or cfg.data.root), "split": which, "noise": noise_name,
                "model": str(onnx) if onnx is not None else "model.pt"})
    return rep


def markdown(rep: dict) -> str:
    names = list(rep["recall"])
    fmt = lambda v: "–" if v is None else f"{v:.3f}"  # noqa: E731
    lines = [f"run `{rep['run']}` on {rep['data']} ({rep['split']} split, {rep['images']} images, noise {rep['noise']})",
             "", "| metric | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for key, label in (("recall", "accuracy (recall)"), ("iou", "IoU"), ("boundary_f1", "boundary F1")):
        lines.append(f"| {label} | " + " | ".join(fmt(rep[key][n]) for n in names) + " |")
    lines += ["", f"total accuracy (tree classes, paper): {fmt(rep['total_accuracy_tree'])}; "
              f"mIoU {fmt(rep['miou'])}; pixel accuracy {fmt(rep['pixel_accuracy'])}"]
    if rep.get("thin_recall"):
        t = rep["thin_recall"]
        bins = ", ".join(f"{lo}-{hi if hi is not None else 'inf'} px: {fmt(r)}" for (lo, hi), r in
                         zip(t["bins_px"], t["recall"]))
        lines.append(f"{t['class']} recall by half-width: {bins}")
    for g, s in rep["groups"].items():
        lines.append(f"{g}: total accuracy {fmt(s['total_accuracy_tree'])}, mIoU {fmt(s['miou'])}")
    if rep.get("merged_4class"):
        m = rep["merged_4class"]
        lines.append(f"4 classes (trunk+branch+twig = wood): total accuracy {fmt(m['total_accuracy_tree'])}, "
                     f"wood {fmt(m['recall']['wood'])}, leaf {fmt(m['recall']['leaf'])}, mIoU {fmt(m['miou'])}")
    return "\n".join(lines)


def write(rep: dict, path: Path) -> None:
    """The report as JSON, whole or not at all (a job that finds it takes it as done)."""
    atomic_write(path, json.dumps(rep, indent=1))


def recordings_under(data: str | Path) -> list[Path]:
    """A recording (a folder with meta.json), or the recordings one level below a folder."""
    root = Path(data)
    if (root / "meta.json").is_file():
        return [root]
    found = sorted(p.parent for p in root.glob("*/meta.json"))
    if not found:
        raise ValueError(f"--data: {root}: neither a recording nor a folder of recordings (no meta.json)")
    return found


def evaluate_bundle(bundle: str | Path, data: str | Path, noise: bool = False, limit: int = 0,
                    threads: int = 1, progress: bool = False, overrides: list[str] | None = None) -> dict:
    """Metrics of a model bundle on labelled recordings, through the edge graph as it runs on the robot:
    the synthetic replay source (Kinect v2 noise if ``noise``), cleanup, hha and infer with onnxruntime's
    default settings (self-test included). Per-species totals under ``groups``."""
    from edge.config import instantiate, load_config
    from edge.infer.bundle import load_bundle
    from edge.runner import Graph, GraphOptions, GraphRunner

    b = load_bundle(bundle)
    names = list(b.classes.names)
    ev = Evaluator(names)

    class Collect:
        def open(self, ctx):
            pass

        def consume(self, frame):
            if frame.gt_labels is not None:
                ev.add(np.asarray(frame.gt_labels), np.asarray(frame.labels), group)
                bar.update(1)

        def flush(self):
            pass

        def close(self):
            pass

    recs = recordings_under(data)
    # every recording's graph configured (and any mistake in the settings reported) before the bar starts
    configs = [load_config(None, ['graph.sinks=["null"]', 'graph.mode="sequential"', f'synthetic.path="{rec}"',
                                  'synthetic.rate="fast"', "synthetic.loop=false",
                                  f"synthetic.noise={str(noise).lower()}", f'hha.bundle="{b.path}"',
                                  f'infer.bundle="{b.path}"', f"infer.threads={threads}"] + list(overrides or []))
               for rec in recs]
    bar = Progress(None, label="eval", unit="frames", enabled=progress)
    for rec, cfg in zip(recs, configs):
        meta = json.loads((rec / "meta.json").read_text())
        group = str(meta.get("species", rec.name))
        shipped = instantiate(cfg)
        g = Graph(source=shipped.source, stages=shipped.stages, sinks=[("collect", Collect())])
        GraphRunner(g, GraphOptions(mode="sequential", max_frames=limit or None)).run()
    bar.close()
    if not ev.images:
        raise ValueError(f"--data: {data}: no frame with ground-truth labels")
    rep = ev.report()
    rep.update({"bundle": str(b.path), "data": str(data), "recordings": len(recs), "noise": "kinect" if noise else "none",
                "pipeline": "edge graph: synthetic replay -> cleanup -> hha -> infer (onnxruntime defaults)"})
    return rep
