"""Training runs end to end on tiny analytic recordings: run dir, async LR groups, resume, DDP."""
import json
import logging
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import ROOT, arborseg, toy_run_dict  # noqa: E402
from training import config as config_mod  # noqa: E402
from training.config import to_toml  # noqa: E402
from training.data import SplitConfig, index_frames, split  # noqa: E402
from training.train import Trainer, param_groups  # noqa: E402

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel


RUN_DEFAULTS = {"run": {"seed": 3}, "schedule": {"epochs": 1, "max_steps_per_epoch": 2, "val_frames": 2}}


def cfg_dict(root, out, name, **sections):
    return toy_run_dict(root, out, name, RUN_DEFAULTS, **sections)


def make(d):
    return config_mod.from_dict(d, "test")


def test_split_holds_out_last_instance_per_species(toy):
    refs, _ = index_frames(toy)
    assert len(refs) == 12 and {r.species for r in refs} == {"species0", "species1"}
    train, test = split(refs, SplitConfig())
    assert {r.instance for r in train} == {"inst0"} and {r.instance for r in test} == {"inst1"}
    train, test = split(refs, SplitConfig(train_species=["species1"]))
    assert {r.species for r in train} == {"species1"} and len(test) == 6


def test_split_orders_numeric_instances_numerically():
    from training.data import FrameRef

    refs = [FrameRef("r", i, "oak", str(inst)) for i, inst in enumerate([2, 10, 3, 10])]
    train, test = split(refs, SplitConfig())
    assert {r.instance for r in test} == {"10"} and len(test) == 2
    train, test = split(refs, SplitConfig(test_instances=[3]))
    assert [r.index for r in test] == [2]


def test_split_can_hold_the_training_set_size_fixed_across_species():
    from training.data import FrameRef

    refs = [FrameRef("r", 100 * s + 10 * i + f, f"sp{s}", str(i)) for s in range(4) for i in range(3) for f in range(10)]
    sizes = {}
    for k in (1, 2, 3, 4):
        cfg = SplitConfig(train_species=[f"sp{s}" for s in range(k)], train_frames_total=12, max_per_instance=5)
        train, test = split(refs, cfg)
        sizes[k] = len(train)
        per = {}
        for r in train:
            per[(r.species, r.instance)] = per.get((r.species, r.instance), 0) + 1
        assert set(per) == {(f"sp{s}", str(i)) for s in range(k) for i in range(2)}  # instance 2 is held out
        assert max(per.values()) - min(per.values()) <= 1  # evenly over the trained trees
        assert len(test) == 4 * 5  # the test split keeps every species, max_per_instance each
    # k=1: 6 frames from each of its 2 trees; k=4: 12 over 8 trees; k=3: 2 frames x 6 trees
    assert sizes == {1: 12, 2: 12, 3: 12, 4: 12}
    # more than the trees hold: all of their frames
    train, _ = split(refs, SplitConfig(train_species=["sp0"], train_frames_total=50))
    assert len(train) == 20


def test_config_errors_name_the_key(toy, tmp_path):
    with pytest.raises(ValueError, match=r"schedule\.epochz: unknown key"):
        make(cfg_dict(toy, tmp_path, "x", schedule={"epochz": 1}))
    with pytest.raises(ValueError, match=r"schedule\.mode: async needs a late-fusion"):
        make(cfg_dict(toy, tmp_path, "x", model={"arch": "rgb"}, schedule={"mode": "async"}))
    with pytest.raises(ValueError, match=r"data\.num_classes"):
        make(cfg_dict(toy, tmp_path, "x", data={"num_classes": 5}))
    with pytest.raises(ValueError, match=r"model\.depth_pool: expected 1, 2 or 4, got 3"):
        make(cfg_dict(toy, tmp_path, "x", model={"arch": "edge_lite", "depth_pool": 3}))
    with pytest.raises(ValueError, match=r"model\.depth_pool: only edge_lite"):
        make(cfg_dict(toy, tmp_path, "x", model={"arch": "rgb_hha", "depth_pool": 2}))
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\nname=1")
    with pytest.raises(ValueError, match="bad.toml: not valid TOML"):
        config_mod.load(bad)


def test_spread_keeps_the_order_and_reaches_both_ends():
    from training.data import spread

    assert spread(list(range(10)), 3) == [0, 4, 9] and spread(list(range(10)), 2) == [0, 9]
    assert spread([1, 2], 5) == [1, 2] and spread(list(range(7)), 7) == list(range(7))


