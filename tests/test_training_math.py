"""Pure maths of training: class weights, metrics, augmentation (numpy only, no runner)."""
import numpy as np
import pytest

from training.augment import AugmentConfig, augment, color_jitter, scale_crop
from training.metrics import (Evaluator, boundary_f1, confusion, half_width, iou, recall, summarize,
                              thickness_counts, total_accuracy)
from training.weights import PixelCounter, median_frequency_weights

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

VOID = 255


def test_median_frequency_hand_computed_with_absent_class():
    # image A: 6 px of class 0, 2 px of class 1; image B: 4 px class 0, 4 px class 2 (class 3 absent)
    pc = PixelCounter(4)
    pc.add(np.array([[0, 0, 0, 0], [0, 0, 1, 1]], np.uint8))
    pc.add(np.array([[0, 0, 2, 2], [0, 0, 2, 2]], np.uint8))
    assert pc.class_pixels.tolist() == [10, 2, 4, 0]
    assert pc.image_pixels.tolist() == [16, 8, 8, 0]
    w = median_frequency_weights(pc.class_pixels, pc.image_pixels)
    freq = np.array([10 / 16, 2 / 8, 4 / 8])
    med = np.median(freq)  # 0.5
    assert np.all(np.isfinite(w))
    np.testing.assert_allclose(w[:3], med / freq)
    assert w[3] == 0.0
    np.testing.assert_allclose(w[:3], [0.8, 2.0, 1.0])


def test_weights_ignore_void_and_nothing_present():
    pc = PixelCounter(3)
    pc.add(np.array([[VOID, VOID], [1, 1]], np.uint8))
    assert pc.class_pixels.tolist() == [0, 2, 0] and pc.image_pixels.tolist() == [0, 2, 0]
    assert median_frequency_weights([0, 0, 0], [0, 0, 0]).tolist() == [0, 0, 0]


def test_confusion_and_metrics_against_hand_computed():
    gt = np.array([[0, 0, 1, 1], [2, 2, 3, VOID]], np.uint8)
    pred = np.array([[0, 1, 1, 1], [2, 3, 3, 0]], np.uint8)
    cm = confusion(gt, pred, 4)
    expect = np.array([[1, 1, 0, 0], [0, 2, 0, 0], [0, 0, 1, 1], [0, 0, 0, 1]])
    assert cm.tolist() == expect.tolist()  # the void pixel (predicted 0) is not counted
    np.testing.assert_allclose(recall(cm), [0.5, 1.0, 0.5, 1.0])
    np.testing.assert_allclose(iou(cm), [1 / 2, 2 / 3, 1 / 2, 1 / 2])
    assert total_accuracy(cm) == pytest.approx(5 / 7)
    # paper's total: tree classes only (here ids 2, 3 of names ground, sky, wood, leaf)
    s = summarize(cm, ["ground", "sky", "wood", "leaf"])
    assert s["total_accuracy_tree"] == pytest.approx(2 / 3)
    assert s["miou"] == pytest.approx(np.mean([1 / 2, 2 / 3, 1 / 2, 1 / 2]))


def test_absent_class_has_no_recall_not_zero():
    cm = confusion(np.zeros((2, 2), np.uint8), np.zeros((2, 2), np.uint8), 3)
    s = summarize(cm, ["ground", "sky", "leaf"])
    assert s["recall"]["sky"] is None and s["recall"]["ground"] == 1.0
    assert s["miou"] == 1.0


def test_confusion_rejects_bad_predictions():
    with pytest.raises(ValueError, match="shape"):
        confusion(np.zeros((2, 2), np.uint8), np.zeros((3, 2), np.uint8), 2)
    with pytest.raises(ValueError, match="< 2"):
        confusion(np.zeros((2, 2), np.uint8), np.full((2, 2), 5, np.uint8), 2)


