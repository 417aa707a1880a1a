"""Headless moderngl renderer: RGB, metric camera-z depth and class labels in one pass.

EGL gives a context without a display: Mesa llvmpipe on a CPU, or the GPU's EGL driver where
there is one. Per frame the main pass writes three targets: colour (Lambert sun with a shadow
map + ambient), camera z in metres as float32 (written by the shader from the interpolated
camera-space z, so it is exact at each pixel centre, not a linearised depth buffer), and the
class id as an integer target. Leaves are quads whose outline is cut by ``discard``, which
removes the fragment from every target, so depth and labels stay exact for the cut-outs.

The projection maps pixel (u, v) centres of the intrinsics (0-based) onto GL fragment centres,
row v of the image onto framebuffer row v, so a read-back needs no flip.
"""
from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass

import numpy as np

from edge.classes import SIX
from edge.frame import Intrinsics

from .mesh import Mesh

APT_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1"
GROUND, SKY = SIX.index("ground"), SIX.index("sky")


class RendererUnavailable(RuntimeError):
    """No headless OpenGL (EGL) context could be made; the message says what to install."""


def create_context(require: str | None = None):
    """A standalone moderngl context on EGL (one per process)."""
    try:
        import moderngl
    except ImportError as exc:
        raise RendererUnavailable(f"moderngl is not installed ({exc}); pip install -e '.[sim]'") from None
    # ARBORSEG_LIBEGL picks a libEGL (a vendor's, or a wrong one to see the error path)
    kwargs = {"libegl": os.environ["ARBORSEG_LIBEGL"]} if os.environ.get("ARBORSEG_LIBEGL") else {}
    try:
        ctx = moderngl.create_standalone_context(backend="egl", require=330, **kwargs)
    except Exception as exc:  # noqa: BLE001 - glcontext raises plain Exceptions for a missing libEGL
        raise RendererUnavailable(
            f"no headless OpenGL context via EGL ({exc}). Install the EGL/Mesa packages: "
            f"apt-get install {APT_PACKAGES}"
        ) from None
    return ctx


def egl_available() -> tuple[bool, str]:
    """(True, renderer name) or (False, the reason with the packages to install)."""
    try:
        ctx = create_context()
    except RendererUnavailable as exc:
        return False, str(exc)
    name = ctx.info.get("GL_RENDERER", "?")
    ctx.release()
    return True, name


@dataclass(frozen=True)
class Lighting:
    """Sun direction (elevation/azimuth in degrees, world z up), light levels and the sun's colour."""

    sun_elevation_deg: float = 45.0
    sun_azimuth_deg: float = 30.0
    sun_intensity: float = 1.0
    ambient: float = 0.45
    #: linear RGB multiplier of the direct light (white: the light the presets were tuned under)
    sun_color: tuple[float, float, float] = (1.0, 1.0, 1.0)

    @property
    def sun_light(self) -> tuple[float, float, float]:
        """Direct light per channel: intensity x colour."""
        return tuple(float(self.sun_intensity * c) for c in self.sun_color)

    @property
    def sun_dir(self) -> np.ndarray:
        """Unit vector from the scene towards the sun."""
        el, az = math.radians(self.sun_elevation_deg), math.radians(self.sun_azimuth_deg)
        return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


@dataclass(frozen=True)
class Sky:
    """Sky gradient (linear RGB at the zenith and at the horizon) and clouds."""

    zenith: tuple[float, float, float] = (0.33, 0.52, 0.85)
    horizon: tuple[float, float, float] = (0.75, 0.84, 0.93)
    #: cloud noise above this value starts to show (lower: more cloud), fully shown 0.3 above it
    cloud_threshold: float = 0.55
    #: how far a full cloud covers the sky colour (0: no clouds)
    cloud_opacity: float = 0.5


def projection(intr: Intrinsics, near: float, far: float) -> np.ndarray:
    """Camera (x right, y down, z forward) -> GL clip, pixel centres on fragment centres, no flip."""
    W, H = intr.width, intr.height
    a = (far + near) / (far - near)
    b = -2.0 * far * near / (far - near)
    return np.array([
        [2 * intr.fx / W, 0, (2 * intr.cx + 1) / W - 1, 0],
        [0, 2 * intr.fy / H, (2 * intr.cy + 1) / H - 1, 0],
        [0, 0, a, b],
        [0, 0, 1, 0],
    ])