def test_validation_subset_holds_every_species_of_the_split(toy, tmp_path, monkeypatch):
    """schedule.val_frames takes frames spread over the split: its first frames would be the first
    species' alone, and a left-out species' run would validate on another run's trees."""
    import training.train as train_mod

    seen = []

    def record(model, ds, refs, *args):
        seen.extend(refs)
        return {}

    monkeypatch.setattr(train_mod, "evaluate_frames", record)
    t = Trainer(make(cfg_dict(toy, tmp_path, "val-spread")), progress=False)
    assert [r.species for r in t.test_refs] == ["species0"] * 3 + ["species1"] * 3
    t.validate(torch.nn.Identity(), "full", 0, save=False)
    assert [r.species for r in seen] == ["species0", "species1"]  # val_frames = 2
    assert [(r.species, r.index) for r in seen] == [(t.test_refs[0].species, t.test_refs[0].index),
                                                    (t.test_refs[-1].species, t.test_refs[-1].index)]


@pytest.mark.slow
def test_sync_run_writes_run_directory(toy, tmp_path):
    cfg = make(cfg_dict(toy, tmp_path, "sync6", schedule={"epochs": 2}))
    res = Trainer(cfg, progress=False).run()
    rd = Path(res["run_dir"])
    assert make(config_mod.tomllib.loads((rd / "config.toml").read_text())).schedule.epochs == 2
    m = json.loads((rd / "metrics.json").read_text())
    assert [(e["phase"], e["epoch"]) for e in m["epochs"]] == [("full", 0), ("full", 1)]
    assert all(e["steps"] == 2 and np.isfinite(e["train_loss"]) for e in m["epochs"])
    cm = json.loads((rd / "confusion" / "full-e001.json").read_text())
    assert np.asarray(cm["confusion"]).shape == (6, 6)
    assert np.asarray(cm["confusion"]).sum() == 2 * 45 * 37  # val_frames=2 frames, no void in the scene
    w = json.loads((rd / "class_weights.json").read_text())
    assert len(w["weights"]) == 6 and all(np.isfinite(w["weights"]))
    assert (rd / "checkpoints" / "full-last.pt").exists() and (rd / "model.pt").exists()


def test_four_class_run(toy, tmp_path):
    cfg = make(cfg_dict(toy, tmp_path, "c4", data={"num_classes": 4}, schedule={"weighting": "none"}))
    rep = Trainer(cfg, progress=False).run()["final"]
    assert list(rep["recall"]) == ["ground", "sky", "wood", "leaf"]
    assert np.asarray(rep["confusion"]).shape == (4, 4)


def test_async_lr_groups_update_at_their_rates(toy, tmp_path):
    """One plain-SGD step (no momentum, no decay): every parameter moves by lr x grad of its group."""
    lrs = {"lr_depth": 1e-5, "lr_rgb_encoder": 1e-3, "lr_rest": 1e-1}
    cfg = make(cfg_dict(toy, tmp_path, "lrs", schedule={"mode": "async", "momentum": 0.0, "weight_decay": 0.0,
                                                        **lrs}))
    t = Trainer(cfg, progress=False)
    model = t.new_model("fused", {"rgb": t.new_model("rgb", {}), "depth": t.new_model("depth", {})})
    groups = param_groups("fused", model, cfg)
    assert {g["name"]: g["lr"] for g in groups} == {"depth": 1e-5, "rgb_encoder": 1e-3, "rest": 1e-1}
    opt = torch.optim.SGD(groups, lr=0.0)
    batch = next(iter(t.loader(t.dataset(t.train_refs, True), "fused", 0)))
    model.train()
    loss = torch.nn.functional.cross_entropy(model(batch["rgb"], batch["depth"]), batch["labels"], ignore_index=255)
    opt.zero_grad()
    loss.backward()
    before = {id(p): p.detach().clone() for p in model.parameters()}
    grads = {id(p): p.grad.detach().clone() for p in model.parameters()}
    opt.step()
    measured = {}
    for g in groups:
        steps = torch.cat([(before[id(p)] - p.detach()).flatten() for p in g["params"]])
        gr = torch.cat([grads[id(p)].flatten() for p in g["params"]])
        measured[g["name"]] = float(steps.abs().sum() / gr.abs().sum())  # effective rate of the group
    assert measured["depth"] == pytest.approx(1e-5, rel=1e-3)
    assert measured["rgb_encoder"] == pytest.approx(1e-3, rel=1e-3)
    assert measured["rest"] == pytest.approx(1e-1, rel=1e-3)


