"""Long training on small machines: mid-epoch checkpoints with exact resume, throughput in
metrics.json, the depth-encoding cache, random crops, the memory format."""
import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import toy_run_dict  # noqa: E402
from training import config as config_mod  # noqa: E402
from training import train as train_mod  # noqa: E402
from training.augment import VOID, AugmentConfig, augment  # noqa: E402
from training.data import SampleConfig, index_frames  # noqa: E402
from training.dataset import DepthCache, SegDataset  # noqa: E402
from training.depth_encoding import depth_encoder, depth_noise, encoder_ranges  # noqa: E402
from training.toydata import make_toy_dataset  # noqa: E402
from training.train import Trainer  # noqa: E402

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel


# whole epochs: the toy's 6 training frames in batches of 2 are 3 batches an epoch
RUN_DEFAULTS = {"run": {"seed": 5}, "schedule": {"epochs": 2, "val_frames": 1}}


def cfg_dict(root, out, name, **sections):
    return config_mod.from_dict(toy_run_dict(root, out, name, RUN_DEFAULTS, **sections), "test")


class Stopped(Exception):
    pass


class StopAfterCheckpoint(Trainer):
    """A session that ends right after writing the mid-epoch checkpoint at (epoch, batches)."""

    def __init__(self, *a, stop_at, **kw):
        super().__init__(*a, **kw)
        self.stop_at = stop_at

    def checkpoint_if_due(self, model, opt, phase, pos, clock, full, limit):
        super().checkpoint_if_due(model, opt, phase, pos, clock, full, limit)
        if (pos["epoch"], pos["batches"]) == self.stop_at:
            raise Stopped


def _weights(path):
    return torch.load(path, weights_only=True)["model"]


@pytest.mark.parametrize("stop_at,arch", [((0, 1), "rgb_hha"), ((1, 2), "rgb_hha"),
                                          pytest.param((1, 1), "edge_lite", marks=pytest.mark.slow)])
