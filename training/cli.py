"""CLI verbs of the training package: `arborseg train`, `arborseg eval`, `arborseg export`, `arborseg ceiling`.

Each register_* adds its parser to the arborseg subparsers; torch and the training
modules are imported only inside the verb functions, so `arborseg --help` stays light.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _parse_set(items: list[str]) -> dict:
    """--set section.key=value (value parsed as TOML, else taken as a string)."""
    import tomllib

    out: dict = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        if not sep or "." not in key:
            raise ValueError(f"--set: expected section.key=value, got {item!r}")
        sec, k = key.split(".", 1)
        try:
            val = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            val = raw
        out.setdefault(sec, {})[k] = val
    return out


def _fail(msg: str) -> int:
    from edge.cli.common import error

    error(msg)  # one error line per mistake
    return 2


def register_train(sub) -> None:
    p = sub.add_parser("train", help="train a model from a TOML config, or run an experiment grid",
                       description="arborseg train CONFIG.toml [--resume]   |   "
                                   "arborseg train experiment table2|table3|species|loso --scale smoke|cpu|paper --data DIR"
                                   "   |   arborseg train recipe --data DIR --out DIR [--without SPECIES]"
                                   "   |   arborseg train recipe-loso --out DIR --without SPECIES[,SPECIES...]",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", help="run config (TOML), or the word 'experiment', or the word 'recipe' (the shipped "
                                  "model's six training steps, resumable), or 'recipe-loso' (the recipe on all "
                                  "species and without each --without species, exported, scored: loso.json)")
    p.add_argument("experiment", nargs="?", help="with 'experiment': table2, table3, species or loso "
                                                   "(leave one species out)")
    p.add_argument("--resume", action="store_true", help="continue an existing run directory from its checkpoints")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config key (repeatable), e.g. --set schedule.epochs=3")
    p.add_argument("--scale", help="experiment scale: smoke (default), cpu or paper; recipe: shipped (default) "
                                   "or smoke")
    p.add_argument("--without", metavar="SPECIES", help="recipe: train on every species but this one "
                                                        "(leave one species out); recipe-loso: a comma-separated "
                                                        "list, one left-out model each")
    p.add_argument("--threads", type=int, default=0, help="recipe: torch threads (0 = one per core)")
    p.add_argument("--cache", default="", metavar="DIR", help="recipe: keep each frame's HHA here (data.cache; "
                                                             "recipe-loso: default OUT/hha-cache)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="recipe: DataLoader processes per step (schedule.num_workers; default 0, recipe-loso 4; "
                        "a GPU needs several)")
    p.add_argument("--status", action="store_true",
                   help="recipe, recipe-loso: say where the runs stand (each step's frames done and its rate) and "
                        "the time left at the rates measured; trains nothing")
    p.add_argument("--parallel", type=int, default=0, metavar="N",
                   help="recipe-loso: recipes trained at once, the rest queued (default: as many as the cores "
                        "hold at --threads each; all of them with --threads 0)")
    p.add_argument("--test", metavar="DIR", help="recipe-loso: the test split (with --data; neither: both are "
                                                 "generated into --out)")
    p.add_argument("--data", help="experiment dataset (a recording or folder of recordings); 'toy' makes a tiny "
                                  "analytic one")
    p.add_argument("--out", help="experiment output folder (default runs/experiment-NAME-SCALE)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", type=int, default=0, help="experiment: run only the first N cells")
    p.add_argument("--match", help="experiment: run only the cells whose run name matches this regex, "
                                   "e.g. 'c6-w$' (6 classes, weighted)")
    p.add_argument("--finished-only", action="store_true",
                   help="experiment: report the cells already trained in --out and train none")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_train)


def _train(args) -> int:
    import logging

    # the trainer's notes (resuming a phase, tensors that model.init_from did not cover) on stderr
    log = logging.getLogger("arborseg.train")
    if not log.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("arborseg train: %(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)
        log.propagate = False  # a library that configures the root logger would print it twice
    from .stopping import TrainingStopped

    try:
        return _train_verb(args)
    except TrainingStopped as exc:
        from edge.cli.common import error

        again = "the same command continues it" if args.config in ("experiment", "recipe") else \
            "the same command with --resume continues it"
        error(f"train: {exc}; {again}")
        return 128 + exc.signum


def _train_verb(args) -> int:
    if args.config == "experiment":
        return _experiment(args)
    if args.config == "recipe":
        return _recipe(args)
    if args.config == "recipe-loso":
        return _recipe_loso(args)
    from . import config as config_mod

    try:
        cfg = config_mod.load(args.config)
        if args.set:
            merged = cfg.to_dict()
            for sec, kv in _parse_set(args.set).items():
                merged.setdefault(sec, {}).update(kv)
            cfg = config_mod.from_dict(merged, f"{args.config} with --set")
    except ValueError as exc:
        return _fail(str(exc))
    run_dir = Path(cfg.run.out) / cfg.run.name
    if (run_dir / "checkpoints").exists() and any((run_dir / "checkpoints").iterdir()) and not args.resume:
        return _fail(f"{run_dir}: run directory already holds checkpoints; pass --resume to continue it "
                     f"or choose another run.name")
    from .train import Trainer

    try:
        result = Trainer(cfg, run_dir, progress=not args.no_progress).run()
    except ValueError as exc:
        return _fail(str(exc))
    final = result["final"] or {}
    print(json.dumps({"run_dir": result["run_dir"], "total_accuracy_tree": final.get("total_accuracy_tree"),
                      "miou": final.get("miou")}))
    return 0


def _recipe(args) -> int:
    if args.experiment:
        return _fail(f"train recipe: unexpected argument {args.experiment!r} (the options are --data, --out, "
                     f"--without, --scale, --threads, --cache, --workers)")
    if not args.data or not args.out:
        return _fail("train recipe: --data (instances 0-3 for training and a last one for validation of every "
                     "species) and --out (the runs' folder) are needed")
    if not Path(args.data).is_dir():
        return _fail(f"--data: {args.data} is not a folder")
    if args.status:
        from .recipe import format_status, recipe_status

        try:
            status = recipe_status(args.data, args.out, args.without, args.scale or "shipped")
        except ValueError as exc:
            return _fail(str(exc))
        print(format_status(f"recipe in {args.out}" + (f" without {args.without}" if args.without else ""), status))
        return 0
    from .recipe import run_recipe

    try:
        body = run_recipe(args.data, args.out, args.without, args.scale or "shipped", args.threads, args.seed,
                          progress=not args.no_progress, cache=args.cache, workers=args.workers or 0)
    except ValueError as exc:
        return _fail(str(exc))
    print(json.dumps(body))
    return 0


def _recipe_loso(args) -> int:
    if args.experiment:
        return _fail(f"train recipe-loso: unexpected argument {args.experiment!r} (the options are --out, "
                     f"--without, --data, --test, --scale, --threads, --workers, --parallel, --cache)")
    if not args.out:
        return _fail("train recipe-loso: --out (the job's folder: data, runs, bundles, reports) is needed")
    from .recipe_loso import JobError, job_status, run_job

    left_out = [s.strip() for s in (args.without or "").split(",") if s.strip()]
    if args.status:
        try:
            print(job_status(args.out, left_out, args.data, args.scale or "shipped"))
        except ValueError as exc:
            return _fail(str(exc))
        return 0
    try:
        body = run_job(args.out, left_out, args.data, args.test, args.scale or "shipped", args.threads,
                       4 if args.workers is None else args.workers, cache=args.cache,
                       progress=not args.no_progress, parallel=args.parallel)
    except ValueError as exc:
        return _fail(str(exc))
    except JobError as exc:
        from edge.cli.common import error

        error(f"train recipe-loso: {exc}")
        print(exc.tail, file=sys.stderr)
        return 1
    print(json.dumps(body))
    return 0


def _experiment(args) -> int:
    if not args.experiment:
        return _fail("train experiment: name the experiment: table2, table3, species or loso")
    from .experiments import SCALES, run_experiment

    args.scale = args.scale or "smoke"
    if args.scale not in SCALES:
        return _fail(f"--scale: unknown {args.scale!r}; choose one of {', '.join(SCALES)}")
    out = Path(args.out or f"runs/experiment-{args.experiment}-{args.scale}")
    data = args.data
    if data is None:
        return _fail("--data: the dataset to train on (e.g. DATA/sim-v2, made by `arborseg sim generate`), or 'toy'")
    if data == "toy":
        from .toydata import make_toy_dataset

        data = str(out / "toy-data")
        if not Path(data).exists():
            make_toy_dataset(data, species=3, instances=2, frames=3, width=48, height=40)
    try:
        body = run_experiment(args.experiment, args.scale, data, out, args.seed,
                              progress=not args.no_progress, only=args.only, match=args.match,
                              finished_only=args.finished_only)
    except ValueError as exc:
        return _fail(str(exc))
    print((out / "results.md").read_text())
    print(json.dumps({"results": str(out / "results.json"), "runs": len(body["runs"]), "seconds": body["seconds"]}))
    return 0


def register_eval(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a trained run: accuracy, IoU, boundary F1, thin recall, species")
    p.add_argument("run", help="run directory (holds model.pt and config.toml), or a model bundle (model.onnx + "
                               "model.json) to score through the edge graph on --data")
    p.add_argument("--data", help="evaluate on this dataset instead of the run's own")
    p.add_argument("--split", default="test", help="test (default), train or all")
    p.add_argument("--noise", help="depth noise for the evaluation (default: the run's data.eval_noise)")
    p.add_argument("--limit", type=int, default=0, help="at most N frames")
    p.add_argument("--onnx", metavar="MODEL.onnx", help="evaluate this exported network (e.g. a bundle's "
                   "model.onnx, INT8 or not) in onnxruntime instead of the run's model.pt; same data and metrics")
    p.add_argument("--bundle", metavar="DIR", help="evaluate the bundle's model.onnx (as --onnx) and write the "
                   "report into DIR/model.json as 'evaluation'")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a bundle only: a setting of the edge graph it is scored through (repeatable), e.g. "
                        "hha.resolution=model")
    p.add_argument("--record", metavar="NAME", help="a bundle only: write the report into its model.json: NAME "
                   "'test' as the bundle's evaluation, any other name (e.g. kinect_noise, validation) as a "
                   "summary under evaluation.NAME")
    p.add_argument("--json", action="store_true", help="print the full report as one JSON object")
    p.add_argument("--out", help="write the report here (default RUN/eval.json)")
    p.set_defaults(func=_eval)


def _is_bundle(path: str) -> bool:
    p = Path(path)
    return (p / "model.json").is_file() and (p / "model.onnx").is_file() and not (p / "config.toml").is_file()


def _eval_bundle(args) -> int:
    from .evaluate import evaluate_bundle, markdown, write

    if not args.data:
        return _fail(f"{args.run} is a model bundle: say which labelled recordings to score it on with --data DIR")
    if args.noise not in (None, "none", "kinect"):
        return _fail(f"--noise: a bundle is scored with 'none' (clean depth) or 'kinect' (Kinect v2 noise), "
                     f"got {args.noise!r}")
    from edge.infer.bundle import BundleError

    try:
        rep = evaluate_bundle(args.run, args.data, noise=args.noise == "kinect", limit=args.limit,
                              progress=not args.json, overrides=args.set)
    except (ValueError, BundleError) as exc:
        return _fail(str(exc))
    rep.update({"run": Path(args.run).name, "split": "all", "model": str(Path(args.run) / "model.onnx")})
    if args.set:
        rep["graph_settings"] = list(args.set)
    if args.record:
        from .export import record_evaluation

        try:
            record_evaluation(Path(args.run), rep, "arborseg eval " + " ".join(sys.argv[2:]), args.record)
        except ValueError as exc:
            return _fail(str(exc))
    if args.out:
        write(rep, Path(args.out))
    print(json.dumps(rep) if args.json else markdown(rep))
    return 0


def _eval(args) -> int:
    from .evaluate import evaluate, markdown, write

    if _is_bundle(args.run):
        return _eval_bundle(args)
    if args.bundle and args.onnx:
        return _fail("--bundle evaluates DIR/model.onnx; give --bundle or --onnx, not both")
    if args.set or args.record:
        return _fail(f"--{'set' if args.set else 'record'}: {args.run} is a training run, scored in torch; "
                     f"--{'set' if args.set else 'record'} is for a model bundle scored through the edge graph")
    onnx = str(Path(args.bundle) / "model.onnx") if args.bundle else args.onnx
    try:
        rep = evaluate(args.run, args.data, args.split, args.noise, limit=args.limit, progress=not args.json,
                       onnx=onnx)
        if args.bundle:
            from .export import record_evaluation

            record_evaluation(Path(args.bundle), rep, "arborseg eval " + " ".join(sys.argv[2:]))
    except ValueError as exc:
        return _fail(str(exc))
    write(rep, Path(args.out) if args.out else Path(args.run) / "eval.json")
    print(json.dumps(rep) if args.json else markdown(rep))
    return 0


def _strides(text: str) -> list[int]:
    try:
        out = sorted({int(x) for x in text.split(",") if x.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected strides such as 2,4,8, got {text!r}") from None
    if not out or out[0] < 1:
        raise argparse.ArgumentTypeError(f"strides must be integers >= 1, got {text!r}")
    return out


def register_ceiling(sub) -> None:
    p = sub.add_parser("ceiling", help="the accuracy a network with output stride s can at best reach on a dataset",
                       description="Oracle per output stride: the labels' own class shares per s x s block, "
                                   "upsampled bilinearly as the networks do, argmax; scored like `arborseg eval` "
                                   "(training/ceiling.py).")
    p.add_argument("data", help="a recording or a folder of recordings with labels")
    p.add_argument("--stride", type=_strides, default=[1, 2, 4, 8], metavar="S,S,...",
                   help="output strides to score (default 1,2,4,8; the edge model's is 4)")
    p.add_argument("--split", default="test", help="test (default: the held-out last instance of every species), "
                   "train or all")
    p.add_argument("--every", type=int, default=1, help="read every N-th frame of the split")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_ceiling)


def _ceiling(args) -> int:
    from .ceiling import markdown, run

    if args.every < 1:
        return _fail(f"--every: must be >= 1, got {args.every}")
    try:
        rep = run(args.data, args.stride, args.split, args.every, progress=not args.json)
    except (ValueError, OSError) as exc:
        return _fail(str(exc))
    print(json.dumps(rep) if args.json else markdown(rep["strides"], rep["frames"], rep["root"]))
    return 0


def register_export(sub) -> None:
    p = sub.add_parser("export", help="export a run as a model bundle: model.onnx + model.json")
    p.add_argument("run", help="run directory (holds model.pt)")
    p.add_argument("--out", required=True, help="bundle folder to write")
    p.add_argument("--size", help="input size WxH of the bundle (default: the training size); the network runs "
                                  "at its training resolution inside the graph")
    p.add_argument("--keep-scale", action="store_true", help="run the network at --size itself")
    p.add_argument("--int8", action="store_true", help="also write model.int8.onnx (static, calibrated on the "
                                                       "run's frames) and report accuracy delta and speed")
    p.add_argument("--precision", default="fp32", choices=["fp32", "int8"],
                   help="int8: model.onnx is the static INT8 network (calibrated on training frames; about 2x "
                        "faster on a CPU with VNNI, a third of the float32 size)")
    p.add_argument("--max-int8-drop", type=float, default=0.01, metavar="FRACTION",
                   help="with --precision int8: fail when INT8 loses more pixel accuracy than this on test "
                        "frames (default 0.01)")
    p.add_argument("--bench", type=int, default=0, metavar="N", help="time N onnxruntime runs (2 threads)")
    p.add_argument("--fp16-weights", action="store_true",
                   help="store weights as float16 (half the file size; inference stays float32)")
    p.set_defaults(func=_export)


def _export(args) -> int:
    from .export import export

    from edge.sizes import parse_size

    try:
        size = parse_size(args.size) if args.size else None
    except ValueError as exc:
        return _fail(str(exc))
    try:
        b = export(args.run, args.out, size, args.keep_scale, args.int8, args.bench, fp16_weights=args.fp16_weights,
                   precision=args.precision)
    except ValueError as exc:
        return _fail(str(exc))
    summary = {"bundle": args.out, "parity": b["parity"], "input_size": b["input_size"]}
    for k in ("speed", "int8", "quantization"):
        if k in b:
            summary[k] = b[k]
    print(json.dumps(summary))
    # float16 weight storage rounds the weights, which flips near-tie pixels: it gets a looser bar,
    # and its agreement is reported in model.json for the model at hand.
    storage = b.get("weights_storage", "")
    if storage.startswith("int8"):
        # The exported graph is checked before quantization (the float32 bar); INT8 is an
        # approximation whose cost is measured on test frames and must stay within --max-int8-drop.
        q = b["quantization"]
        agree = q["parity_fp32_onnx"]["label_agreement"]
        if agree < 0.999:
            return _fail(f"parity: torch and the float32 ONNX graph agree on only {agree:.4%} (needs 99.9%)")
        drop = -(q["accuracy_delta"] or 0.0)
        if drop > args.max_int8_drop:
            return _fail(f"int8: quantization costs {drop:.2%} of pixel accuracy on {q['compared_on']} "
                         f"(--max-int8-drop {args.max_int8_drop:.2%}); ship --precision fp32 instead")
        return 0
    need = 0.99 if storage.startswith("float16") else 0.999
    if b["parity"]["label_agreement"] < need:
        return _fail(f"parity: torch and onnxruntime labels agree on only {b['parity']['label_agreement']:.4%} "
                     f"(needs {need:.1%})")
    return 0


def register_requantize(sub) -> None:
    p = sub.add_parser("requantize", help="make a QDQ INT8 bundle exact on every CPU (weights within +-64) and "
                                          "give it a self-test probe",
                       description="Copy an INT8 bundle with every int8 conv weight requantized to [-64, 64] (no "
                                   "calibration data needed: activations keep their scales) and write probe.npz, "
                                   "the self-test the infer stage runs at open() (training/quantize.py).")
    p.add_argument("bundle", help="the INT8 bundle (model.onnx + model.json)")
    p.add_argument("--out", required=True, help="where the new bundle goes (may be the same folder)")
    p.add_argument("--probe", default="data/demo", help="recording the probe frame comes from (default data/demo)")
    p.add_argument("--probe-frame", type=int, default=0, help="index of the probe frame (default 0)")
    p.set_defaults(func=_requantize)


def _requantize(args) -> int:
    from edge.infer.bundle import BundleError

    from .quantize import requantize_bundle

    try:
        report = requantize_bundle(args.bundle, args.out, args.probe, args.probe_frame)
    except (ValueError, OSError, BundleError) as exc:
        return _fail(str(exc))
    print(json.dumps(report, indent=1))
    return 0


def register_recover(sub) -> None:
    p = sub.add_parser("recover", help="a trainable torch model from a shipped bundle (for model.init_from)",
                       description="Rebuild a bundle's network in torch from its ONNX graph (conv weights "
                                   "dequantized, BatchNorms folded into identities) and write it as a state "
                                   "file that model.init_from reads: a new model can start from a shipped one "
                                   "when the run that trained it is gone (training/recover.py). Fine-tune it "
                                   "with schedule.freeze_bn = true.")
    p.add_argument("bundle", help="the bundle folder (model.onnx + model.json)")
    p.add_argument("--out", required=True, help="the state file to write (e.g. RUNS/init/default.pt, outside the repository)")
    p.set_defaults(func=_recover)


def _recover(args) -> int:
    from .recover import write_init

    try:
        report = write_init(args.bundle, args.out)
    except (ValueError, OSError) as exc:
        return _fail(str(exc))
    print(json.dumps(report, indent=1))
    return 0
