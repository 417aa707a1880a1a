"""The fine head's widths, training the head alone on a trained model, distillation, and the
block mean that the pooled inputs use."""
import io
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import toy_run_dict  # noqa: E402
from training import config as config_mod  # noqa: E402
from training import models  # noqa: E402
from training.train import Teacher, Trainer  # noqa: E402

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

EDGE = {"arch": "edge_lite", "pretrained": False, "fine_head": True}
RUN = {"run": {"seed": 5}, "schedule": {"epochs": 1, "max_steps_per_epoch": 2, "val_frames": 2}}


def cfg(toy, out, name, **sections):
    return config_mod.from_dict(toy_run_dict(toy, out, name, RUN, **sections), "test")


@pytest.fixture(scope="module")
def base(toy, tmp_path_factory):
    """A trained edge model with the default head (24 / 16 channels)."""
    out = tmp_path_factory.mktemp("base")
    rd = Trainer(cfg(toy, out, "base", model=EDGE), progress=False).run()["run_dir"]
    return Path(rd) / "model.pt"


def _state(path):
    return torch.load(path, weights_only=True)["model"]


def test_head_widths_shape_the_head_and_are_checked():
    spec = models.ModelSpec("edge_lite", 6, 3, pretrained=False, fine_head=True, fine_width2=12, fine_width1=8)
    net = models.build(spec)
    assert net.refine.project[0].out_channels == 12 and net.refine.mix2[1].out_channels == 8
    assert net.refine.image[0].out_channels == 8 and net.refine.out.in_channels == 8
    with pytest.raises(ValueError, match="fine head's widths need fine_head"):
        models.ModelSpec("edge_lite", 6, 3, fine_width1=8).validate()
    with pytest.raises(ValueError, match="expected 1..64 channels, got 24, 0"):
        models.ModelSpec("edge_lite", 6, 3, fine_head=True, fine_width1=0).validate()


def test_a_head_without_residual_gives_the_logits_and_drops_the_stride4_upsampling():
    onnx = pytest.importorskip("onnx")
    kw = dict(pretrained=False, fine_head=True, fine_width2=8, fine_width1=4)
    torch.manual_seed(0)
    net = models.build(models.ModelSpec("edge_lite", 6, 3, fine_residual=False, fine_image_kernel=1, **kw)).eval()
    assert net.refine.image[0].kernel_size == (1, 1)
    torch.nn.init.normal_(net.refine.out.weight)
    rgb, depth = torch.rand(1, 3, 37, 45), torch.rand(1, 3, 37, 45)
    with torch.no_grad():
        stride2, fr = net.rgb_branch.forward_fine(net.rgb_input(rgb))
        head = net.refine(net.fused(fr, depth), stride2, rgb)
        assert torch.equal(net(rgb, depth), head)
        net.residual = True  # the same weights with the stride-4 logits added differ
        assert not torch.equal(net(rgb, depth), head)
        net.residual = False

    def graph(m):
        f = io.BytesIO()
        torch.onnx.export(m, (rgb, depth), f, opset_version=17, dynamo=False)
        return onnx.load_from_string(f.getvalue()).graph

    ops = [n.op_type for n in graph(net).node]
    residual = models.build(models.ModelSpec("edge_lite", 6, 3, **kw)).eval()
    ops_residual = [n.op_type for n in graph(residual).node]
    # one Resize (the classifier's logits to full size) and one Add fewer; the classifier is not run
    assert ops_residual.count("Resize") - ops.count("Resize") == 1
    assert ops_residual.count("Conv") - ops.count("Conv") == 1
    with pytest.raises(ValueError, match="fine_image_kernel: expected 3 or 1, got 5"):
        models.ModelSpec("edge_lite", 6, 3, fine_head=True, fine_image_kernel=5).validate()
    with pytest.raises(ValueError, match="options of the fine head; they need fine_head"):
        models.ModelSpec("edge_lite", 6, 3, fine_residual=False).validate()


