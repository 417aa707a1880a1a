"""A trainable model from a shipped bundle, and the cheaper variants it seeds: the recovered
torch network predicts what the bundle predicts; the half-size RGB branch, the pooled depth
branch and the 1x1 fusion build, train and start from a 3x3 checkpoint; the training config
rejects values of the wrong type."""
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")

from training import config as config_mod  # noqa: E402
from training.models import ModelSpec, build  # noqa: E402

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

ROOT = Path(__file__).resolve().parents[1]
BUNDLE = ROOT / "models" / "default"


@pytest.mark.slow
def test_fast_variants_cost_less_and_keep_the_output_size():
    from training.models import count_parameters

    torch.manual_seed(0)
    base = build(ModelSpec("edge_lite", 6, 3, pretrained=False, fine_head=True))
    fast = build(ModelSpec("edge_lite", 6, 3, pretrained=False, fine_head=True, depth_pool=4, fusion_kernel=1,
                           rgb_scale=0.5))
    assert fast.fusion[0].kernel_size == (1, 1) and base.fusion[0].kernel_size == (3, 3)
    # the same tensors but the fusion conv's kernel: a base checkpoint seeds the fast model
    assert count_parameters(base) - count_parameters(fast) == 64 * 128 * 8
    rgb, depth = torch.randn(2, 3, 53, 67), torch.randn(2, 3, 53, 67)  # odd sizes survive the pooling

    seen = {}

    def record(name):
        def hook(module, inputs, output):
            seen[name] = tuple(inputs[0].shape)
        return hook
    fast.rgb_branch.encoder._conv_stem.register_forward_hook(record("rgb"))
    fast.depth_branch.encoder._conv_stem.register_forward_hook(record("depth"))
    out = fast(rgb, depth)
    assert out.shape == (2, 6, 53, 67)
    assert seen["rgb"][-2:] == (27, 34) and seen["depth"][-2:] == (14, 17)  # half and quarter, ceil
    out.sum().backward()
    assert all(p.grad is not None for p in fast.parameters())


def test_rgb_scale_needs_the_full_resolution_head():
    with pytest.raises(ValueError, match="rgb_scale: only 0.5, and only for edge_lite with fine_head"):
        build(ModelSpec("edge_lite", 6, 3, pretrained=False, rgb_scale=0.5))
    with pytest.raises(ValueError, match="fusion_kernel: expected 1 or 3, got 5"):
        build(ModelSpec("edge_lite", 6, 3, pretrained=False, fusion_kernel=5))


def test_init_from_sums_a_3x3_fusion_into_a_1x1(tmp_path):
    from training.train import init_from_file

    torch.manual_seed(1)
    base = build(ModelSpec("edge_lite", 6, 3, pretrained=False))
    path = tmp_path / "base.pt"
    torch.save({"model": base.state_dict()}, path)
    fast = build(ModelSpec("edge_lite", 6, 3, pretrained=False, fusion_kernel=1))
    assert init_from_file(fast, path) == []
    w3 = base.fusion[0].weight.detach()
    assert torch.allclose(fast.fusion[0].weight.detach()[..., 0, 0], w3.sum(dim=(2, 3)))
    # on a constant input the two fusion convs agree (away from the zero-padded border)
    x = torch.ones(1, 128, 9, 9)
    a, b = base.fusion[0](x)[..., 4, 4], fast.fusion[0](x)[..., 4, 4]
    assert torch.allclose(a, b, atol=1e-4)


