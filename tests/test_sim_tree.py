"""Species files, the Weber & Penn generator, meshes and the spiral trajectory: pure numpy, no GL."""
import functools
import json
import math

import numpy as np
import pytest

from sim_sources import species as species_mod
from sim_sources.camera import CAMERAS, Spiral, camera_intrinsics, gravity_in_camera
from sim_sources.mesh import leaf_mask, tree_mesh
from sim_sources.species import SpeciesError, load, load_file
from sim_sources.tree import BRANCH, LEAF, TRUNK, TWIG, generate, shape_ratio

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

SIX = ["black_tupelo", "ca_black_oak", "eastern_cottonwood", "quaking_aspen", "sassafras", "weeping_willow"]


@functools.lru_cache(maxsize=None)
def tree_of(name: str, seed: int = 0):
    """The tree of a bundled preset, generated once for the tests that only read it (seconds each)."""
    return generate(load(name), seed)


def test_six_bundled_species_load():
    assert species_mod.available() == sorted(SIX + ["london_plane"])  # the seventh is the held-out test species
    assert species_mod.training_presets() == SIX
    for n in species_mod.available():
        sp = load(n)
        assert sp.name == n and sp.levels in (3, 4) and sp.held_out == (n == "london_plane")


def test_unknown_species_lists_the_available_ones():
    with pytest.raises(SpeciesError) as e:
        load("oak")
    for n in SIX:
        assert n in str(e.value)


def _preset_text(name="quaking_aspen"):
    return (species_mod._bundled_dir() / f"{name}.toml").read_text()


def test_bad_parameter_file_names_the_key(tmp_path):
    p = tmp_path / "mytree.toml"
    p.write_text(_preset_text().replace("ratio = 0.015", 'ratio = "thin"'))
    with pytest.raises(SpeciesError, match=r"mytree.toml: key 'ratio': expected a number"):
        load_file(p)
    p.write_text(_preset_text().replace("shape = 7", "shape = 7\nleaf_colour = 3"))
    with pytest.raises(SpeciesError, match=r"key 'leaf_colour': unknown parameter"):
        load_file(p)
    p.write_text(_preset_text().replace("levels = 3", "levels = 9"))
    with pytest.raises(SpeciesError, match=r"key 'levels': expected 1..4"):
        load_file(p)
    p.write_text("\n".join(l for l in _preset_text().splitlines() if not l.startswith("branches")))
    with pytest.raises(SpeciesError, match=r"missing key\(s\) branches"):
        load_file(p)
    p.write_text("shape = [")
    with pytest.raises(SpeciesError, match="mytree.toml: not valid TOML"):
        load_file(p)


@pytest.mark.slow
def test_user_species_in_json(tmp_path):
    import tomllib

    d = tomllib.loads(_preset_text())
    d["leaves"] = 5
    p = tmp_path / "sparse_aspen.json"
    p.write_text(json.dumps(d))
    sp = load(str(p))
    assert sp.name == "sparse_aspen" and sp.leaves == 5
    few = generate(sp, 3).leaves.count
    many = generate(load("quaking_aspen"), 3).leaves.count
    assert 0 < few < many / 3


def test_shape_ratio_published_forms():
    assert shape_ratio(0, 0.5) == pytest.approx(0.6)
    assert shape_ratio(1, 0.5) == pytest.approx(1.0)
    assert shape_ratio(3, 0.1) == 1.0
    assert shape_ratio(5, 0.7) == pytest.approx(1.0)
    assert shape_ratio(7, 1.0) == pytest.approx(0.5)


@pytest.mark.slow
def test_generator_is_deterministic_per_seed():
    # the willow has four levels and forks at its base: every path of the generator draws
    sp = load("weeping_willow")
    a, b, c = tree_of("weeping_willow", 0), generate(sp, 0), generate(sp, 1)
    assert len(a.stems) == len(b.stems)
    for s, t in zip(a.stems, b.stems):
        np.testing.assert_array_equal(s.points, t.points)
    np.testing.assert_array_equal(a.leaves.base, b.leaves.base)
    assert a.height != c.height or len(a.stems) != len(c.stems)


@pytest.mark.slow
def test_levels_map_to_classes_and_tree_is_grounded():
    for n in ("quaking_aspen", "black_tupelo"):
        sp = load(n)
        t = tree_of(n)
        by_level = {}
        for s in t.stems:
            by_level.setdefault(s.level, set()).add(s.label)
        assert by_level[0] == {TRUNK}
        assert by_level[sp.levels - 1] == {TWIG}
        for L in range(1, sp.levels - 1):
            assert by_level[L] == {BRANCH}
        lo, hi = t.bounds()
        assert lo[2] >= -1e-9 and hi[2] == pytest.approx(t.height, rel=0.02)
        trunk = t.stems[0]
        np.testing.assert_allclose(trunk.points[0], 0, atol=1e-12)
        assert trunk.radii[0] > trunk.radii[-1]  # taper


