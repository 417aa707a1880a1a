"""Sampled species (--species sampled) and the held-out preset: the draws as pure functions, no GL."""
import colorsys
import json
import math
import types

import numpy as np
import pytest

from sim_sources import sampling as smp
from sim_sources import species as species_mod
from sim_sources.mesh import leaf_mask
from sim_sources.render import Sky
from sim_sources.species import LEAF_SHAPES, PER_LEVEL, SpeciesError, species_dict, species_from_dict

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

SIX = ["black_tupelo", "ca_black_oak", "eastern_cottonwood", "quaking_aspen", "sassafras", "weeping_willow"]
HELD_OUT = "london_plane"
N_TREES = 40


@pytest.fixture(scope="module")
def trees():
    """The first 40 sampled trees of seed 0 (the default pool, vary 1)."""
    return [smp.sample_tree(smp.Sampling(), 0, i) for i in range(N_TREES)]


def test_same_seed_and_instance_give_the_same_tree():
    a, b = smp.sample_tree(smp.Sampling(), 3, 5), smp.sample_tree(smp.Sampling(), 3, 5)
    assert json.dumps(a.record) == json.dumps(b.record)
    assert a.species == b.species and a.look == b.look
    other_instance, other_seed = smp.sample_tree(smp.Sampling(), 3, 6), smp.sample_tree(smp.Sampling(), 4, 5)
    assert other_instance.record["draw_seed"] != a.record["draw_seed"] != other_seed.record["draw_seed"]
    assert other_instance.species != a.species and other_seed.species != a.species


def test_draws_do_not_depend_on_the_order_of_the_pool():
    a = smp.sample_tree(smp.Sampling(pool=("sassafras", "quaking_aspen", "weeping_willow")), 0, 2)
    b = smp.sample_tree(smp.Sampling(pool=("weeping_willow", "sassafras", "quaking_aspen")), 0, 2)
    assert json.dumps(a.record) == json.dumps(b.record)
    assert a.record["pool"] == ["quaking_aspen", "sassafras", "weeping_willow"]


def test_the_held_out_preset_is_never_in_the_pool(trees, tmp_path):
    assert species_mod.held_out() == [HELD_OUT]
    assert species_mod.training_presets() == SIX
    assert species_mod.names_of("all") == SIX
    assert [s.name for s in species_mod.resolve_list("all")] == SIX
    assert HELD_OUT in species_mod.available() and species_mod.load(HELD_OUT).held_out
    assert [p.name for p in smp.Sampling().presets()] == SIX
    assert all(HELD_OUT not in (t.record["a"], t.record["b"]) and HELD_OUT not in t.record["pool"] for t in trees)
    with pytest.raises(SpeciesError, match="london_plane is a held-out species"):
        smp.Sampling(pool=("sassafras", HELD_OUT)).presets()
    # a user file marked held out is refused as well
    d = species_dict(species_mod.load("sassafras"))
    d.update(name="my_test_tree", held_out=True)
    p = tmp_path / "my_test_tree.json"
    p.write_text(json.dumps(d))
    with pytest.raises(SpeciesError, match="held-out"):
        smp.Sampling(pool=("quaking_aspen", str(p))).presets()


def test_around_and_between_presets(trees):
    modes = {t.record["mode"] for t in trees}
    assert modes == {"around", "between"}
    for t in trees:
        r = t.record
        assert r["a"] != r["b"]
        assert (r["weight"] == 0.0) == (r["mode"] == "around") and 0.0 <= r["weight"] < 1.0
        for key, p in r["params"].items():
            if not key.startswith("sim.") and key not in PER_LEVEL:
                assert p["blend"] == pytest.approx((1 - r["weight"]) * p["a"] + r["weight"] * p["b"], abs=1e-6)
    # every preset of the pool appears, as A and as B
    assert {t.record["a"] for t in trees} == set(SIX) and {t.record["b"] for t in trees} == set(SIX)