def _gl(m: np.ndarray) -> bytes:
    """Row-major numpy matrix -> column-major float32 bytes for a GLSL mat4/mat3."""
    return np.ascontiguousarray(m.T, dtype=np.float32).tobytes()


_COMMON = """
float hash(vec2 p) { return fract(sin(dot(p, vec2(127.1, 311.7))) * 43758.5453); }
float vnoise(vec2 p) {
    vec2 i = floor(p); vec2 f = fract(p); f = f * f * (3.0 - 2.0 * f);
    return mix(mix(hash(i), hash(i + vec2(1, 0)), f.x), mix(hash(i + vec2(0, 1)), hash(i + vec2(1, 1)), f.x), f.y);
}
"""

_LEAF_GLSL = """
bool leaf_inside(vec2 uv, uint shape) {   // mirrors sim_sources.mesh.leaf_mask
    float x = abs(2.0 * uv.x - 1.0); float v = uv.y;
    if (shape == 6u) {
        float dy = (v - 0.32) / 0.68;
        float t = atan(x, dy) / 3.14159265358979;
        float c = cos(2.5 * 3.14159265358979 * t);
        return length(vec2(x, dy)) <= (1.0 - 0.95 * pow(t, 3.2)) * (0.4 + 0.6 * c * c);
    }
    float s = sqrt(max(v * (1.0 - v), 0.0)) * 2.0;
    float w;
    if (shape == 0u) w = s;
    else if (shape == 1u) w = s * (1.25 - 0.5 * v);
    else if (shape == 2u) w = sqrt(max(v * pow(1.0 - v, 3.0), 0.0)) * 3.08;
    else if (shape == 3u) w = s * (0.72 + 0.28 * cos(v * 6.0 * 3.14159265358979));
    else if (shape == 4u) w = s * (0.8 + 0.25 * cos(v * 3.0 * 3.14159265358979 + 0.6));
    else w = clamp((1.0 - v) * 1.25, 0.0, 1.0) * clamp(v * 5.0, 0.0, 1.0);
    return x <= w;
}
"""

_VS = """
#version 330
uniform mat4 view;      // world -> camera
uniform mat4 proj;      // camera -> clip
uniform mat4 light_vp;  // world -> light clip (shadow map, orthographic: w = 1)
uniform vec3 sun_dir; uniform vec3 sun_light; uniform vec3 cam_pos;
in vec3 in_pos; in vec3 in_normal; in vec2 in_uv; in vec3 in_color; in uint in_label; in uint in_material;
out vec2 v_uv; out vec3 v_color; out vec3 v_sun; out float v_z; out vec3 v_light;
flat out uint v_label; flat out uint v_material;
void main() {
    vec4 pc = view * vec4(in_pos, 1.0);
    v_z = pc.z;
    vec3 n = in_normal;
    if (in_material >= 1u && dot(n, cam_pos - in_pos) < 0.0) n = -n;   // two-sided leaf blade
    // lighting per vertex (Gouraud): the rasteriser is CPU-bound on fragments
    v_sun = sun_light * max(dot(n, sun_dir), 0.0);
    v_uv = in_uv; v_color = in_color;
    v_label = in_label; v_material = in_material;
    v_light = (light_vp * vec4(in_pos, 1.0)).xyz * 0.5 + 0.5;
    gl_Position = proj * pc;
}
"""