@pytest.mark.slow
def test_species_differ_in_structure():
    stats = {n: tree_of(n) for n in SIX}
    leaves = {n: t.leaves.count for n, t in stats.items()}
    per_level = {n: tuple(t.stats["stems_per_level"]) for n, t in stats.items()}
    assert len(set(per_level.values())) == 6
    assert len(set(leaves.values())) == 6
    # the oak forks (base splits): more than one level-0 stem; the aspen has a single trunk
    assert per_level["ca_black_oak"][0] > 1 and per_level["quaking_aspen"][0] == 1
    # the willow weeps: its level-2 stems end lower than they start, on average
    wil = [s for s in stats["weeping_willow"].stems if s.level == 2]
    assert np.mean([s.points[-1, 2] - s.points[0, 2] for s in wil]) < 0
    aspen = [s for s in stats["quaking_aspen"].stems if s.level == 2]
    assert np.mean([s.points[-1, 2] - s.points[0, 2] for s in aspen]) > 0


@pytest.mark.slow
def test_mesh_labels_and_leaf_mask():
    sp = load("quaking_aspen")
    t = tree_of("quaking_aspen")
    m = tree_mesh(t, sp)
    assert m.indices.max() < m.positions.shape[0]
    assert set(np.unique(m.labels)) == {TRUNK, BRANCH, TWIG, LEAF}
    assert (m.labels == LEAF).sum() == 4 * t.leaves.count
    # every triangle has one class (labels are flat per triangle)
    tri_lab = m.labels[m.indices]
    assert (tri_lab == tri_lab[:, :1]).all()
    # leaf outlines: inside along the midrib, outside at the quad corners, area < the quad's
    uu, vv = np.meshgrid(np.linspace(0, 1, 101), np.linspace(0, 1, 101))
    for shape in range(len(species_mod.LEAF_SHAPES)):
        inside = leaf_mask(uu, vv, shape)
        assert inside[50, 50] and not inside[0, 0] and not inside[100, 100]
        assert 0.2 < inside.mean() < 0.9


def test_camera_presets_and_scaling():
    k = camera_intrinsics()
    assert (k.width, k.height) == (512, 424) and k.fx == pytest.approx(365.5)
    half = camera_intrinsics("kinect_v2", (256, 212))
    assert half.fx == pytest.approx(365.5 / 2)
    assert math.degrees(2 * math.atan(256 / 365.5)) == pytest.approx(70.0, abs=0.2)
    assert "oakd" in CAMERAS
    with pytest.raises(ValueError, match="kinect_v2"):
        camera_intrinsics("webcam")
    custom = camera_intrinsics("400,401,159.5,119.5", (320, 240))
    assert (custom.fx, custom.fy, custom.cx, custom.width, custom.height) == (400, 401, 159.5, 320, 240)
    with pytest.raises(ValueError, match="--size"):
        camera_intrinsics("400,401,159.5,119.5")


def test_spiral_geometry():
    sp = Spiral(frames=720)
    poses = sp.poses(tree_height=7.0)
    assert poses.shape == (720, 4, 4)
    pos = poses[:, :3, 3]
    dist = np.hypot(pos[:, 0], pos[:, 1])
    assert dist.min() == pytest.approx(1.0, abs=0.02) and dist.max() == pytest.approx(8.0, abs=0.02)
    # the distances cover the range evenly (triangle sweep): every metre bin has frames
    hist = np.histogram(dist, bins=7, range=(1, 8))[0]
    assert hist.min() > 0.5 * hist.mean()
    # height varies along the spiral
    assert pos[:, 2].min() == pytest.approx(0.15 * 7) and pos[:, 2].max() == pytest.approx(0.6 * 7)
    # azimuth goes round: 6 turns
    az = np.unwrap(np.arctan2(pos[:, 1], pos[:, 0]))
    assert abs(az[-1] - az[0]) == pytest.approx(2 * math.pi * 6, rel=1e-6)
    for p in poses[::37]:
        R = p[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        fwd = R[:, 2]
        assert abs(fwd[2]) < 1e-12  # optical axis level
        # it looks at the trunk: the optical axis passes through the z axis
        to_axis = -p[:2, 3] / np.linalg.norm(p[:2, 3])
        np.testing.assert_allclose(fwd[:2], to_axis, atol=1e-12)
        g = gravity_in_camera(p)
        np.testing.assert_allclose(np.linalg.norm(g), 1.0)
        np.testing.assert_allclose(R @ g, [0, 0, -1], atol=1e-12)  # consistent with the pose
        np.testing.assert_allclose(g, [0, 1, 0], atol=1e-12)  # level camera: down is image-down