def test_values_stay_in_their_ranges(trees):
    for t in trees:
        sp = t.species
        assert sp.levels in (3, 4) and 0 <= sp.shape < smp.CROWN_SHAPES and sp.leaf_shape in LEAF_SHAPES
        for key, s in smp.TREE_SPREADS.items():
            assert s.lo <= getattr(sp, key) <= s.hi, key
        for key in PER_LEVEL:
            vals = getattr(sp, key)
            assert len(vals) == sp.levels + 1
            s = smp.LEVEL_SPREADS[key]
            assert all(s.lo <= (abs(v) if key == "rotate" else v) <= s.hi for v in vals), (key, vals)
        assert sp.branches[0] == 1 and all(isinstance(b, int) for b in sp.branches)
        assert all(s <= smp.TWIG_SEG_SPLITS_MAX for s in sp.seg_splits[sp.levels - 1:])
        lo, hi = sp.sim.height
        assert 4.0 <= lo <= hi <= 10.0
        for c in (sp.sim.bark_color, sp.sim.leaf_color, t.look.ground_color):
            assert len(c) == 3 and all(0.0 <= x <= 1.0 for x in c)
        # bark stays a bark colour: brownish-grey, never green or blue
        r, g, b = sp.sim.bark_color
        assert r >= b and sp.sim.leaf_color[1] >= max(sp.sim.leaf_color[0], sp.sim.leaf_color[2])
        L = t.look.lighting
        for key, rg in smp.LOOK_RANGES.items():
            assert rg.lo <= t.record["look"]["draws"][key] <= rg.hi, key
        assert 0.0 <= L.sun_azimuth_deg <= 360.0 and 5.0 <= L.sun_elevation_deg <= 85.0
        assert all(0.5 <= c <= 1.0 for c in L.sun_color)
        assert all(0.0 <= c <= 1.0 for c in (*t.look.sky.zenith, *t.look.sky.horizon))
        # the stem budget holds (rounding of the scaled counts aside)
        stems, leaves = smp.stem_estimate(sp)
        assert stems <= 1.1 * t.record["budget"]["stems"]["cap"] and leaves <= 1.01 * t.record["budget"]["leaves"]["cap"]


def test_the_draws_cover_the_vocabularies(trees):
    picks = [t.record["picks"] for t in trees]
    pool = smp.Sampling().presets()
    shapes = {p["shape"]["value"] for p in picks}
    leaf_shapes = {p["leaf_shape"]["value"] for p in picks}
    # crown and leaf shapes that no preset of the pool has are drawn too ("any": the whole vocabulary)
    assert shapes - {p.shape for p in pool} and leaf_shapes - {p.leaf_shape for p in pool}
    assert "palmate" in leaf_shapes and {"a", "b", "any"} <= {p["shape"]["from"] for p in picks}
    assert {p["levels"]["value"] for p in picks} == {3, 4}


def test_vary_scales_the_spreads_not_the_draws():
    full, half, none = (smp.sample_tree(smp.Sampling(vary=v), 0, 4) for v in (1.0, 0.5, 0.0))
    for k in ("a", "b", "weight"):
        assert full.record[k] == half.record[k] == none.record[k]
    for key in ("base_size", "ratio_power", "attraction_up", "leaf_bend"):
        f, h, z = (t.record["params"][key] for t in (full, half, none))
        assert z["value"] == pytest.approx(z["blend"], abs=1e-6)
        if smp.TREE_SPREADS[key].lo < f["value"] < smp.TREE_SPREADS[key].hi:
            assert h["value"] - h["blend"] == pytest.approx((f["value"] - f["blend"]) / 2, abs=2e-6)
    assert none.record["colors"]["bark"]["mix"] == 0.0
    assert none.look.lighting.sun_elevation_deg == 45.0 and none.look.lighting.ambient == 0.45


def test_around_a_preset_at_vary_0_is_the_preset():
    for i in range(40):
        t = smp.sample_tree(smp.Sampling(vary=0.0), 0, i)
        if t.record["mode"] == "around":
            break
    else:
        pytest.fail("no tree drawn around a preset")
    a = species_mod.load(t.record["a"])
    for key in ("shape", "levels", "leaf_shape", "ratio", "leaf_scale", "attraction_up", "branches", "down_angle",
                "rotate", "curve_res"):
        assert getattr(t.species, key) == getattr(a, key)
    assert t.species.sim.bark_color == pytest.approx(a.sim.bark_color)


def test_levels_are_blended_by_role():
    assert [smp.role_index(i, 4, 3) for i in range(5)] == [0, 1, None, 2, 3]
    assert [smp.role_index(i, 3, 4) for i in range(4)] == [0, 1, 3, 4]
    assert [smp.role_index(i, 4, 4) for i in range(5)] == [0, 1, 2, 3, 4]
    # between a 3-level and a 4-level preset: a 3-level tree takes its twig level from both presets' twig
    # levels (aspen's entry 2, sassafras' entry 3); a 4-level tree its second branch level from sassafras alone
    aspen, sassafras = species_mod.load("quaking_aspen"), species_mod.load("sassafras")
    drawn = [smp.sample_tree(smp.Sampling(pool=("quaking_aspen", "sassafras"), vary=0.0), 0, i) for i in range(30)]
    between = [t for t in drawn if t.record["mode"] == "between"]
    three = next(t for t in between if t.species.levels == 3)
    four = next(t for t in between if t.species.levels == 4)
    by_name = {three.record["a"]: "a", three.record["b"]: "b"}
    row = three.record["params"]["curve_res"]
    assert row[by_name["quaking_aspen"]][2] == aspen.curve_res[2] and row[by_name["sassafras"]][2] == sassafras.curve_res[3]
    by_name = {four.record["a"]: "a", four.record["b"]: "b"}
    row = four.record["params"]["curve_res"]
    assert row[by_name["quaking_aspen"]][2] is None and four.species.curve_res[2] == sassafras.curve_res[2]