def test_boundary_f1():
    gt = np.zeros((30, 30), np.uint8)
    gt[10:20, 10:20] = 1
    assert boundary_f1(gt, gt, 1, 2.0) == 1.0
    shifted = np.zeros_like(gt)
    shifted[10:20, 13:23] = 1  # 3 px to the right
    f_tight = boundary_f1(gt, shifted, 1, 2.0)
    f_loose = boundary_f1(gt, shifted, 1, 3.0)
    assert 0 < f_tight < 1 and f_loose == 1.0
    assert boundary_f1(gt, np.zeros_like(gt), 1, 2.0) == 0.0
    assert boundary_f1(np.zeros_like(gt), np.zeros_like(gt), 1, 2.0) is None


def test_thin_recall_by_half_width():
    gt = np.zeros((40, 60), np.uint8)
    gt[5, 5:55] = 4  # a 1-px twig: half-width <= 2
    gt[20:38, 10:50] = 4  # an 18-px-thick slab: its inside is > 8 px from background
    hw = half_width(gt == 4)
    assert hw[5, 30] <= 2 and hw[29, 30] > 8
    pred = np.zeros_like(gt)
    pred[20:38, 10:50] = 4  # finds the thick part, misses the thin one
    counts = thickness_counts(gt, pred, 4)
    assert counts[0, 0] >= 50 and counts[0, 1] == 0  # thin pixels: none recalled
    assert counts[3, 0] > 0 and counts[3, 1] == counts[3, 0]
    assert counts[:, 0].sum() == (gt == 4).sum()


def test_evaluator_groups_and_report():
    ev = Evaluator(["ground", "sky", "trunk", "branch", "twig", "leaf"])
    gt = np.array([[0, 2], [5, 5]], np.uint8)
    ev.add(gt, gt, "in_species")
    ev.add(gt, np.array([[0, 5], [5, 5]], np.uint8), "out_of_species")
    r = ev.report()
    assert r["groups"]["in_species"]["total_accuracy_tree"] == 1.0
    assert r["groups"]["out_of_species"]["total_accuracy_tree"] == pytest.approx(2 / 3)
    assert r["total_accuracy_tree"] == pytest.approx(5 / 6)
    assert np.asarray(r["confusion"]).sum() == 8 and r["images"] == 2


def test_a_frame_counts_once_overall_and_once_in_each_of_its_groups():
    ev = Evaluator(["ground", "sky", "trunk", "branch", "twig", "leaf"])
    gt = np.array([[0, 2], [3, 5]], np.uint8)
    ev.add(gt, np.array([[0, 3], [3, 5]], np.uint8), ("in_species", "species:oak"))  # trunk called branch
    ev.add(gt, gt, ("in_species", "species:elm"))
    r = ev.report()
    assert r["images"] == 2 and np.asarray(r["confusion"]).sum() == 8
    assert r["groups"]["in_species"]["pixels"] == 8
    assert r["groups"]["species:oak"]["total_accuracy_tree"] == pytest.approx(2 / 3)
    assert r["groups"]["species:elm"]["total_accuracy_tree"] == 1.0
    # 4 classes read off the same predictions: trunk and branch are both wood, so oak is exact there
    assert r["groups"]["species:oak"]["merged_4class_total"] == 1.0


def test_the_loso_grid_leaves_each_species_out_once_beside_one_model_of_all():
    from pathlib import Path

    from training.experiments import SCALES, grid

    species = ["elm", "oak", "yew"]
    runs = grid("loso", "cpu", "DATA", Path("OUT"), species=species)
    assert [r["run"]["name"] for r in runs] == ["loso-rgb_hha-c6-all", "loso-rgb_hha-c6-without-elm",
                                                "loso-rgb_hha-c6-without-oak", "loso-rgb_hha-c6-without-yew"]
    assert [r["split"]["train_species"] for r in runs] == [species, ["oak", "yew"], ["elm", "yew"], ["elm", "oak"]]
    assert {r["split"]["train_frames_total"] for r in runs} == {SCALES["cpu"]["species_train_frames"]}
    assert all(r["data"]["num_classes"] == 6 and r["schedule"]["mode"] == "async" for r in runs)
    with pytest.raises(ValueError, match="at least 3"):
        grid("loso", "cpu", "DATA", Path("OUT"), species=["elm", "oak"])