def test_a_stem_joins_the_head_at_stride_2_and_starts_as_no_change():
    onnx = pytest.importorskip("onnx")
    kw = dict(pretrained=False, fine_head=True, fine_width2=8, fine_width1=4, rgb_scale=0.5)
    torch.manual_seed(0)
    net = models.build(models.ModelSpec("edge_lite", 6, 3, fine_stem=6, **kw)).eval()
    torch.nn.init.normal_(net.refine.out.weight)
    rgb, depth = torch.rand(1, 3, 37, 45), torch.rand(1, 3, 37, 45)
    assert net.refine.stem(rgb).shape == (1, 4, 19, 23)  # the image at stride 2, the head's full-size width
    with torch.no_grad():
        before = net(rgb, depth)
        for p in net.refine.stem.parameters():  # the path's last conv is zero: the stem cannot matter yet
            p.add_(torch.randn_like(p))
        assert torch.equal(net(rgb, depth), before)
    # ... but it trains: the zero conv has a gradient at once, and then the stem has one too
    loss = net(rgb, depth).logsumexp(1).mean()
    loss.backward()
    assert net.refine.stem_mix[1].weight.grad.abs().sum() > 0
    with torch.no_grad():
        torch.nn.init.normal_(net.refine.stem_mix[1].weight)
    net.zero_grad()
    net(rgb, depth).logsumexp(1).mean().backward()
    assert net.refine.stem[0].weight.grad.abs().sum() > 0
    with torch.no_grad():
        assert not torch.equal(net(rgb, depth), before)

    def convs(m):
        f = io.BytesIO()
        torch.onnx.export(m, (rgb, depth), f, opset_version=17, dynamo=False)
        return [n for n in onnx.load_from_string(f.getvalue()).graph.node if n.op_type == "Conv"]

    plain = models.build(models.ModelSpec("edge_lite", 6, 3, **kw)).eval()
    # five convs more: the strided 3x3, the stem's depthwise and pointwise, the mix's two
    assert len(convs(net)) - len(convs(plain)) == 5
    assert any(a.name == "strides" and list(a.ints) == [2, 2] and n.input[1].startswith("refine.stem.0")
               for n in convs(net) for a in n.attribute)
    with pytest.raises(ValueError, match="fine_stem: a path into the fine head; it needs fine_head"):
        models.ModelSpec("edge_lite", 6, 3, fine_stem=8).validate()
    with pytest.raises(ValueError, match="fine_stem: expected 0 .none. to 64 channels, got 65"):
        models.ModelSpec("edge_lite", 6, 3, fine_head=True, fine_stem=65).validate()