def test_the_record_reproduces_and_audits_the_tree(trees):
    for t in trees[:10]:
        rec = json.loads(json.dumps(t.record))  # what meta.json holds
        assert species_from_dict(rec["species"], "meta.json") == t.species
        assert rec["look"]["sun_color"] == list(t.look.lighting.sun_color)
        assert rec["colors"]["bark"]["value"] == list(t.species.sim.bark_color)
        assert {"pool", "vary", "draw_seed", "a", "b", "weight", "mode", "picks", "params", "colors", "budget",
                "look"} <= set(rec)
        assert set(rec["params"]) >= set(smp.TREE_SPREADS) | set(PER_LEVEL)


def test_meta_json_and_the_manifest_record_the_draws(tmp_path):
    from sim_sources.camera import Spiral
    from sim_sources.dataset import plan_jobs, tree_meta, write_manifest

    jobs = plan_jobs(["sampled", "sassafras"], [0, 1], 2, (64, 53), "kinect_v2", str(tmp_path), 0, Spiral(frames=2),
                     smp.Sampling(vary=0.8))
    assert [j.name for j in jobs] == ["sampled_00", "sampled_01", "sassafras_00", "sassafras_01"]
    assert jobs[0].sampling == smp.Sampling(vary=0.8) and jobs[2].sampling is None
    drawn = smp.sample_tree(jobs[1].sampling, 0, 1)
    scene = types.SimpleNamespace(species=drawn.species, lighting=drawn.look.lighting, sky=drawn.look.sky,
                                  describe=lambda: {"tree_height_m": 7.0})
    meta = tree_meta(jobs[1], scene, drawn.record)
    assert meta["species"] == "sampled" and meta["instance"] == 1 and meta["created_wall_ns"] == 0
    assert meta["sampling"]["vary"] == 0.8 and meta["sampling"]["species"]["name"] == "sampled"
    assert meta["sun"]["sun_color"] == drawn.look.lighting.sun_color and meta["sky"]["zenith"] == drawn.look.sky.zenith
    assert json.dumps(meta) == json.dumps(tree_meta(jobs[1], scene, smp.sample_tree(jobs[1].sampling, 0, 1).record))
    write_manifest(tmp_path, jobs, {"species": ["sampled", "sassafras"], "sampling": jobs[0].sampling.describe()})
    doc = json.loads((tmp_path / "dataset.json").read_text())
    assert doc["trees"][1]["sampled"] == {"a": drawn.record["a"], "b": drawn.record["b"], "weight": drawn.record["weight"]}
    assert "sampled" not in doc["trees"][2] and doc["settings"]["sampling"]["pool"] == SIX


def test_preset_trees_keep_the_look_they_were_tuned_under():
    from sim_sources.scene import default_look

    look = default_look(12345)
    assert look.lighting.sun_color == (1.0, 1.0, 1.0) and look.sky == Sky()
    assert look.lighting.sun_light == (look.lighting.sun_intensity,) * 3


def test_the_held_out_species_lies_inside_the_sampled_distribution():
    sp = species_mod.load(HELD_OUT)
    assert sp.leaf_shape == "palmate" and sp.shape == 1  # neither is any pool preset's
    assert all(p.leaf_shape != "palmate" and p.shape != 1 for p in smp.Sampling().presets())
    box = smp.support(smp.Sampling())
    for key, (lo, hi) in box.items():
        assert lo <= getattr(sp, key) <= hi, (key, getattr(sp, key), lo, hi)
    for key, colour in (("bark", sp.sim.bark_color), ("leaf", sp.sim.leaf_color)):
        hsv = colorsys.rgb_to_hsv(*colour)
        assert all(lo <= x <= hi for x, (lo, hi) in zip(hsv, smp.PALETTES[key])), (key, hsv)