def test_the_loso_table_sets_each_left_out_species_beside_its_trained_figures():
    from training.experiments import loso_rows

    def run(left_out, totals):
        return {"key": {"left_out": left_out},
                "groups": {f"species:{s}": {"total_accuracy_tree": v, "merged_4class_total": v + 0.05}
                           for s, v in totals.items()}}

    runs = [run(None, {"elm": 0.80, "oak": 0.70, "yew": 0.60}),
            run("elm", {"elm": 0.75, "oak": 0.72, "yew": 0.62}),
            run("oak", {"elm": 0.82, "oak": 0.64, "yew": 0.58}),
            run("yew", {"elm": 0.78, "oak": 0.68, "yew": 0.57})]
    rows = loso_rows(runs)
    elm = next(r for r in rows if r.startswith("| elm |"))
    # trained on all: 0.80; kept by the models without oak and without yew: (0.82 + 0.78) / 2; left out 0.75
    assert elm == "| elm | 0.800 (0.850) | 0.800 (0.850) | 0.750 (0.800) | -5.0 (-5.0) |"
    oak = next(r for r in rows if r.startswith("| oak |"))
    assert oak == "| oak | 0.700 (0.750) | 0.700 (0.750) | 0.640 (0.690) | -6.0 (-6.0) |"  # kept: (0.72 + 0.68) / 2
    mean = rows[-1]
    assert mean.startswith("| **mean of 3** |")
    # kept: (0.80 + 0.70 + 0.60) / 3 = 0.700 (yew: (0.62 + 0.58) / 2); left out (0.75 + 0.64 + 0.57) / 3 = 0.653
    assert "| 0.700 (0.750) | 0.653 (0.703) | -4.7 (-4.7) |" in mean


def test_augment_is_deterministic_and_keeps_alignment():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (20, 24, 3), dtype=np.uint8)
    labels = rng.integers(0, 6, (20, 24), dtype=np.uint8)
    enc = np.repeat(labels[..., None] * 40, 3, axis=2).astype(np.uint8)  # encoding tied to the labels
    cfg = AugmentConfig(jitter=0.0)
    a = augment(rgb, enc, labels, cfg, np.random.default_rng(7))
    b = augment(rgb, enc, labels, cfg, np.random.default_rng(7))
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    _, e2, l2 = a
    valid = l2 != VOID
    assert np.array_equal(e2[..., 0][valid], (l2[valid] * 40).astype(np.uint8))  # geometry applied alike
    assert np.all(e2[~valid] == 0)


def test_scale_crop_pads_with_void_and_color_jitter_bounds():
    labels = np.ones((10, 10), np.uint8)
    _, _, lab = scale_crop(np.zeros((10, 10, 3), np.uint8), np.zeros((10, 10, 1), np.uint8), labels, 0.5,
                           np.random.default_rng(0))
    assert (lab == 1).sum() == 25 and (lab == VOID).sum() == 75
    img = np.full((4, 4, 3), 200, np.uint8)
    assert np.all(color_jitter(img, 1.5, 1.0, 1.0) == 255)
    assert np.all(color_jitter(img, 0.5, 1.0, 1.0) == 100)


def test_depth_encoders_by_name(small_intrinsics):
    from training.depth_encoding import CHANNELS, depth_encoder, encoder_ranges

    depth = np.full((48, 64), 3.0, np.float32)
    depth[:5] = np.nan
    for name in ("inverse_depth", "hha", "ha"):
        enc = depth_encoder(name)(depth, small_intrinsics, (0, 1, 0), 1.5)
        assert enc.dtype == np.uint8 and enc.shape == (48, 64, CHANNELS[name])
        assert np.all(enc[:5] == 0) and np.all(enc[5:] > 0)  # 0 is reserved for invalid depth
    # nearer is brighter in the inverse-depth image
    near = depth_encoder("inverse_depth")(np.full((4, 4), 1.0, np.float32), small_intrinsics)
    far = depth_encoder("inverse_depth")(np.full((4, 4), 8.0, np.float32), small_intrinsics)
    assert int(near[0, 0, 0]) > int(far[0, 0, 0]) > 0
    assert "depth_max" in encoder_ranges("hha") and encoder_ranges("inverse_depth") == {"depth_m": [0.3, 12.0]}
    with pytest.raises(ValueError, match="data.depth_encoding: unknown"):
        depth_encoder("hsv")
    with pytest.raises(ValueError, match="data.depth_encoding: unknown encoding 'standin_hha'"):
        depth_encoder("standin_hha")


