"""The moderngl renderer against an independent numpy ray cast (needs EGL: skips with the apt packages)."""
import numpy as np
import pytest

from edge.frame import Intrinsics
from sim_sources.camera import look_at_level
from tests.sim_helpers import ray_cast, require_egl, small_species

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel


@pytest.fixture(scope="module")
def renderer():
    require_egl()
    from sim_sources.render import Renderer

    r = Renderer(Intrinsics(fx=70.0, fy=70.0, cx=47.5, cy=39.5, width=96, height=80))
    yield r
    r.release()


@pytest.mark.parametrize("where, leaf_shape", [((4.0, 0.3, 1.4), "deltoid"), ((2.0, 2.0, 2.2), "deltoid"),
                                               ((1.2, -1.0, 0.8), "palmate")])
@pytest.mark.slow
def test_depth_and_labels_match_an_independent_ray_cast(renderer, where, leaf_shape):
    from sim_sources.mesh import leaf_mask, tree_mesh
    from sim_sources.render import Lighting, ground_mesh, merge
    from sim_sources.tree import generate

    sp = small_species(leaf_shape=leaf_shape)
    tree = generate(sp, 3)
    m = tree_mesh(tree, sp)
    ground = ground_mesh(half_size=12.0)
    renderer.set_scene(m, Lighting(40, 60), ground=ground)
    dist, az, h = where
    pose = look_at_level(np.array([dist * np.cos(az), dist * np.sin(az), h]), (0.0, 0.0))
    rgb, depth, labels = renderer.render(pose)
    full = merge([ground, m])
    z_ref, lab_ref = ray_cast(full.positions, full.indices, full.labels, full.uv, full.material,
                              renderer.intr, pose, leaf_mask)
    assert rgb.shape == (80, 96, 3) and depth.dtype == np.float32 and labels.dtype == np.uint8
    agree = labels == lab_ref
    assert agree.mean() >= 0.999, f"{(~agree).sum()} of {agree.size} labels differ"
    # the scene has every class in view (otherwise the test would prove little)
    assert {0, 1, 2, 5} <= set(np.unique(labels))
    both = agree & (labels != 1)
    err = np.abs(depth[both] - z_ref[both])
    assert (err <= 1e-4 + 1e-5 * z_ref[both]).mean() >= 0.999
    assert np.median(err) < 1e-5
    # sky: no depth (NaN), exactly where the ray cast hits nothing
    np.testing.assert_array_equal(np.isnan(depth), labels == 1)


def test_depth_is_camera_z_not_ray_length(renderer):
    """A wall facing the camera at 3 m: every pixel reads 3.0 m, the corners too."""
    from sim_sources.mesh import Mesh
    from sim_sources.render import Lighting, ground_mesh

    wall = Mesh(
        positions=np.array([[0, -20, -1], [0, 20, -1], [0, 20, 20], [0, -20, 20]], np.float32),
        normals=np.tile(np.array([[1, 0, 0]], np.float32), (4, 1)), uv=np.zeros((4, 2), np.float32),
        labels=np.full(4, 2, np.uint8), material=np.zeros(4, np.uint8), colors=np.full((4, 3), 0.4, np.float32),
        indices=np.array([[0, 1, 2], [0, 2, 3]], np.uint32))
    g = ground_mesh(half_size=0.1)
    g.positions[:, 2] -= 100.0  # out of view: only the wall is seen
    renderer.set_scene(wall, Lighting(), ground=g)
    rgb, depth, labels = renderer.render(look_at_level(np.array([3.0, 0.0, 1.5]), (0.0, 0.0)))
    assert (labels == 2).all()
    np.testing.assert_allclose(depth, 3.0, atol=2e-6)


def test_shadow_darkens_the_ground_behind_the_tree(renderer):
    """Colour is lit: with the tree in place, part of the ground gets darker (its shadow), none brighter."""
    import dataclasses

    from sim_sources.mesh import tree_mesh
    from sim_sources.render import Lighting, ground_mesh
    from sim_sources.tree import generate

    sp = small_species(leaves=25)
    m = tree_mesh(generate(sp, 3), sp)
    far = dataclasses.replace(m, positions=m.positions + np.array([0, 0, 500], np.float32))  # casts no shadow here
    pose = np.eye(4)
    pose[:3, :3] = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]]).T  # columns: x, y (down), z (forward = -z world)
    pose[:3, 3] = (-2.0, 0.0, 9.0)
    light = Lighting(sun_elevation_deg=40, sun_azimuth_deg=0, ambient=0.3)
    out = {}
    for name, mesh in (("tree", m), ("none", far)):
        renderer.set_scene(mesh, light, ground=ground_mesh(12.0))
        out[name] = renderer.render(pose)
    ground = (out["tree"][2] == 0) & (out["none"][2] == 0)
    lum_t = out["tree"][0].astype(float).mean(axis=2)[ground]
    lum_n = out["none"][0].astype(float).mean(axis=2)[ground]
    assert ground.mean() > 0.5
    shadowed = lum_t < 0.8 * lum_n
    assert 0.01 < shadowed.mean() < 0.5
    assert (lum_t <= lum_n + 1).all()


def test_no_egl_names_the_apt_packages():
    from tests.conftest import arborseg

    p = arborseg("sim", "generate", "--species", "quaking_aspen", "--instances", "1", "--frames", "1",
                 "--out", "/tmp/arborseg-no-egl-test", env={"ARBORSEG_LIBEGL": "/nonexistent/libEGL.so.1"})
    assert p.returncode == 2
    for pkg in ("libegl1", "libegl-mesa0", "libgl1-mesa-dri", "libgbm1"):
        assert pkg in p.stderr