def test_palmate_leaf_outline():
    uu, vv = np.meshgrid(np.linspace(0, 1, 201), np.linspace(0, 1, 201))
    inside = leaf_mask(uu, vv, LEAF_SHAPES.index("palmate"))
    assert 0.3 < inside.mean() < 0.5
    assert (inside == inside[:, ::-1]).all()  # symmetric about the midrib
    assert inside[100, 100] and inside[196, 100]  # centre, near the tip of the middle lobe
    assert not inside[0, 0] and not inside[200, 200] and not inside[2, 100]  # corners, the petiole notch
    # five lobes: a circle round the centre, between the sinuses and the basal lobes' tips, enters the
    # blade five times
    phi = np.linspace(-math.pi, math.pi, 721)
    r = 0.45
    u = 0.5 + 0.5 * r * np.sin(phi)
    v = 0.32 + 0.68 * r * np.cos(phi)
    ring = leaf_mask(u, v, LEAF_SHAPES.index("palmate"))
    assert np.count_nonzero(np.diff(ring.astype(int)) == 1) == 5


def test_cli_refuses_a_held_out_pool_and_stray_options(tmp_path, capsys):
    from edge.cli.main import main

    assert main(["sim", "generate", "--species", "sampled", "--pool", f"sassafras,{HELD_OUT}", "--out", str(tmp_path)]) == 2
    assert "london_plane is a held-out species" in capsys.readouterr().err
    assert main(["sim", "generate", "--species", "sassafras", "--vary", "0.5", "--out", str(tmp_path)]) == 2
    assert "--pool, --vary and --weeping apply to --species sampled" in capsys.readouterr().err
    assert main(["sim", "generate", "--species", "sampled", "--weeping", "1.5", "--out", str(tmp_path)]) == 2
    assert "--weeping: expected a share 0..1, got 1.5" in capsys.readouterr().err
    assert main(["sim", "generate", "--species", "sampled", "--vary", "3", "--out", str(tmp_path)]) == 2
    assert "--vary: expected 0..2" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


WITHOUT_WILLOW = ("black_tupelo", "ca_black_oak", "eastern_cottonwood", "quaking_aspen", "sassafras")


def _twig_droop(tree) -> float:
    """The share of the twig level's segments that point below the horizon."""
    L = max(st.level for st in tree.stems)
    dz = np.concatenate([np.diff(st.points[:, 2]) for st in tree.stems if st.level == L])
    return float(np.mean(dz < 0))


def test_the_weeping_habit_hangs_twigs_in_a_pool_without_a_weeping_preset():
    from sim_sources.tree import generate

    plain = [smp.sample_tree(smp.Sampling(pool=WITHOUT_WILLOW), 0, i) for i in range(N_TREES)]
    weep = [smp.sample_tree(smp.Sampling(pool=WITHOUT_WILLOW, weeping=0.5), 0, i) for i in range(N_TREES)]
    on = [t.record["habit"]["weeping"] for t in weep]
    assert 10 <= sum(on) <= 30  # 40 draws at 0.5: outside this, 1 in 400
    assert all("habit" not in t.record for t in plain)  # share 0: the trees, and their records, as before
    lo, hi = smp.WEEPING_ATTRACTION
    for p, w, weeps in zip(plain, weep, on):
        a, b = smp.species_dict(p.species), smp.species_dict(w.species)
        assert lo <= b["attraction_up"] <= hi if weeps else b == a
        # the habit is a draw of its own: every other parameter and the look stay as they were
        assert {k: v for k, v in a.items() if k != "attraction_up"} == {k: v for k, v in b.items() if k != "attraction_up"}
        assert p.look == w.look
    assert max(smp.species_dict(t.species)["attraction_up"] for t in plain) > 0  # none of the five weeps
    assert min(smp.species_dict(t.species)["attraction_up"] for t in plain) > lo
    # grown: the weeping trees' twigs point down more often than the same trees' without the habit
    pairs = [(p, w) for p, w, weeps in zip(plain, weep, on) if weeps][:3]
    for p, w in pairs:
        assert _twig_droop(generate(w.species, 7)) > _twig_droop(generate(p.species, 7)) + 0.2
    # the support holds the willow's value with the habit, not without it
    willow = smp._load("weeping_willow").attraction_up
    assert smp.support(smp.Sampling(pool=WITHOUT_WILLOW))["attraction_up"][0] > willow
    assert smp.support(smp.Sampling(pool=WITHOUT_WILLOW, weeping=0.2))["attraction_up"][0] <= willow
    # no spread, no habit; and the share is recorded where the dataset describes its sampling
    assert not any(smp.sample_tree(smp.Sampling(pool=WITHOUT_WILLOW, vary=0.0, weeping=1.0), 0, i)
                   .record["habit"]["weeping"] for i in range(10))
    assert smp.Sampling(pool=WITHOUT_WILLOW, weeping=0.2).describe()["weeping"] == 0.2