@pytest.mark.slow
def test_async_run_phases_and_fusion_start(toy, tmp_path):
    cfg = make(cfg_dict(toy, tmp_path, "async", schedule={"mode": "async", "epochs_rgb": 1, "epochs_depth": 1,
                                                          "epochs_fused": 1, "lr_depth": 0.0}))
    rd = Path(Trainer(cfg, progress=False).run()["run_dir"])
    m = json.loads((rd / "metrics.json").read_text())
    assert [e["phase"] for e in m["epochs"]] == ["rgb", "depth", "fused"]
    assert set(m["epochs"][2]["lr"]) == {"depth", "rgb_encoder", "rest"}
    depth_final = torch.load(rd / "checkpoints" / "depth-final.pt", weights_only=True)["model"]
    fused = torch.load(rd / "checkpoints" / "fused-final.pt", weights_only=True)["model"]
    # lr_depth = 0: the depth branch after fine-tuning is exactly the separately trained HHA-net
    # (BatchNorm running statistics still move, so compare the weights only)
    for k, v in depth_final.items():
        if k.startswith("branch.") and k.endswith("weight"):
            assert torch.equal(fused["depth_branch." + k[len("branch."):]], v), k


def _weights(path):
    return torch.load(path, weights_only=True)["model"]


@pytest.mark.slow
@pytest.mark.parametrize("how", ["killed", "extended", "extension killed"])
def test_resume_reproduces_the_same_weights(toy, tmp_path, how):
    full = make(cfg_dict(toy, tmp_path, "straight", schedule={"epochs": 2}))
    Trainer(full, progress=False).run()
    # the first run stops after epoch 0; then it resumes, asking for 2 epochs
    first = make(cfg_dict(toy, tmp_path, "resumed", schedule={"epochs": 1}))
    Trainer(first, progress=False).run()
    rd = tmp_path / "resumed"
    if how == "killed":  # as if killed before the phase ended
        (rd / "checkpoints" / "full-final.pt").unlink()
        (rd / "model.pt").unlink()
    # "extended": the phase had finished with 1 epoch; the new config asks for a second one
    if how == "extension killed":  # the second epoch ran, but the run died before the phase's end
        short_final = (rd / "checkpoints" / "full-final.pt").read_bytes()
        Trainer(make(cfg_dict(toy, tmp_path, "resumed", schedule={"epochs": 2})), progress=False).run()
        (rd / "checkpoints" / "full-final.pt").write_bytes(short_final)  # the 1-epoch final is left behind
        (rd / "model.pt").unlink()
    cfg_path = tmp_path / "resumed.toml"
    cfg_path.write_text(to_toml(cfg_dict(toy, tmp_path, "resumed", schedule={"epochs": 2})))
    p = arborseg("train", cfg_path, "--no-progress", timeout=300)
    assert p.returncode == 2 and "--resume" in p.stderr
    p = arborseg("train", cfg_path, "--resume", "--no-progress", timeout=300)
    assert p.returncode == 0, p.stderr
    a, b = _weights(tmp_path / "straight" / "model.pt"), _weights(rd / "model.pt")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    m = json.loads((rd / "metrics.json").read_text())
    assert [e["epoch"] for e in m["epochs"]] == [0, 1]