_FS = """
#version 330
uniform float ambient;
uniform sampler2DShadow shadow_map; uniform float shadow_bias; uniform vec3 ground_color; uniform float bark_scale;
uniform sampler2D ground_tex; uniform sampler2D bark_tex;
in vec2 v_uv; in vec3 v_color; in vec3 v_sun; in float v_z; in vec3 v_light;
flat in uint v_label; flat in uint v_material;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_z;
layout(location = 2) out uint f_label;
""" + _LEAF_GLSL + """
void main() {
    vec3 albedo = v_color;
    if (v_material >= 1u) {
        if (!leaf_inside(v_uv, v_material - 1u)) discard;
        albedo *= 1.0 - 0.25 * step(abs(v_uv.x - 0.5), 0.03);  // midrib
    } else if (v_label == 0u) {
        albedo = texture(ground_tex, v_uv * 0.125).rgb * ground_color * 3.0;  // ground uv = world xy
    } else {
        albedo *= texture(bark_tex, vec2(v_uv.x, v_uv.y * bark_scale)).r * 1.4;
    }
    float shade = 1.0;
    if (max(v_sun.r, max(v_sun.g, v_sun.b)) > 0.0 && all(greaterThan(v_light.xy, vec2(0.0))) && all(lessThan(v_light.xy, vec2(1.0))))
        shade = texture(shadow_map, vec3(v_light.xy, v_light.z - shadow_bias));  // hardware 2x2 compare
    vec3 c = albedo * (ambient + v_sun * shade);
    f_color = vec4(pow(clamp(c, 0.0, 1.0), vec3(1.0 / 2.2)), 1.0);
    f_z = v_z;
    f_label = v_label;
}
"""

_SKY_VS = """
#version 330
in vec2 in_xy;
void main() { gl_Position = vec4(in_xy, 0.999999, 1.0); }  // just before the cleared depth: only empty pixels
"""

_SKY_FS = """
#version 330
uniform mat3 cam_rot; uniform vec4 intr; uniform vec3 sun_dir; uniform vec3 zenith; uniform vec3 horizon;
uniform float cloud_threshold; uniform float cloud_opacity;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_z;
layout(location = 2) out uint f_label;
""" + _COMMON + """
void main() {
    vec2 uv = gl_FragCoord.xy - 0.5;
    vec3 ray = normalize(cam_rot * vec3((uv.x - intr.z) / intr.x, (uv.y - intr.w) / intr.y, 1.0));
    float el = max(ray.z, 0.0);
    vec3 c = mix(horizon, zenith, pow(el, 0.6));
    c += vec3(1.0, 0.95, 0.8) * 0.35 * pow(max(dot(ray, sun_dir), 0.0), 24.0);
    float cloud = smoothstep(cloud_threshold, cloud_threshold + 0.3, vnoise(ray.xy / max(ray.z, 0.05) * 1.5));
    c = mix(c, vec3(0.93), cloud * cloud_opacity * smoothstep(0.0, 0.15, ray.z));
    f_color = vec4(clamp(c, 0.0, 1.0), 1.0);
    f_z = 0.0;
    f_label = 1u;
}
"""

_SHADOW_VS = """
#version 330
uniform mat4 light_vp;
in vec3 in_pos; in vec2 in_uv; in uint in_material;
out vec2 v_uv; flat out uint v_material;
void main() { v_uv = in_uv; v_material = in_material; gl_Position = light_vp * vec4(in_pos, 1.0); }
"""

_SHADOW_FS = """
#version 330
in vec2 v_uv; flat in uint v_material;
""" + _LEAF_GLSL + """
void main() { if (v_material >= 1u && !leaf_inside(v_uv, v_material - 1u)) discard; }
"""