def test_kinect_noise_by_name(small_intrinsics):
    from training.depth_encoding import depth_noise

    depth = np.full((48, 64), 3.0, np.float32)
    noisy = depth_noise("kinect")(depth, small_intrinsics, np.random.default_rng(0))
    assert noisy.shape == depth.shape and noisy.dtype == np.float32
    assert not np.array_equal(np.nan_to_num(noisy), depth)
    assert depth_noise("none") is None
    with pytest.raises(ValueError, match="data.noise: unknown"):
        depth_noise("salt")


def test_six_class_confusion_merges_into_wood_and_leaf():
    import numpy as np

    from training.metrics import merge_to_four, summarize

    cm6 = np.zeros((6, 6), np.int64)
    cm6[2, 3] = 10  # trunk predicted as branch: right in 4 classes
    cm6[4, 4] = 5
    cm6[4, 5] = 5   # twig as leaf: wrong in both
    cm6[5, 5] = 20
    cm6[0, 0] = 7
    m = merge_to_four(cm6)
    assert m.tolist() == [[7, 0, 0, 0], [0, 0, 0, 0], [0, 0, 15, 5], [0, 0, 0, 20]]
    assert summarize(m, ["ground", "sky", "wood", "leaf"])["total_accuracy_tree"] == 35 / 40


# -- the output-stride ceiling (training.ceiling) ------------------------------------------
def test_stride_oracle_keeps_aligned_blocks_and_loses_sub_block_lines():
    from training.ceiling import ceiling, oracle_labels, report

    square = np.zeros((16, 16), np.uint8)
    square[4:12, 4:12] = 2  # two by two blocks of 4x4: bilinear scores round only its 4 corner pixels
    got = oracle_labels(square, 4, 6)
    lost = (square == 2) & (got != 2)
    assert lost.sum() == 4 and all(lost[r, c] for r in (4, 11) for c in (4, 11))
    assert ((got == 2) <= (square == 2)).all()  # and no background pixel turns trunk
    line = np.zeros((12, 16), np.uint8)
    line[:, 9] = 4  # 1 px wide: a quarter of its blocks' area, background wins everywhere
    assert np.array_equal(oracle_labels(line, 4, 6), np.zeros_like(line))
    assert np.array_equal(oracle_labels(line, 1, 6), line)
    # void counts for no class: a block half void, half leaf is all leaf
    half = np.zeros((8, 8), np.uint8)
    half[:4, :4] = VOID
    half[:4, 4:] = 5
    assert (oracle_labels(half, 4, 6)[:4, 4:] == 5).all()
    cms = ceiling([line, square], [1, 4])
    rep = report(cms)
    assert rep["1"]["six"]["total_accuracy_tree"] == 1.0
    # stride 4: the 12 line pixels lost, 60 of the square's 64 kept
    assert rep["4"]["six"]["total_accuracy_tree"] == pytest.approx(60 / 76)
    assert rep["4"]["six"]["recall"]["twig"] == 0.0 and rep["4"]["six"]["recall"]["trunk"] == pytest.approx(60 / 64)
    # four classes: trunk and twig are both wood, the twig is still lost
    assert rep["4"]["four"]["recall"]["wood"] == pytest.approx(60 / 76)


def test_stride_oracle_rejects_bad_input():
    from training.ceiling import oracle_labels

    with pytest.raises(ValueError, match="stride: expected >= 1"):
        oracle_labels(np.zeros((4, 4), np.uint8), 0, 6)
    with pytest.raises(ValueError, match=r"expected an HxW image, got shape \(4, 4, 3\)"):
        oracle_labels(np.zeros((4, 4, 3), np.uint8), 2, 6)
