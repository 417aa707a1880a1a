"""Shared pieces of the sim tests: the EGL check, a small tree, an independent ray caster."""
import tomllib

import numpy as np
import pytest


def require_egl():
    from sim_sources.render import egl_available

    ok, why = egl_available()
    if not ok:
        pytest.skip(f"headless OpenGL (EGL) unavailable: {why} -- apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1")


def small_species(**over):
    """A sparse aspen: a few hundred stems and leaves, so the numpy ray cast stays quick."""
    from sim_sources import species as species_mod

    d = tomllib.loads((species_mod._bundled_dir() / "quaking_aspen.toml").read_text())
    d.update(name="test_aspen", branches=[1, 8, 5, 0], leaves=6, curve_res=[3, 3, 2, 1])
    d["sim"]["height"] = [3.0, 3.0]
    d["sim"]["leaf_factor"] = 1.5
    d.update(over)
    return species_mod.species_from_dict(d, "test")


def ray_cast(positions, indices, labels, uv, material, intr, pose, leaf_mask):
    """Camera z and class per pixel centre, by Moller-Trumbore over every triangle (no GL)."""
    H, W = intr.shape
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d_cam = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], -1).reshape(-1, 3)
    d = d_cam @ pose[:3, :3].T  # camera z = 1 along each ray, so the hit parameter t is camera z
    o = pose[:3, 3]
    best = np.full(d.shape[0], np.inf)
    lab = np.full(d.shape[0], 1, np.uint8)  # sky
    P = positions.astype(np.float64)
    for c in range(0, indices.shape[0], 256):
        tri = indices[c:c + 256]
        a, b, cc = P[tri[:, 0]], P[tri[:, 1]], P[tri[:, 2]]
        e1, e2 = b - a, cc - a
        pv = np.cross(d[:, None, :], e2[None])
        det = np.einsum("rtk,tk->rt", pv, e1)
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1.0 / np.where(ok, det, 1), 0)
        s = o - a
        bu = np.einsum("rtk,tk->rt", pv, s) * inv
        q = np.cross(s, e1)
        bv = np.einsum("rk,tk->rt", d, q) * inv
        t = np.einsum("tk,tk->t", e2, q)[None] * inv
        hit = ok & (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (t > 1e-6)
        leafy = material[tri[:, 0]] >= 1
        if leafy.any():
            w0 = 1 - bu - bv
            tuv = uv[tri]  # (T, 3, 2)
            u_ = w0 * tuv[None, :, 0, 0] + bu * tuv[None, :, 1, 0] + bv * tuv[None, :, 2, 0]
            v_ = w0 * tuv[None, :, 0, 1] + bu * tuv[None, :, 1, 1] + bv * tuv[None, :, 2, 1]
            for shape in np.unique(material[tri[leafy, 0]]):
                cols = material[tri[:, 0]] == shape
                inside = leaf_mask(u_[:, cols], v_[:, cols], int(shape) - 1)
                hit[:, cols] &= inside
        t = np.where(hit, t, np.inf)
        j = np.argmin(t, axis=1)
        tj = t[np.arange(t.shape[0]), j]
        closer = tj < best
        best[closer] = tj[closer]
        lab[closer] = labels[tri[j[closer], 0]]
    depth = np.where(np.isfinite(best), best, np.nan).reshape(H, W)
    return depth, lab.reshape(H, W)