def test_training_config_rejects_wrong_types():
    d = {"data": {"root": "x"}, "schedule": {"epochs": "3"}}
    with pytest.raises(ValueError, match=r"^t: schedule\.epochs: expected an integer, got str '3'$"):
        config_mod.from_dict(d, "t")
    with pytest.raises(ValueError, match=r"schedule\.lr: expected a number, got str '0\.01'"):
        config_mod.from_dict({"data": {"root": "x"}, "schedule": {"lr": "0.01"}}, "t")
    with pytest.raises(ValueError, match=r"model\.fine_head: expected true or false, got int 1"):
        config_mod.from_dict({"data": {"root": "x"}, "model": {"fine_head": 1}}, "t")
    with pytest.raises(ValueError, match=r"schedule\.epochs: expected an integer, got bool True"):
        config_mod.from_dict({"data": {"root": "x"}, "schedule": {"epochs": True}}, "t")
    with pytest.raises(ValueError, match=r"model\.rgb_scale: expected 1\.0, or 0\.5 with model\.fine_head = true"):
        config_mod.from_dict({"data": {"root": "x"}, "model": {"rgb_scale": 0.5}}, "t")
    # every mistake of a file at once, one line each, through the edge's schema reader
    with pytest.raises(ValueError) as info:
        config_mod.from_dict({"data": {"root": "x"}, "schedule": {"epochs": "3", "lr": "fast"},
                              "model": {"bogus": 1}, "augment": {"jitter": 2.0}}, "t")
    lines = str(info.value).splitlines()
    assert len(lines) == 4 and all(line.startswith("t: ") for line in lines), lines
    assert any("model.bogus: unknown key" in line for line in lines)
    assert any("augment.jitter: expected 0 <= jitter < 1" in line for line in lines)
    cfg = config_mod.from_dict({"data": {"root": "x"}, "schedule": {"lr": 1}, "split": {"test_instances": ["4"]}}, "t")
    assert cfg.schedule.lr == 1.0 and isinstance(cfg.schedule.lr, float) and cfg.split.test_instances == ["4"]


def test_shipped_config_files_load():
    for path in sorted((ROOT / "training" / "configs").glob("*.toml")):
        cfg = config_mod.load(path)
        assert cfg.model.arch == "edge_lite"


@pytest.mark.slow
def test_recovered_model_predicts_what_the_bundle_predicts(tmp_path):
    from edge.infer.bundle import load_bundle
    from edge.infer.selftest import feeds
    from training.recover import model_from_bundle, write_init
    from training.train import init_from_file

    torch.set_num_threads(2)
    model, bundle = model_from_bundle(BUNDLE)
    probe = np.load(BUNDLE / "probe.npz")
    f = feeds(load_bundle(BUNDLE), probe["rgb"], probe["depth"])
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    ref = ort.InferenceSession(str(BUNDLE / "model.onnx"), so, providers=["CPUExecutionProvider"]).run(None, f)[0]
    with torch.no_grad():
        out = model(torch.from_numpy(f["rgb"]), torch.from_numpy(f["depth"])).numpy()
    # the bundle quantizes activations, the torch model does not: labels agree, logits are close
    assert (out.argmax(1) == ref.argmax(1)).mean() >= 0.99
    assert np.median(np.abs(out - ref)) < 0.05 * np.median(np.abs(ref)) + 0.05
    # a model of random weights would agree with the bundle on far fewer pixels
    fresh = build(ModelSpec(**{**bundle["architecture"]["spec"], "pretrained": False})).eval()
    with torch.no_grad():
        rand = fresh(torch.from_numpy(f["rgb"]), torch.from_numpy(f["depth"])).numpy()
    assert (rand.argmax(1) == ref.argmax(1)).mean() < 0.9

    # the state file seeds a model of the same architecture exactly
    info = write_init(BUNDLE, tmp_path / "init.pt")
    assert info["tensors"] == len(model.state_dict())
    seeded = build(ModelSpec(**{**bundle["architecture"]["spec"], "pretrained": False}))
    assert init_from_file(seeded, tmp_path / "init.pt") == []
    assert all(torch.equal(a, b) for a, b in zip(seeded.state_dict().values(), model.state_dict().values()))


@pytest.mark.slow
def test_recover_names_a_folder_that_is_not_a_bundle(tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "edge.cli.main", "recover", str(tmp_path), "--out", str(tmp_path / "x.pt")],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().endswith("model.json: no such file (a bundle folder holds model.json and model.onnx)")
    assert len(r.stderr.strip().splitlines()) == 1