def test_a_run_stopped_inside_an_epoch_resumes_to_the_same_weights(toy, tmp_path, stop_at, arch):
    model = {"arch": arch}  # edge_lite trains in channels_last on the CPU, rgb_hha in NCHW
    straight = Path(Trainer(cfg_dict(toy, tmp_path, "straight", model=model), progress=False).run()["run_dir"])
    cfg = cfg_dict(toy, tmp_path, "stopped", model=model, run={"checkpoint_batches": 1})
    with pytest.raises(Stopped):
        StopAfterCheckpoint(cfg, progress=False, stop_at=stop_at).run()
    rd = tmp_path / "stopped"
    state = torch.load(rd / "checkpoints" / "full-last.pt", weights_only=True)
    epoch, batches = stop_at
    assert state["epoch"] == epoch - 1 and state["position"]["epoch"] == epoch
    assert state["position"]["batches"] == batches and not (rd / "model.pt").exists()
    Trainer(cfg, progress=False).run()
    a, b = _weights(straight / "model.pt"), _weights(rd / "model.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    ma = json.loads((straight / "metrics.json").read_text())["epochs"]
    mb = json.loads((rd / "metrics.json").read_text())["epochs"]
    assert [(e["epoch"], e["steps"], e["samples"], e["train_loss"]) for e in ma] == \
           [(e["epoch"], e["steps"], e["samples"], e["train_loss"]) for e in mb]
    assert [e["throughput"]["sessions"] for e in mb] == [2 if e["epoch"] == epoch else 1 for e in mb]
    assert mb[-1]["val"]["confusion"] == ma[-1]["val"]["confusion"]


class SignalAt(Trainer):
    """A run that gets a real SIGTERM from the outside once the batch at (epoch, batches) is done."""

    def __init__(self, *a, signal_at, **kw):
        super().__init__(*a, **kw)
        self.signal_at = signal_at

    def checkpoint_if_due(self, model, opt, phase, pos, clock, full, limit):
        written = super().checkpoint_if_due(model, opt, phase, pos, clock, full, limit)
        if (pos["epoch"], pos["batches"]) == self.signal_at:
            os.kill(os.getpid(), signal.SIGTERM)
        return written


def test_a_stop_signal_checkpoints_the_batch_just_done_and_resumes_to_the_same_weights(toy, tmp_path):
    straight = Path(Trainer(cfg_dict(toy, tmp_path, "straight"), progress=False).run()["run_dir"])
    # no checkpoint is due inside an epoch: the one at batch 2 of epoch 2 is the stop's own
    cfg = cfg_dict(toy, tmp_path, "signalled", run={"checkpoint_minutes": 60.0})
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(train_mod.TrainingStopped) as stopped:
        SignalAt(cfg, progress=False, signal_at=(1, 2)).run()
    assert signal.getsignal(signal.SIGTERM) is before  # the handlers before the run are back
    rd = tmp_path / "signalled"
    assert stopped.value.signum == signal.SIGTERM and stopped.value.checkpoint == rd / "checkpoints" / "full-last.pt"
    assert str(stopped.value) == (f"stopped by SIGTERM in phase full, epoch 2 of 2, after batch 2 of 3; "
                                  f"its position is in {rd / 'checkpoints' / 'full-last.pt'}")
    state = torch.load(rd / "checkpoints" / "full-last.pt", weights_only=True)
    assert state["epoch"] == 0 and state["position"]["epoch"] == 1 and state["position"]["batches"] == 2
    assert not (rd / "model.pt").exists()
    Trainer(cfg, progress=False).run()
    a, b = _weights(straight / "model.pt"), _weights(rd / "model.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_stop_signal_in_the_last_batch_lets_the_run_finish_and_passes_the_signal_on(toy, tmp_path):
    got = []
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: got.append(signum))
    try:
        rd = Path(SignalAt(cfg_dict(toy, tmp_path, "last"), progress=False, signal_at=(1, 3)).run()["run_dir"])
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert got == [signal.SIGTERM]  # once, after model.pt was written, to the handler that was there before
    assert (rd / "model.pt").exists()
    assert [e["epoch"] for e in json.loads((rd / "metrics.json").read_text())["epochs"]] == [0, 1]


def test_resume_inside_an_epoch_refuses_another_batch_size(toy, tmp_path):
    cfg = cfg_dict(toy, tmp_path, "bs", run={"checkpoint_batches": 1}, schedule={"epochs": 1})
    with pytest.raises(Stopped):
        StopAfterCheckpoint(cfg, progress=False, stop_at=(0, 1)).run()
    other = cfg_dict(toy, tmp_path, "bs", schedule={"epochs": 1, "batch_size": 3})
    with pytest.raises(ValueError, match="schedule.batch_size 2 on 1 process.*this run has 3"):
        Trainer(other, progress=False).run()


def test_checkpoints_by_the_clock_and_throughput_in_metrics(toy, tmp_path, monkeypatch):
    written = []
    real = train_mod._atomic_torch

    def spy(path, obj):
        written.append((Path(path).name, obj.get("position", {}).get("batches")))
        real(path, obj)

    monkeypatch.setattr(train_mod, "_atomic_torch", spy)
    # a checkpoint is due after every batch; none after an epoch's last, which its end writes
    cfg = cfg_dict(toy, tmp_path, "clock", run={"checkpoint_minutes": 1e-9}, schedule={"epochs": 1})
    rd = Path(Trainer(cfg, progress=False).run()["run_dir"])
    assert [w for w in written if w[0] == "full-last.pt"] == [("full-last.pt", 1), ("full-last.pt", 2),
                                                               ("full-last.pt", None)]
    e = json.loads((rd / "metrics.json").read_text())["epochs"][0]
    tp = e["throughput"]
    assert e["samples"] == 6 and tp["sessions"] == 1 and tp["frames_per_s"] > 0
    assert tp["data_s"] > 0 and tp["compute_s"] > 0 and 0 < tp["data_share"] < 1 and tp["checkpoint_s"] > 0
    assert tp["frames_per_s"] == pytest.approx(6 / (tp["data_s"] + tp["compute_s"]), rel=1e-2)
    assert e["val_seconds"] > 0
    with pytest.raises(ValueError, match="run.checkpoint_minutes"):
        cfg_dict(toy, tmp_path, "x", run={"checkpoint_minutes": -1})


PAUSE_S = 0.6


def test_a_batch_the_process_was_paused_in_is_left_out_of_the_rate(toy, tmp_path, monkeypatch):
    import subprocess
    import time

    real_step, calls = train_mod.train_step, []

    def step_with_a_pause(*a, **kw):
        calls.append(1)
        if len(calls) == 2:  # epoch 1's second batch: paused for real (SIGSTOP), continued by another process
            subprocess.Popen(["sh", "-c", f"sleep {PAUSE_S}; kill -CONT {os.getpid()}"])
            os.kill(os.getpid(), signal.SIGSTOP)
        return real_step(*a, **kw)

    monkeypatch.setattr(train_mod, "train_step", step_with_a_pause)
    before = signal.getsignal(signal.SIGCONT)
    t0 = time.monotonic()
    rd = Path(Trainer(cfg_dict(toy, tmp_path, "paused"), progress=False).run()["run_dir"])
    assert time.monotonic() - t0 >= PAUSE_S
    assert signal.getsignal(signal.SIGCONT) is before
    first, second = json.loads((rd / "metrics.json").read_text())["epochs"]
    tp = first["throughput"]
    assert first["samples"] == 6 and tp["paused_batches"] == 1 and tp["paused_s"] >= PAUSE_S
    busy = tp["data_s"] + tp["compute_s"]
    assert busy < first["seconds"] - PAUSE_S  # the pause is in the epoch's wall time, not its busy time
    assert tp["frames_per_s"] == pytest.approx(4 / busy, rel=1e-2)  # the other two batches of 2 frames
    assert second["throughput"]["paused_batches"] == 0 and second["throughput"]["paused_s"] == 0


def test_loader_keeps_the_shuffled_order_and_skips_whole_batches(toy, tmp_path):
    from torch.utils.data import DataLoader

    class Indices(torch.utils.data.Dataset):
        def __len__(self):
            return 6

        def __getitem__(self, i):
            return i

        def set_epoch(self, epoch):
            pass

    t = Trainer(cfg_dict(toy, tmp_path, "order", schedule={"batch_size": 4}), progress=False)
    ds = Indices()
    g = torch.Generator().manual_seed((5 * 1000 + 0) * 100_003 + 1)
    old = [b.tolist() for b in DataLoader(ds, 4, shuffle=True, generator=g)]  # how epochs were drawn before
    new = [b.tolist() for b in t.loader(ds, "full", 1)]
    assert new == old and sorted(sum(old, [])) == list(range(6))
    assert [b.tolist() for b in t.loader(ds, "full", 1, skip_batches=1)] == old[1:]


def _toy_copy(tmp_path):
    return make_toy_dataset(tmp_path / "data", species=1, instances=2, frames=2)


def test_a_cache_that_cannot_be_made_is_a_data_cache_error(tmp_path):
    _, readers = index_frames(_toy_copy(tmp_path))
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match=r"^data\.cache: cannot keep the cache in .*file/cache: Not a directory"):
        DepthCache(tmp_path / "file" / "cache", readers, "hha", encoder_ranges("hha"), (40, 32))