def test_a_strided_stem_starts_as_the_block_mean_and_the_3x3_stem(tmp_path):
    onnx = pytest.importorskip("onnx")
    from training.train import init_from_file

    kw = dict(pretrained=False, fine_head=True, fine_width2=8, fine_width1=4, rgb_scale=0.5, depth_pool=4)
    torch.manual_seed(0)
    mean = models.build(models.ModelSpec("edge_lite", 6, 3, **kw)).eval()
    for m in mean.modules():  # trained-looking statistics, so that every layer matters
        if isinstance(m, torch.nn.BatchNorm2d):
            torch.nn.init.uniform_(m.running_mean, -0.5, 0.5)
            torch.nn.init.uniform_(m.running_var, 0.5, 2.0)
    torch.nn.init.normal_(mean.refine.out.weight)
    torch.save({"model": mean.state_dict()}, tmp_path / "mean.pt")
    conv = models.build(models.ModelSpec("edge_lite", 6, 3, rgb_downsample="conv", **kw)).eval()
    assert conv.rgb_branch.encoder._conv_stem.kernel_size == (6, 6) and conv.rgb_pool == 1
    reshaped = []
    assert init_from_file(conv, tmp_path / "mean.pt", reshaped=reshaped) == []
    assert reshaped == ["rgb_branch.encoder._conv_stem.weight"]  # what schedule.lr_fresh trains at its rate
    rgb, depth = torch.rand(2, 3, 48, 64) * 2 - 1, torch.rand(2, 3, 48, 64)
    with torch.no_grad():
        np.testing.assert_allclose(conv(rgb, depth).numpy(), mean(rgb, depth).numpy(), rtol=0, atol=2e-4)
        # and the kernel is free to learn what the mean cannot hold: changed, it changes the output
        conv.rgb_branch.encoder._conv_stem.weight.add_(torch.randn(32, 3, 6, 6))
        assert (conv(rgb, depth) - mean(rgb, depth)).abs().max() > 1e-2

    def pools(m):
        f = io.BytesIO()
        torch.onnx.export(m, (rgb, depth), f, opset_version=17, dynamo=False)
        return [n.op_type for n in onnx.load_from_string(f.getvalue()).graph.node].count("AveragePool")

    assert (pools(mean), pools(conv)) == (2, 1)  # the depth branch's pool stays
    with pytest.raises(ValueError, match="rgb_downsample: expected mean, conv or block0, got 'max'"):
        models.ModelSpec("edge_lite", 6, 3, fine_head=True, rgb_scale=0.5, rgb_downsample="max").validate()
    with pytest.raises(ValueError, match="rgb_downsample: conv .* needs rgb_scale = 0.5, got 1.0"):
        models.ModelSpec("edge_lite", 6, 3, fine_head=True, rgb_downsample="conv").validate()
    with pytest.raises(ValueError, match=r"stem_from_pooled: expected a 3x3 kernel, got shape \(32, 3, 5, 5\)"):
        from training.models.efficientnet_lite import stem_from_pooled
        stem_from_pooled(torch.zeros(32, 3, 5, 5))


def test_an_encoder_halving_after_its_first_block_gives_the_head_full_size_features(tmp_path):
    from training.train import init_from_file

    kw = dict(pretrained=False, fine_head=True, fine_width2=8, fine_width1=4, rgb_scale=0.5, depth_pool=4)
    mean = models.build(models.ModelSpec("edge_lite", 6, 3, **kw)).eval()
    torch.save({"model": mean.state_dict()}, tmp_path / "mean.pt")
    block0 = models.build(models.ModelSpec("edge_lite", 6, 3, rgb_downsample="block0", **kw)).eval()
    reshaped = []
    assert init_from_file(block0, tmp_path / "mean.pt", reshaped=reshaped) == [] and reshaped == []
    rgb, depth = torch.rand(1, 3, 48, 64), torch.rand(1, 3, 48, 64)
    with torch.no_grad():
        s_mean, f_mean = mean.rgb_branch.forward_fine(mean.rgb_input(rgb))
        s_block0, f_block0 = block0.rgb_branch.forward_fine(block0.rgb_input(rgb))
        # the stride-2 skip at half the input's size, not a quarter; the deep features as before
        assert (s_mean.shape[-2:], s_block0.shape[-2:]) == ((12, 16), (24, 32))
        assert f_block0.shape == f_mean.shape == (1, 64, 6, 8)
        assert block0(rgb, depth).shape == (1, 6, 48, 64)
        # the skip is the stem and first block applied to the full-size image itself
        x = torch.nn.functional.relu6(block0.rgb_branch.encoder._bn0(block0.rgb_branch.encoder._conv_stem(rgb)))
        torch.testing.assert_close(block0.rgb_branch.encoder._blocks[0](x), s_block0)
    with pytest.raises(ValueError, match="rgb_downsample: block0 .* needs rgb_scale = 0.5, got 1.0"):
        models.ModelSpec("edge_lite", 6, 3, fine_head=True, rgb_downsample="block0").validate()