def _fbm(size: int, octaves: int, seed: int, aspect: tuple[int, int] = (1, 1)) -> np.ndarray:
    """Tileable value noise in [0, 1] (sum of octaves of bilinear-upsampled random grids)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((size, size))
    amp, total = 1.0, 0.0
    for o in range(octaves):
        gy, gx = (4 * aspect[0]) << o, (4 * aspect[1]) << o
        grid = rng.random((gy, gx))
        ys = np.arange(size) * gy / size
        xs = np.arange(size) * gx / size
        y0, x0 = ys.astype(int), xs.astype(int)
        fy, fx = (ys - y0)[:, None], (xs - x0)[None, :]
        y1, x1 = (y0 + 1) % gy, (x0 + 1) % gx
        a = grid[y0][:, x0] * (1 - fx) + grid[y0][:, x1] * fx
        b = grid[y1][:, x0] * (1 - fx) + grid[y1][:, x1] * fx
        out += amp * (a * (1 - fy) + b * fy)
        total += amp
        amp *= 0.5
    return out / total


def ground_texture(size: int = 512) -> np.ndarray:
    """Grass with patches of soil, RGB uint8 (tinted per scene by ground_color in the shader)."""
    g = _fbm(size, 6, 11)
    dirt = np.clip((_fbm(size, 3, 12) - 0.55) / 0.2, 0, 1)[..., None]
    grass = np.array([0.33, 0.33, 0.33]) * (0.7 + 0.6 * g)[..., None]
    soil = np.array([0.42, 0.30, 0.22]) * (0.8 + 0.4 * g)[..., None]
    rgb = grass * (1 - dirt) + soil * dirt
    return np.clip(rgb * 255, 0, 255).astype(np.uint8)


def bark_texture(size: int = 256) -> np.ndarray:
    """Bark furrows: noise stretched along the stem, single channel uint8."""
    g = 0.6 * _fbm(size, 5, 21, aspect=(1, 4)) + 0.4 * _fbm(size, 4, 22)
    return np.clip((0.45 + 0.7 * (g - 0.5)) * 255, 0, 255).astype(np.uint8)


def _texture(ctx, img: np.ndarray):
    comps = 1 if img.ndim == 2 else img.shape[2]
    tex = ctx.texture((img.shape[1], img.shape[0]), comps, np.ascontiguousarray(img).tobytes(), alignment=1)
    tex.build_mipmaps()
    tex.filter = (ctx.LINEAR_MIPMAP_NEAREST, ctx.LINEAR)
    tex.repeat_x = tex.repeat_y = True
    return tex


def ground_mesh(half_size: float = 60.0, color=(0.25, 0.33, 0.12)) -> Mesh:
    """A square ground plane at z = 0, centred on the tree."""
    h = half_size
    pos = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32)
    return Mesh(
        positions=pos,
        normals=np.tile(np.array([[0, 0, 1]], np.float32), (4, 1)),
        uv=pos[:, :2].copy(),
        labels=np.full(4, GROUND, np.uint8),
        material=np.zeros(4, np.uint8),
        colors=np.tile(np.asarray([color], np.float32), (4, 1)),
        indices=np.array([[0, 1, 2], [0, 2, 3]], np.uint32),
    )


@dataclass
class Chunks:
    """Triangles grouped into spatial cells, for per-frame frustum culling.

    ``order`` reorders the triangles so each cell is one contiguous index range; a cell's
    bounding sphere contains all its vertices, so culling by it never drops a visible triangle.
    """

    order: np.ndarray  # (T,) triangle permutation
    start: np.ndarray  # (C,) first triangle of each cell (in the new order)
    count: np.ndarray  # (C,) triangles per cell
    center: np.ndarray  # (C, 3)
    radius: np.ndarray  # (C,)


def chunk_triangles(positions: np.ndarray, indices: np.ndarray, cell: float = 0.75) -> Chunks:
    tri = positions[indices]  # (T, 3, 3)
    cen = tri.mean(axis=1)
    key = np.floor(cen / cell).astype(np.int64)
    key -= key.min(axis=0)
    dims = key.max(axis=0) + 1
    flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    order = np.argsort(flat, kind="stable")
    flat_sorted = flat[order]
    starts = np.concatenate([[0], np.nonzero(np.diff(flat_sorted))[0] + 1])
    counts = np.diff(np.concatenate([starts, [flat_sorted.size]]))
    v = tri[order].reshape(-1, 9)
    lo = np.minimum.reduceat(np.minimum(np.minimum(v[:, 0:3], v[:, 3:6]), v[:, 6:9]), starts, axis=0)
    hi = np.maximum.reduceat(np.maximum(np.maximum(v[:, 0:3], v[:, 3:6]), v[:, 6:9]), starts, axis=0)
    center = (lo + hi) / 2
    radius = np.linalg.norm(hi - lo, axis=1) / 2 + 1e-4
    return Chunks(order, starts, counts, center.astype(np.float64), radius.astype(np.float64))


def visible_chunks(ch: Chunks, pose: np.ndarray, intr: Intrinsics, near: float) -> np.ndarray:
    """Mask of cells whose bounding sphere touches the view frustum of a camera-to-world pose."""
    R, t = pose[:3, :3], pose[:3, 3]
    pc = (ch.center - t) @ R  # world -> camera (R orthonormal)
    W, H = intr.width, intr.height
    planes = np.array([
        [intr.fx, 0.0, intr.cx + 0.5],
        [-intr.fx, 0.0, W - 0.5 - intr.cx],
        [0.0, intr.fy, intr.cy + 0.5],
        [0.0, -intr.fy, H - 0.5 - intr.cy],
    ])
    planes /= np.linalg.norm(planes, axis=1, keepdims=True)
    ok = pc[:, 2] + ch.radius > near
    ok &= np.all(pc @ planes.T >= -ch.radius[:, None], axis=1)
    return ok


def draw_ranges(ch: Chunks, mask: np.ndarray) -> list[tuple[int, int]]:
    """Runs of consecutive visible cells as (first triangle, triangle count)."""
    if not mask.any():
        return []
    idx = np.nonzero(mask)[0]
    breaks = np.nonzero(np.diff(idx) > 1)[0]
    firsts = np.concatenate([[idx[0]], idx[breaks + 1]])
    lasts = np.concatenate([idx[breaks], [idx[-1]]])
    return [(int(ch.start[a]), int(ch.start[b] + ch.count[b] - ch.start[a])) for a, b in zip(firsts, lasts)]


def merge(meshes: list[Mesh]) -> Mesh:
    off = np.cumsum([0] + [m.positions.shape[0] for m in meshes])[:-1]
    return Mesh(*(np.concatenate([getattr(m, k) for m in meshes]) for k in
                  ("positions", "normals", "uv", "labels", "material", "colors")),
                indices=np.concatenate([m.indices + o for m, o in zip(meshes, off)]).astype(np.uint32))


class Renderer:
    """One camera size, one scene at a time: ``set_scene(mesh, lighting)`` then ``render(pose)``."""

    def __init__(self, intrinsics: Intrinsics, *, ctx=None, near: float = 0.1, far: float = 150.0,
                 shadow_size: int = 2048, cull: bool = True) -> None:
        self.ctx = ctx or create_context()
        self.cull = cull
        self.intr = intrinsics
        self.near, self.far = near, far
        ctx = self.ctx
        W, H = intrinsics.width, intrinsics.height
        self.color_rb = ctx.renderbuffer((W, H), components=4)
        self.z_rb = ctx.renderbuffer((W, H), components=1, dtype="f4")
        self.label_rb = ctx.renderbuffer((W, H), components=1, dtype="u1")
        self.depth_rb = ctx.depth_renderbuffer((W, H))
        self.fbo = ctx.framebuffer([self.color_rb, self.z_rb, self.label_rb], self.depth_rb)
        self.prog = ctx.program(vertex_shader=_VS, fragment_shader=_FS)
        self.sky_prog = ctx.program(vertex_shader=_SKY_VS, fragment_shader=_SKY_FS)
        self.shadow_prog = ctx.program(vertex_shader=_SHADOW_VS, fragment_shader=_SHADOW_FS)
        self.sky_vbo = ctx.buffer(np.array([-1, -1, 3, -1, -1, 3], np.float32).tobytes())
        self.sky_vao = ctx.vertex_array(self.sky_prog, [(self.sky_vbo, "2f", "in_xy")])
        self.shadow_tex = ctx.depth_texture((shadow_size, shadow_size))
        self.shadow_tex.compare_func = "<="
        self.shadow_tex.filter = (ctx.LINEAR, ctx.LINEAR)
        self.ground_tex = _texture(ctx, ground_texture())
        self.bark_tex = _texture(ctx, bark_texture())
        self.shadow_fbo = ctx.framebuffer(depth_attachment=self.shadow_tex)
        self.proj = projection(intrinsics, near, far)
        self._scene = None

    def release(self) -> None:
        self._release_scene()
        for o in (self.fbo, self.color_rb, self.z_rb, self.label_rb, self.depth_rb, self.shadow_fbo,
                  self.shadow_tex, self.ground_tex, self.bark_tex, self.sky_vao, self.sky_vbo, self.prog, self.sky_prog, self.shadow_prog):
            o.release()

    def _release_scene(self) -> None:
        if self._scene:
            for o in self._scene:
                o.release()
        self._scene = None

    def set_scene(self, tree: Mesh, lighting: Lighting = Lighting(), *, ground: Mesh | None = None, bark_scale: float = 4.0,
                  ground_color=(0.25, 0.33, 0.12), sky: Sky | tuple = Sky(),
                  shadow_center=None, shadow_radius: float | None = None) -> None:
        """Upload the tree (and ground) and render the sun's shadow map once: tree and sun are static.

        The ground goes first in the buffers so the shadow pass can skip it (the plane casts
        no shadow and would only shadow itself).
        """
        self._release_scene()
        ctx = self.ctx
        ground = ground if ground is not None else ground_mesh(color=ground_color)
        n_ground_idx = ground.indices.size
        self.chunks = chunk_triangles(tree.positions, tree.indices) if tree.indices.size else None
        if self.chunks is not None:
            tree = dataclasses.replace(tree, indices=tree.indices[self.chunks.order])
        self.n_ground_tris = ground.indices.shape[0]
        mesh = merge([ground, tree])
        vbo = ctx.buffer(np.concatenate([mesh.positions, mesh.normals, mesh.uv, mesh.colors], axis=1)
                         .astype(np.float32).tobytes())
        ids = ctx.buffer(np.stack([mesh.labels, mesh.material], axis=1).astype(np.uint32).tobytes())
        ibo = ctx.buffer(mesh.indices.astype(np.uint32).tobytes())
        vao = ctx.vertex_array(self.prog, [(vbo, "3f 3f 2f 3f", "in_pos", "in_normal", "in_uv", "in_color"),
                                           (ids, "u u", "in_label", "in_material")], index_buffer=ibo,
                               index_element_size=4)
        svao = ctx.vertex_array(self.shadow_prog, [(vbo, "3f 12x 2f 12x", "in_pos", "in_uv"),
                                                   (ids, "4x u", "in_material")], index_buffer=ibo,
                                index_element_size=4)
        self._scene = (vao, svao, vbo, ids, ibo)
        self.triangles = mesh.triangles
        # shadow map: orthographic from the sun over the tree (ground plane excluded by size)
        pts = tree.positions if tree.positions.size else ground.positions
        c = np.asarray(shadow_center if shadow_center is not None else (pts.min(0) + pts.max(0)) / 2, np.float64)
        r = shadow_radius or float(np.linalg.norm(pts - c, axis=1).max()) * 1.05 + 0.5
        # the shadow on the ground reaches out along the sun's direction: widen the box
        el = max(math.radians(lighting.sun_elevation_deg), math.radians(10))
        r_ground = r + c[2] / math.tan(el)
        ldir = lighting.sun_dir
        fwd = -ldir
        up = np.array([0.0, 0.0, 1.0]) if abs(fwd[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
        right = np.cross(fwd, up)
        right /= np.linalg.norm(right)
        upv = np.cross(right, fwd)
        eye = c - fwd * (r_ground + 1.0)
        view = np.eye(4)
        view[:3, :3] = np.stack([right, upv, -fwd])
        view[:3, 3] = -view[:3, :3] @ eye
        n, f = 0.1, 2 * (r_ground + 1.0) + r
        ortho = np.diag([1 / r_ground, 1 / r_ground, -2 / (f - n), 1.0])
        ortho[2, 3] = -(f + n) / (f - n)
        self.light_vp = ortho @ view
        self.shadow_prog["light_vp"].write(_gl(self.light_vp))
        self.shadow_fbo.use()
        self.shadow_fbo.clear(depth=1.0)
        ctx.enable(ctx.DEPTH_TEST)
        if tree.indices.size:
            svao.render(vertices=tree.indices.size, first=n_ground_idx)
        texel_m = 2 * r_ground / self.shadow_tex.size[0]
        self.lighting = lighting
        p = self.prog
        p["proj"].write(_gl(self.proj))
        p["light_vp"].write(_gl(self.light_vp))
        p["sun_dir"].value = tuple(float(x) for x in ldir)
        p["sun_light"].value = lighting.sun_light
        p["ambient"].value = float(lighting.ambient)
        p["shadow_bias"].value = float(3.0 * texel_m / (f - n) * 2)
        p["ground_color"].value = tuple(float(x) for x in ground_color)
        p["bark_scale"].value = float(bark_scale)
        p["shadow_map"].value = 0
        p["ground_tex"].value = 1
        p["bark_tex"].value = 2
        self.sky_prog["sun_dir"].value = tuple(float(x) for x in ldir)
        if not isinstance(sky, Sky):
            sky = Sky(zenith=tuple(sky[0]), horizon=tuple(sky[1]))
        self.sky_prog["zenith"].value = tuple(float(x) for x in sky.zenith)
        self.sky_prog["horizon"].value = tuple(float(x) for x in sky.horizon)
        self.sky_prog["cloud_threshold"].value = float(sky.cloud_threshold)
        self.sky_prog["cloud_opacity"].value = float(sky.cloud_opacity)
        i = self.intr
        self.sky_prog["intr"].value = (float(i.fx), float(i.fy), float(i.cx), float(i.cy))

    def _ranges(self, pose: np.ndarray) -> list[tuple[int, int]]:
        """Index ranges to draw: visible cells, nearest first, so the depth test rejects hidden
        fragments before they are shaded (llvmpipe is fragment-bound on dense crowns)."""
        ch = self.chunks
        if not self.cull:
            return [(0, int(ch.count.sum()))]
        mask = visible_chunks(ch, pose, self.intr, self.near)
        idx = np.nonzero(mask)[0]
        zc = (ch.center[idx] - pose[:3, 3]) @ pose[:3, 2]
        idx = idx[np.argsort(zc, kind="stable")]
        return [(int(ch.start[i]), int(ch.count[i])) for i in idx]

    def render(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb uint8 HxWx3, depth float32 camera z in m with NaN for sky, labels uint8) for a camera-to-world pose."""
        if self._scene is None:
            raise RuntimeError("Renderer.render(): call set_scene() first")
        ctx = self.ctx
        vao = self._scene[0]
        pose = np.asarray(pose, np.float64)
        view = np.linalg.inv(pose)
        self.fbo.use()
        self.fbo.clear(depth=1.0)
        ctx.enable(ctx.DEPTH_TEST)
        self.prog["view"].write(_gl(view))
        self.prog["cam_pos"].value = tuple(float(x) for x in pose[:3, 3])
        self.shadow_tex.use(0)
        self.ground_tex.use(1)
        self.bark_tex.use(2)
        # near to far (tree cells, then the ground behind them, then the sky in what is left), so the
        # depth test rejects hidden fragments before they are shaded: llvmpipe is fragment-bound here
        g = self.n_ground_tris
        if self.chunks is not None:
            for first, count in self._ranges(pose):
                vao.render(vertices=3 * count, first=3 * (g + first))
        vao.render(vertices=3 * g, first=0)
        self.sky_prog["cam_rot"].write(np.ascontiguousarray(pose[:3, :3].T, np.float32).tobytes())
        self.sky_vao.render()
        W, H = self.intr.width, self.intr.height
        rgb = np.frombuffer(self.fbo.read(components=3, attachment=0, alignment=1), np.uint8).reshape(H, W, 3)
        z = np.frombuffer(self.fbo.read(components=1, attachment=1, dtype="f4", alignment=1), np.float32).reshape(H, W)
        lab = np.frombuffer(self.fbo.read(components=1, attachment=2, dtype="u1", alignment=1), np.uint8).reshape(H, W)
        depth = z.copy()
        depth[lab == SKY] = np.nan
        return rgb.copy(), depth, lab.copy()