def test_depth_cache_gives_the_same_samples_and_is_keyed(tmp_path):
    root = _toy_copy(tmp_path)
    refs, readers = index_frames(root)
    cfg = SampleConfig(40, 32, 6)
    norm = {"rgb_mean": [0.5] * 3, "rgb_std": [0.25] * 3, "depth_mean": 0.5, "depth_std": 0.25}
    enc = depth_encoder("hha")
    cache = DepthCache(tmp_path / "cache", readers, "hha", encoder_ranges("hha"), (40, 32))
    plain = SegDataset(refs, readers, cfg, enc, None, norm, AugmentConfig(), 1)
    cached = SegDataset(refs, readers, cfg, enc, None, norm, AugmentConfig(), 1, cache)
    for pass_ in range(2):  # the first pass encodes and writes, the second reads back
        for i in range(len(refs)):
            a, b = plain[i], cached[i]
            for k in ("rgb", "depth", "labels"):
                assert torch.equal(a[k], b[k]), (pass_, i, k)
    assert (cache.misses, cache.hits) == (len(refs), len(refs))
    dirs = sorted(p.name for p in (tmp_path / "cache").iterdir())
    assert len(dirs) == 2 and all((tmp_path / "cache" / d / "key.json").is_file() for d in dirs)
    # another size is another key; a rewritten depth file is a miss
    other = DepthCache(tmp_path / "cache", readers, "hha", encoder_ranges("hha"), (45, 37))
    assert set(other.dirs.values()).isdisjoint(cache.dirs.values())
    depth = readers[refs[0].recording].path / readers[refs[0].recording].entries[refs[0].index]["depth"]
    st = depth.stat()
    os.utime(depth, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert cache.get(refs[0]) is None and cache.get(refs[1]) is not None
    # per-sample noise: the cache is not used
    noisy = SegDataset(refs, readers, cfg, enc, depth_noise("kinect"), norm, None, 1, cache)
    assert noisy.cache is None


def test_random_crop_keeps_alignment_and_pads_with_void():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (20, 24, 3), dtype=np.uint8)
    labels = rng.integers(0, 6, (20, 24), dtype=np.uint8)
    enc = np.repeat(labels[..., None] * 40, 3, axis=2).astype(np.uint8)
    for cfg in (AugmentConfig(jitter=0.0, crop="16x12"), AugmentConfig(jitter=0.0, scale_min=1.0, scale_max=1.0,
                                                                       crop="16x12")):
        r, e, lab = augment(rgb, enc, labels, cfg, np.random.default_rng(3))
        assert r.shape == (12, 16, 3) and e.shape == (12, 16, 3) and lab.shape == (12, 16)
        valid = lab != VOID
        assert np.array_equal(e[..., 0][valid], (lab[valid] * 40).astype(np.uint8))
    _, _, lab = augment(rgb, enc, labels, AugmentConfig(flip=False, jitter=0.0, scale_min=1.0, scale_max=1.0,
                                                        crop="30x20"), np.random.default_rng(3))
    assert lab.shape == (20, 30) and (lab == VOID).sum() == 20 * 6
    with pytest.raises(ValueError, match=r"augment\.crop: expected WxH"):
        config_mod.from_dict({"data": {"root": "x"}, "augment": {"crop": "16"}}, "test")