def test_config_errors_of_head_training_name_the_key(toy, tmp_path, base):
    with pytest.raises(ValueError, match=r"schedule\.trainable: expected all or fine_head, got 'head'"):
        cfg(toy, tmp_path, "x", model=EDGE, schedule={"trainable": "head"})
    with pytest.raises(ValueError, match=r"schedule\.trainable: fine_head .* needs model\.fine_head = true"):
        cfg(toy, tmp_path, "x", model={"arch": "edge_lite", "pretrained": False}, schedule={"trainable": "fine_head"})
    with pytest.raises(ValueError, match=r"schedule\.trainable: fine_head .*: set model\.init_from"):
        Trainer(cfg(toy, tmp_path, "x", model=EDGE, schedule={"trainable": "fine_head"}), progress=False)
    with pytest.raises(ValueError, match=r"model\.fine_width2, fine_width1: the fine head's widths need fine_head"):
        cfg(toy, tmp_path, "x", model={"arch": "edge_lite", "pretrained": False, "fine_width1": 8})
    with pytest.raises(ValueError, match=r"schedule\.distill_from: .*nope\.pt is not a file"):
        cfg(toy, tmp_path, "x", model=EDGE, schedule={"distill_from": str(tmp_path / "nope.pt")})
    with pytest.raises(ValueError, match=r"schedule\.distill_weight: expected 0\.\.1"):
        cfg(toy, tmp_path, "x", model=EDGE, schedule={"distill_weight": 1.5})


def test_a_narrower_head_trains_alone_on_the_trained_model(toy, tmp_path, base):
    c = cfg(toy, tmp_path, "narrow", model={**EDGE, "fine_width2": 8, "fine_width1": 4, "init_from": str(base)},
            schedule={"trainable": "fine_head", "lr": 0.05})
    t = Trainer(c, progress=False)
    start = t.start_model("full", {})
    old = _state(base)
    # everything but the head comes from the file; the head of other widths starts fresh, its
    # last conv at zero, so the model starts as the stride-4 classifier alone
    assert all(torch.equal(v, old[k]) for k, v in start.state_dict().items() if not k.startswith("refine."))
    assert not start.refine.out.weight.any() and not start.refine.out.bias.any()
    assert {n for n, p in start.named_parameters() if p.requires_grad} == \
        {n for n, _ in start.named_parameters() if n.startswith("refine.")}
    rd = Path(t.run()["run_dir"])
    new = _state(rd / "model.pt")
    frozen = [k for k in new if not k.startswith("refine.")]
    # weights and BatchNorm statistics of every frozen layer unchanged after two steps
    assert frozen and all(torch.equal(new[k], old[k]) for k in frozen)
    assert new["refine.out.weight"].shape == (6, 4, 1, 1) and new["refine.out.weight"].abs().sum() > 0
    assert not torch.equal(new["refine.image.1.running_mean"], torch.zeros(4))  # the head's own BN learns


def test_layers_new_to_a_loaded_model_train_at_their_own_rate(toy, tmp_path, base):
    from training.train import phase_optimizer

    c = cfg(toy, tmp_path, "stem", model={**EDGE, "fine_stem": 4, "init_from": str(base)},
            schedule={"lr": 0.001, "lr_fresh": 0.05, "freeze_bn": True})
    t = Trainer(c, progress=False)
    start = t.start_model("full", {})
    stem = {n for n, _ in start.named_parameters() if n.startswith("refine.stem")}
    assert len(stem) == 10 and t.fresh["full"] == stem  # the file supplies everything else
    opt = phase_optimizer("full", start, c, t.fresh["full"])
    groups = {g["name"]: g for g in opt.param_groups}
    assert {k: g["lr"] for k, g in groups.items()} == {"all": 0.001, "fresh": 0.05}
    by_id = {id(p): n for n, p in start.named_parameters()}
    assert {by_id[id(p)] for p in groups["fresh"]["params"]} == stem
    assert len(groups["all"]["params"]) + len(stem) == len(list(start.parameters()))
    rd = Path(t.run()["run_dir"])
    new = _state(rd / "model.pt")
    assert new["refine.stem_mix.1.weight"].abs().sum() > 0  # the zero conv has moved
    # without lr_fresh one group holds every parameter at lr, as before
    plain = cfg(toy, tmp_path, "stem-plain", model={**EDGE, "fine_stem": 4, "init_from": str(base)},
                schedule={"lr": 0.001})
    tp = Trainer(plain, progress=False)
    m = tp.start_model("full", {})
    assert [(g["name"], g["lr"]) for g in phase_optimizer("full", m, plain, tp.fresh["full"]).param_groups] == \
        [("all", 0.001)]
    with pytest.raises(ValueError, match=r"schedule\.lr_fresh: must be >= 0, got -1"):
        cfg(toy, tmp_path, "x", model=EDGE, schedule={"lr_fresh": -1.0})
    with pytest.raises(ValueError, match=r"schedule\.lr_fresh: .* needs schedule\.mode = \"sync\" and model\.init_from"):
        cfg(toy, tmp_path, "x", model=EDGE, schedule={"lr_fresh": 0.01})