@pytest.mark.parametrize("signals", [1, 2], ids=["once", "twice-at-once"])
def test_train_cli_stopped_by_sigterm_says_where_and_resumes(toy, tmp_path, signals):
    """Twice at once is how a process group's stop reaches a recipe under `train recipe-loso` (the
    group's signal and the job's own): still one stop, with its checkpoint."""
    import re
    import signal
    import time

    from conftest import PY, Lines

    cfg_path = tmp_path / "long.toml"
    cfg_path.write_text(to_toml(cfg_dict(toy, tmp_path, "long", run={"checkpoint_batches": 1},
                                         schedule={"epochs": 100, "max_steps_per_epoch": 0})))
    p = subprocess.Popen([PY, "-m", "edge.cli.main", "train", str(cfg_path), "--no-progress"], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = Lines(p.stderr)
    try:
        err.wait_for(lambda line: "checkpoint: full epoch" in line, timeout=240)
        for _ in range(signals):
            p.send_signal(signal.SIGTERM)
            time.sleep(0.01)
        rc = p.wait(timeout=120)
    finally:
        p.kill()
    lines = err.text().strip().splitlines()
    assert rc == 128 + signal.SIGTERM, lines[-5:]
    m = re.fullmatch(r"arborseg: error: train: stopped by SIGTERM in phase full, epoch (\d+) of 100, after batch "
                     r"(\d) of 3; its position is in (.+); the same command with --resume continues it", lines[-1])
    assert m, lines[-1]
    epoch, batches = int(m[1]), int(m[2])
    state = torch.load(m[3], weights_only=True)
    assert state["position"]["epoch"] == epoch - 1 and state["position"]["batches"] == batches < 3
    assert not (tmp_path / "long" / "model.pt").exists()
    # the advice works: resumed, and asked for the epochs reached, the run ends there
    p = arborseg("train", cfg_path, "--resume", "--no-progress", "--set", f"schedule.epochs={epoch}", timeout=300)
    assert p.returncode == 0, p.stderr
    assert f"resuming phase full in epoch {epoch} after batch {batches}" in p.stderr
    m = json.loads((tmp_path / "long" / "metrics.json").read_text())
    assert [e["epoch"] for e in m["epochs"]] == list(range(epoch))


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_ddp_on_cpu_with_gloo_world_size_2(toy, tmp_path):
    cfg_path = tmp_path / "ddp.toml"
    cfg_path.write_text(to_toml(cfg_dict(toy, tmp_path, "ddp", schedule={"epochs": 1, "max_steps_per_epoch": 0})))
    env = dict(os.environ, OMP_NUM_THREADS="1", GLOO_SOCKET_IFNAME="lo", MASTER_ADDR="127.0.0.1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--nnodes", "1",
           "--master_addr", "127.0.0.1", "--master_port", str(_free_port()),
           "-m", "edge.cli.main", "train", str(cfg_path), "--no-progress"]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    m = json.loads((tmp_path / "ddp" / "metrics.json").read_text())
    assert m["world_size"] == 2
    # 6 training frames, batch 2: each rank sees 3 frames in 2 steps
    assert m["epochs"][0]["samples"] == 3 and m["epochs"][0]["steps"] == 2
    sums = m["ddp_param_checksums"]["full"]
    assert len(sums) == 2 and sums[0] == sums[1]  # replicas stayed identical


@pytest.mark.slow
def test_step_decay_of_the_learning_rates_by_epoch_and_across_a_resume(toy, tmp_path, caplog):
    sched = {"mode": "async", "epochs_rgb": 1, "epochs_depth": 1, "epochs_fused": 2, "lr_drop_epoch": 1,
             "lr_drop_factor": 0.1, "max_steps_per_epoch": 1}
    with caplog.at_level(logging.WARNING, logger="arborseg.train"):
        Trainer(make(cfg_dict(toy, tmp_path, "decay", schedule=dict(sched, epochs_fused=1))), progress=False).run()
    # a drop from the second epoch, where every phase has one, never happens, and the log says so once
    never = [r.getMessage() for r in caplog.records if "never drops" in r.getMessage()]
    assert never == ["schedule.lr_drop_epoch = 1 counts epochs from 0, and the longest phase has 1: "
                     "the rate never drops"], never
    caplog.clear()
    # extended by a second fused epoch: it runs at a tenth of every rate, whatever the checkpoint held;
    # the one-epoch rgb and depth phases keep their rate, which is no reason for the warning
    with caplog.at_level(logging.WARNING, logger="arborseg.train"):
        Trainer(make(cfg_dict(toy, tmp_path, "decay", schedule=sched)), progress=False).run()
    assert not [r for r in caplog.records if "never drops" in r.getMessage()]
    ep = [e for e in json.loads((tmp_path / "decay" / "metrics.json").read_text())["epochs"] if e["phase"] == "fused"]
    assert [e["epoch"] for e in ep] == [0, 1]
    for name, rate in ep[0]["lr"].items():
        assert ep[1]["lr"][name] == pytest.approx(rate * 0.1)
    assert ep[0]["lr"]["rest"] == pytest.approx(1e-2) and ep[0]["lr"]["depth"] == pytest.approx(1e-4)
    with pytest.raises(ValueError, match="lr_drop_epoch"):
        make(cfg_dict(toy, tmp_path, "bad", schedule={"lr_drop_factor": 0.0})).validate()


@pytest.mark.slow
def test_ceiling_cli_scores_the_test_split_like_the_pure_function(toy):
    from edge.recording.codec import read_png
    from training.ceiling import ceiling, report

    p = arborseg("ceiling", toy, "--stride", "4,1,2", "--json")
    assert p.returncode == 0, p.stderr[-2000:]
    rep = json.loads(p.stdout)
    refs, readers = index_frames(toy)
    _, test = split(refs, SplitConfig())
    assert rep["frames"] == len(test) and sorted(rep["strides"]) == ["1", "2", "4"]
    labels = [read_png(Path(r.recording) / readers[r.recording].entries[r.index]["labels"], "label8") for r in test]
    want = report(ceiling(labels, [1, 2, 4]))
    for s in ("1", "2", "4"):
        assert rep["strides"][s]["six"]["total_accuracy_tree"] == pytest.approx(want[s]["six"]["total_accuracy_tree"])
    assert rep["strides"]["1"]["six"]["total_accuracy_tree"] == 1.0
    assert rep["strides"]["4"]["six"]["total_accuracy_tree"] < 1.0  # the toy tree has sub-block parts
    bad = arborseg("ceiling", toy, "--stride", "0,4")
    assert bad.returncode == 2 and "strides must be integers >= 1" in bad.stderr
    none = arborseg("ceiling", toy / "nowhere")
    assert none.returncode == 2 and "does not exist" in none.stderr


@pytest.mark.slow
def test_init_from_seeds_the_fused_model_and_names_what_does_not_fit(toy, tmp_path):
    from training import models
    from training.train import init_from_file

    base = make(cfg_dict(toy, tmp_path, "plain", model={"arch": "edge_lite"},
                         schedule={"mode": "async", "epochs_rgb": 1, "epochs_depth": 1, "epochs_fused": 1}))
    rd = Path(Trainer(base, progress=False).run()["run_dir"])
    plain = torch.load(rd / "model.pt", weights_only=True)["model"]
    cfg = make(cfg_dict(toy, tmp_path, "fine", model={"arch": "edge_lite", "fine_head": True,
                                                     "init_from": str(rd / "model.pt")},
                        schedule={"mode": "async", "epochs_rgb": 1, "epochs_depth": 1, "epochs_fused": 1}))
    t = Trainer(cfg, progress=False)
    done = {w: models.build_single(t.spec, w) for w in ("rgb", "depth")}
    fused = t.start_model("fused", done)
    own = fused.state_dict()
    assert all(torch.equal(own[k], v) for k, v in plain.items())  # every plain tensor copied
    assert set(own) - set(plain) and all(k.startswith("refine.") for k in set(own) - set(plain))
    # a 4-class model: the classifier's shape differs, named with both shapes
    four = models.build(models.ModelSpec("edge_lite", 4, 3, pretrained=False))
    with pytest.raises(ValueError, match=r"classifier\.weight has shape \(6, 64, 1, 1\), this model \(4, 64, 1, 1\)"):
        init_from_file(four, rd / "model.pt")
    other = models.build(models.ModelSpec("rgb_hha", 6, 3, width_mult=0.125, pretrained=False))
    with pytest.raises(ValueError, match="tensors this model lacks .*another architecture"):
        init_from_file(other, rd / "model.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"model\.init_from: .*junk\.pt is not a readable torch file"):
        init_from_file(four, junk)
    with pytest.raises(ValueError, match=r"model\.init_from: .*nope\.pt is not a file"):
        make(cfg_dict(toy, tmp_path, "x", model={"arch": "edge_lite", "init_from": str(tmp_path / "nope.pt")}))
    with pytest.raises(ValueError, match=r"model\.fine_head: only edge_lite"):
        make(cfg_dict(toy, tmp_path, "x", model={"arch": "rgb_hha", "fine_head": True}))


def test_a_stop_repeated_after_the_run_ended_is_still_the_same_stop():
    """A toy run can checkpoint and end before the forwarded copy of its group's signal arrives:
    putting the handlers back waits out the repeat window, so that copy does not kill the process."""
    code = """
import os, signal, threading, time
from training.stopping import StopSignals
s = StopSignals()
s.REPEAT_S = 0.5
s.install()
os.kill(os.getpid(), signal.SIGTERM)
threading.Timer(0.1, os.kill, (os.getpid(), signal.SIGTERM)).start()
t0 = time.monotonic()
s.restore()
print("restored", signal.getsignal(signal.SIGTERM) == signal.SIG_DFL, time.monotonic() - t0 >= 0.3, flush=True)
"""
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, (p.returncode, p.stderr)
    assert p.stdout.split() == ["restored", "True", "True"], p.stdout


def test_a_stop_signal_repeated_later_acts_as_it_would_have():
    """After the stop's own repeats, a further signal is the operator insisting (a second Ctrl-C):
    the handler before ours acts on it, here SIGTERM's default, which ends the process."""
    import signal

    code = """
import os, signal, time
from training.stopping import StopSignals
s = StopSignals()
s.REPEAT_S = 0.3
s.install()
os.kill(os.getpid(), signal.SIGTERM); os.kill(os.getpid(), signal.SIGTERM)
print("asked", signal.Signals(s.signum).name, flush=True)
time.sleep(0.5)
os.kill(os.getpid(), signal.SIGTERM)
time.sleep(5)
print("survived", flush=True)
"""
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.stdout.split() == ["asked", "SIGTERM"], (p.stdout, p.stderr)
    assert p.returncode == -signal.SIGTERM