def test_a_run_with_cache_crop_and_channels_last(toy, tmp_path):
    cfg = cfg_dict(toy, tmp_path, "fast", run={"memory_format": "channels_last"},
                   data={"cache": str(tmp_path / "cache")},
                   augment={"crop": "32x24"}, schedule={"epochs": 1})
    rd = Path(Trainer(cfg, progress=False).run()["run_dir"])
    e = json.loads((rd / "metrics.json").read_text())["epochs"][0]
    assert e["samples"] == 6 and np.isfinite(e["train_loss"])
    assert len(list((tmp_path / "cache").glob("*/*.npy"))) == 6 + 1  # the training frames, val_frames = 1


def test_memory_format_auto_is_channels_last_for_edge_lite_on_the_cpu(toy, tmp_path):
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    lite = cfg_dict(toy, tmp_path, "m", model={"arch": "edge_lite"})
    assert train_mod.memory_format(lite, cpu) == torch.channels_last
    assert train_mod.memory_format(lite, cuda) == torch.contiguous_format  # not measured there
    assert train_mod.memory_format(cfg_dict(toy, tmp_path, "m"), cpu) == torch.contiguous_format  # SegNet
    forced = cfg_dict(toy, tmp_path, "m", run={"memory_format": "channels_last"})
    assert train_mod.memory_format(forced, cuda) == torch.channels_last
    with pytest.raises(ValueError, match="run.memory_format: expected auto, channels_last or contiguous"):
        cfg_dict(toy, tmp_path, "m", run={"memory_format": "nhwc"})