def test_a_head_of_the_same_widths_is_taken_from_the_file(toy, tmp_path, base):
    c = cfg(toy, tmp_path, "same", model={**EDGE, "init_from": str(base)}, schedule={"trainable": "fine_head"})
    start = Trainer(c, progress=False).start_model("full", {})
    old = _state(base)
    assert all(torch.equal(v, old[k]) for k, v in start.state_dict().items())


def test_distillation_loss_is_zero_for_the_teachers_own_logits(toy, tmp_path, base):
    teacher = Teacher(base, 0.5, 2.0, torch.device("cpu"), torch.contiguous_format)
    g = torch.Generator().manual_seed(0)
    rgb, depth = torch.rand(2, 3, 37, 45, generator=g), torch.rand(2, 3, 37, 45, generator=g)
    own = teacher.net(rgb, depth)
    assert float(teacher.loss(own, rgb, depth)) == pytest.approx(0.0, abs=1e-5)
    other = own + torch.randn(own.shape, generator=g)
    assert float(teacher.loss(other, rgb, depth)) > 0.01
    # a run that learns from the teacher alone (weight 1) trains and writes its model
    c = cfg(toy, tmp_path, "kd", model={**EDGE, "fine_width1": 8, "init_from": str(base)},
            schedule={"trainable": "fine_head", "distill_from": str(base), "distill_weight": 1.0})
    rd = Path(Trainer(c, progress=False).run()["run_dir"])
    assert _state(rd / "model.pt")["refine.out.weight"].abs().sum() > 0
    bare = tmp_path / "bare.pt"
    torch.save({"model": _state(base)}, bare)
    with pytest.raises(ValueError, match=r"distill_from: .*bare\.pt has no model spec"):
        Teacher(bare, 0.5, 2.0, torch.device("cpu"), torch.contiguous_format)


@pytest.mark.parametrize("size", [(12, 8), (13, 9)])
def test_block_mean_is_the_ceil_mode_pool_and_exports_without_it_where_k_divides(size):
    onnx = pytest.importorskip("onnx")
    import torch.nn.functional as F

    from training.models.pooling import block_mean

    x = torch.rand(1, 3, *size)
    assert torch.equal(block_mean(x, 4), F.avg_pool2d(x, 4, ceil_mode=True))

    class Pool(torch.nn.Module):
        def forward(self, x):
            return block_mean(x, 4)

    f = io.BytesIO()
    torch.onnx.export(Pool(), (x,), f, opset_version=17, dynamo=False)
    (node,) = [n for n in onnx.load_from_string(f.getvalue()).graph.node if n.op_type == "AveragePool"]
    ceil = {a.name: a.i for a in node.attribute}.get("ceil_mode", 0)
    assert ceil == (0 if size == (12, 8) else 1)
    import onnxruntime as ort

    sess = ort.InferenceSession(f.getvalue(), providers=["CPUExecutionProvider"])
    (got,) = sess.run(None, {sess.get_inputs()[0].name: x.numpy()})
    np.testing.assert_allclose(got, block_mean(x, 4).numpy(), rtol=0, atol=1e-6)
