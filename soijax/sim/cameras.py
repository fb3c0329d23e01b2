"""Four simulated RGB-D cameras (RealSense D435-like) looking at the loop.

The rig: four cameras at azimuths 45°, 135°, 225°, 315° around the loop, ``distance``
0.8 m out and ``height_above_target`` 0.5 m above the aim point ``target`` (0, 0, 0.45),
the centroid of the loop hanging at rest: 0.94 m away, 32° down, no roll. Images are
640×480 with the D435 depth imager's vertical field of view, ``fovy`` 58° (its 87°
across belongs to the 16:9 mode), so ``fx = fy = 240 / tan(29°) ≈ 433 px``.

Conventions: ``K`` (3, 3) pinhole intrinsics with pixel centres at integer coordinates
(OpenCV: ``cx = (W - 1) / 2``, pixel ``(u, v)`` is column ``u``, row ``v``, row 0 at the
top); ``T_world_cam`` (4, 4) the camera-to-world pose, OpenCV axes (x right, y down, z
forward), so ``p_w = R @ p_cam + t`` and a depth pixel back-projects to
``p_cam = z · K⁻¹ [u, v, 1]``; ``depth`` metric z-depth, float32 m, 0 where there is no
return.

Rendering overwrites the free OpenGL camera's pose and frustum from ``K`` and
``T_world_cam`` before each draw (RGB and depth from one draw), so that the model needs
no ``<camera>`` elements and the stored calibration is what the rasteriser used.

Depth noise (:func:`apply_depth_noise`), D435-like and seeded: Gaussian with
``σ(z) = noise_a · z²`` (the stereo error ``z² · subpixel / (f · baseline)``: 50 mm
baseline, f ≈ 674 px, 0.05 px), returns outside ``[min_depth, max_depth]`` invalid, a
``dropout_rate`` of the pixels dropped to 0.

Rendering is headless through EGL or OSMesa: :func:`ensure_gl` tries EGL, then OSMesa
(each in a throw-away subprocess) unless ``MUJOCO_GL`` is set, and re-points an already
imported ``mujoco`` at the chosen backend. System packages (Debian / Ubuntu): ``libegl1``
and ``libgl1``, or ``libosmesa6`` and ``libgl1``.
"""

from __future__ import annotations

import atexit
import dataclasses
import math
import os
import re
import subprocess
import sys
from typing import NamedTuple, Sequence

import numpy as np

from soijax.sim.scene import fmt_mjcf

# ---------------------------------------------------------------------------------- GL


_GL_BACKENDS = ("egl", "osmesa")
_PROBE = (
    "import os, sys\n"
    "b = sys.argv[1]\n"
    "os.environ['MUJOCO_GL'] = b\n"
    "os.environ['PYOPENGL_PLATFORM'] = b\n"
    "import mujoco\n"
    "c = mujoco.GLContext(16, 16)\n"
    "c.make_current()\n"
    "c.free()\n"
)
_gl_backend: str | None = None


def _probe_gl(backend: str, timeout: float = 120.0) -> bool:
    """Whether a headless ``backend`` context can be made (in a subprocess: a failed
    attempt would leave PyOpenGL bound to the wrong platform in this process)."""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE, backend], env=env, capture_output=True, timeout=timeout)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


def _rebind_mujoco_gl(backend: str) -> None:
    """Point an already-imported ``mujoco`` at ``backend``'s GL context class.

    ``mujoco`` reads ``MUJOCO_GL`` once, when it is imported, and ``mujoco.Renderer``
    looks the context class up in ``mujoco.rendering.classic.gl_context`` each time
    one is made, so replacing it there switches later renderers.
    """
    import mujoco

    try:
        from mujoco.rendering.classic import gl_context
    except ImportError:  # older layout
        from mujoco import gl_context  # type: ignore[no-redef]
    if getattr(gl_context, "_MUJOCO_GL", backend) == backend:
        return
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            return
    except ImportError as e:
        raise RuntimeError(
            f"mujoco was imported before MUJOCO_GL was set and its GL backend cannot be "
            f"switched to {backend!r} now ({e}); set MUJOCO_GL={backend} in the environment "
            "or call soijax.sim.cameras.ensure_gl() before importing mujoco"
        ) from e
    gl_context.GLContext = GLContext
    gl_context._MUJOCO_GL = backend
    mujoco.GLContext = GLContext


def ensure_gl(backends: Sequence[str] = _GL_BACKENDS) -> str:
    """Choose the headless OpenGL backend and return its name.

    If ``MUJOCO_GL`` is set it is kept. Otherwise the first of ``backends`` that can make
    a context (EGL, then OSMesa) is written to ``MUJOCO_GL`` and ``PYOPENGL_PLATFORM``.
    Call it before ``mujoco`` is imported where possible; if ``mujoco`` is already
    loaded, its context class is switched to the chosen backend.
    """
    global _gl_backend
    if _gl_backend is None:
        current = os.environ.get("MUJOCO_GL", "").strip().lower()
        if current:
            _gl_backend = current
        else:
            for b in backends:
                if _probe_gl(b):
                    _gl_backend = b
                    break
            else:
                raise RuntimeError(
                    "no headless OpenGL backend works (tried "
                    + ", ".join(backends)
                    + "); install libegl1 and libgl1 (EGL) or libosmesa6 and libgl1 (OSMesa)"
                )
            os.environ["MUJOCO_GL"] = _gl_backend
            os.environ.setdefault("PYOPENGL_PLATFORM", _gl_backend)
    if "mujoco" in sys.modules and _gl_backend in _GL_BACKENDS:
        _rebind_mujoco_gl(_gl_backend)
    return _gl_backend


# ------------------------------------------------------------------------------ the rig


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """The camera rig and its depth noise.

    Attributes:
      width, height: image size, px.
      fovy: vertical field of view, degrees (58: the D435 depth imager's vertical FOV).
      distance: horizontal distance of each camera from ``target``, m.
      height_above_target: height of each camera above ``target``, m.
      target: the point every camera aims at (world, m): the rest loop's centroid.
      azimuths: camera azimuths around ``target``, degrees from +x (the corners).
      noise_a: depth noise std coefficient, 1/m: ``σ(z) = noise_a · z²``.
      dropout_rate: fraction of pixels dropped to 0 (uniformly at random).
      min_depth, max_depth: valid range of returns, m; others read 0.
      seed: default noise seed.
    """

    width: int = 640
    height: int = 480
    fovy: float = 58.0
    distance: float = 0.8
    height_above_target: float = 0.5
    target: tuple[float, float, float] = (0.0, 0.0, 0.45)
    azimuths: tuple[float, ...] = (45.0, 135.0, 225.0, 315.0)
    noise_a: float = 0.0015
    dropout_rate: float = 0.02
    min_depth: float = 0.2
    max_depth: float = 4.0
    seed: int = 0

    def __post_init__(self):
        for name in ("width", "height"):
            if getattr(self, name) < 1:
                raise ValueError(f"CameraConfig.{name} (image size, px) must be >= 1, got {getattr(self, name)}")
        if not 0 < self.fovy < 180:
            raise ValueError(f"CameraConfig.fovy must be in (0, 180) degrees, got {self.fovy}")
        if not 0 <= self.dropout_rate < 1:
            raise ValueError(f"CameraConfig.dropout_rate must be in [0, 1), got {self.dropout_rate}")
        if not self.noise_a >= 0:
            raise ValueError(f"CameraConfig.noise_a must be >= 0, got {self.noise_a}")
        if not 0 <= self.min_depth < self.max_depth:
            raise ValueError(
                f"CameraConfig.min_depth and max_depth need 0 <= min_depth < max_depth, got "
                f"{self.min_depth}, {self.max_depth}"
            )
        if not self.distance > 0 or len(self.target) != 3 or not self.azimuths:
            raise ValueError(
                f"CameraConfig needs distance > 0, a 3-vector target and at least one azimuth, got "
                f"distance={self.distance}, target={self.target}, azimuths={self.azimuths}"
            )

    @property
    def fovx(self) -> float:
        """Horizontal field of view, degrees (square pixels)."""
        t = math.tan(math.radians(self.fovy) / 2) * self.width / self.height
        return math.degrees(2 * math.atan(t))


class Camera(NamedTuple):
    """One calibrated camera: ``K`` (3, 3) and ``T_world_cam`` (4, 4), OpenCV convention."""

    name: str
    K: np.ndarray
    T_world_cam: np.ndarray
    width: int
    height: int


class Frame(NamedTuple):
    """One RGB-D view: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 m (0: no return)."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_world_cam: np.ndarray
    name: str = ""


def intrinsics(width: int, height: int, fovy: float) -> np.ndarray:
    """Pinhole ``K`` for square pixels, vertical FOV ``fovy`` (degrees), centred principal
    point with integer pixel centres (``cx = (W-1)/2``)."""
    f = 0.5 * height / math.tan(math.radians(fovy) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def look_at(position, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``T_world_cam`` (OpenCV: x right, y down, z forward) of a camera at ``position``
    aimed at ``target``, image x axis perpendicular to ``up`` (no roll)."""
    p, t, up = (np.asarray(a, np.float64) for a in (position, target, up))
    z = t - p
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("camera looks along the up direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = p
    return T


def camera_rig(config: CameraConfig = CameraConfig()) -> list[Camera]:
    """The cameras of ``config``: one per azimuth, aimed at ``config.target``."""
    K = intrinsics(config.width, config.height, config.fovy)
    target = np.asarray(config.target, np.float64)
    rig = []
    for i, az in enumerate(config.azimuths):
        a = math.radians(az)
        pos = target + np.array(
            [config.distance * math.cos(a), config.distance * math.sin(a), config.height_above_target]
        )
        rig.append(Camera(f"cam{i}", K.copy(), look_at(pos, target), config.width, config.height))
    return rig


def _fovy_of(cam: Camera) -> float:
    """Vertical FOV (degrees) of ``cam``; raises unless ``K`` is what MuJoCo can render
    (square pixels, centred principal point)."""
    K = np.asarray(cam.K, np.float64)
    W, H = cam.width, cam.height
    expect = intrinsics(W, H, 1.0)
    expect[0, 0] = expect[1, 1] = K[1, 1]
    if not np.allclose(K, expect, rtol=1e-9, atol=1e-9):
        raise ValueError(
            f"camera {cam.name!r}: MuJoCo renders square pixels with a centred principal "
            f"point; K must be intrinsics(width, height, fovy), got {K.tolist()}"
        )
    return math.degrees(2 * math.atan(0.5 * H / K[1, 1]))


def add_cameras(mj_model_xml: str, rig: Sequence[Camera]) -> str:
    """MJCF text with the rig as fixed ``<camera>`` elements of the worldbody.

    Not needed by :func:`render` (which works on any model); for viewers and for
    checking the calibration against MuJoCo's own camera convention (which looks along
    -z with y up: ``xyaxes`` are the OpenCV x axis and minus its y axis). Enlarges the
    offscreen framebuffer when the images are larger than the default 640×480.
    """
    cams = []
    for c in rig:
        R = np.asarray(c.T_world_cam, np.float64)[:3, :3]
        cams.append(
            f'<camera name="{c.name}" mode="fixed" pos="{fmt_mjcf(c.T_world_cam[:3, 3])}" '
            f'xyaxes="{fmt_mjcf(R[:, 0])} {fmt_mjcf(-R[:, 1])}" fovy="{_fovy_of(c):.12g}"/>'
        )
    xml, n = re.subn(r"(<worldbody[^>]*>)", lambda m: m.group(1) + "\n    " + "".join(cams), mj_model_xml, count=1)
    if n != 1:
        raise ValueError("no <worldbody> in the MJCF text")
    w = max((c.width for c in rig), default=0)
    h = max((c.height for c in rig), default=0)
    if (w > 640 or h > 480) and "<global" not in xml:
        glob = f'<global offwidth="{max(w, 640)}" offheight="{max(h, 480)}"/>'
        if re.search(r"<visual\s*>", xml):
            xml = re.sub(r"(<visual\s*>)", lambda m: m.group(1) + glob, xml, count=1)
        else:
            xml = re.sub(r"(<mujoco[^>]*>)", lambda m: m.group(1) + f"<visual>{glob}</visual>", xml, count=1)
    return xml


# ----------------------------------------------------------------------------- render


_RENDERERS: dict = {}  # (id(model), width, height) -> Renderer; the renderer keeps its model alive
_MAX_RENDERERS = 4


def get_renderer(model, width: int, height: int):
    """A cached ``mujoco.Renderer`` for ``model`` at ``width``×``height`` (one per size).

    Grows ``model.vis.global_.offwidth/offheight`` if the image is larger than the
    model's offscreen framebuffer.
    """
    key = (id(model), int(width), int(height))
    r = _RENDERERS.get(key)
    if r is not None and r.model is model:
        return r
    ensure_gl()
    import mujoco

    g = model.vis.global_
    g.offwidth, g.offheight = max(g.offwidth, width), max(g.offheight, height)
    r = mujoco.Renderer(model, height=height, width=width)
    while len(_RENDERERS) >= _MAX_RENDERERS:
        _RENDERERS.pop(next(iter(_RENDERERS))).close()
    _RENDERERS[key] = r
    return r


@atexit.register
def close_renderers() -> None:
    """Free the cached renderers (also at exit, before the GL libraries unload)."""
    while _RENDERERS:
        _RENDERERS.popitem()[1].close()


def _free_camera(model, cam: Camera):
    """A free ``MjvCamera`` at ``cam``'s position looking along its optical axis (the
    roll, which a free camera lacks, and the FOV are set by :func:`_place_camera`)."""
    import mujoco

    T = np.asarray(cam.T_world_cam, np.float64)
    fwd = T[:3, 2]
    free = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(model, free)
    free.type = mujoco.mjtCamera.mjCAMERA_FREE
    free.distance = 1.0
    free.lookat[:] = T[:3, 3] + fwd
    free.azimuth = math.degrees(math.atan2(fwd[1], fwd[0]))
    free.elevation = math.degrees(math.asin(np.clip(fwd[2], -1.0, 1.0)))
    return free


def _place_camera(scene, cam: Camera) -> None:
    """Overwrite the scene's OpenGL cameras (both eyes) with ``cam``'s pose and frustum."""
    T = np.asarray(cam.T_world_cam, np.float64)
    half = math.tan(math.radians(_fovy_of(cam)) / 2)
    for gl in scene.camera:
        gl.pos[:] = T[:3, 3]
        gl.forward[:] = T[:3, 2]
        gl.up[:] = -T[:3, 1]
        gl.orthographic = 0
        gl.frustum_center = 0.0
        gl.frustum_top = gl.frustum_near * half
        gl.frustum_bottom = -gl.frustum_near * half


def _linearize(raw: np.ndarray, near: float, far: float) -> np.ndarray:
    """Reversed-Z depth buffer -> metric z-depth (``mujoco.Renderer``'s formula)."""
    zfar, znear = np.float32(far), np.float32(near)
    c = -(zfar + znear) / (zfar - znear)
    d = -(np.float32(2) * zfar * znear) / (zfar - znear)
    c = np.float32(-0.5) * c - np.float32(0.5)
    d = np.float32(-0.5) * d
    return (d / (raw.astype(np.float64) + c)).astype(np.float32)


def _draw(renderer, width: int, height: int):
    """RGB and metric depth (0 where no surface) of one draw of ``renderer.scene``."""
    import mujoco

    scene = renderer.scene
    near, far = float(scene.camera[0].frustum_near), float(scene.camera[0].frustum_far)
    ctx, mjr, rect = (getattr(renderer, a, None) for a in ("_gl_context", "_mjr_context", "_rect"))
    if mjr is not None and rect is not None:  # one draw, both buffers
        if ctx is not None:
            ctx.make_current()
        mujoco.mjr_render(rect, scene, mjr)
        rgb = np.empty((height, width, 3), np.uint8)
        raw = np.empty((height, width), np.float32)
        mujoco.mjr_readPixels(rgb, raw, rect, mjr)
        if ctx is not None:
            rgb, raw = rgb[::-1].copy(), raw[::-1].copy()
        # reversed Z: the far plane (nothing drawn) reads 0
        return rgb, np.where(raw > 0, _linearize(raw, near, far), np.float32(0))
    # public API only: two draws (mujoco.Renderer's internals changed)
    rgb = renderer.render()
    renderer.enable_depth_rendering()
    try:
        depth = renderer.render()
    finally:
        renderer.disable_depth_rendering()
    return rgb, np.where(depth < far * (1 - 1e-4), depth, np.float32(0)).astype(np.float32)


def render(model, data, rig: Sequence[Camera], renderer=None) -> list[Frame]:
    """Render every camera of ``rig`` on ``model``/``data`` (noise-free).

    ``data`` must be up to date (``mj_forward`` or a step); ``renderer`` (optional) is
    used for cameras of its size, a cached one per size otherwise.
    """
    frames = []
    for cam in rig:
        r = renderer
        if r is None or (r.width, r.height) != (cam.width, cam.height):
            r = get_renderer(model, cam.width, cam.height)
        # the free camera puts the headlight at the camera; its frame is then made exact
        r.update_scene(data, camera=_free_camera(model, cam))
        _place_camera(r.scene, cam)
        rgb, depth = _draw(r, cam.width, cam.height)
        K, T = np.array(cam.K, np.float64), np.array(cam.T_world_cam, np.float64)
        frames.append(Frame(rgb, depth, K, T, cam.name))
    return frames


# ------------------------------------------------------------------------------ noise


def _rng(key_or_seed, *stream: int) -> np.random.Generator:
    """A numpy generator from an int seed, a JAX PRNG key or a ``Generator`` (used as
    is), on sub-stream ``stream`` (e.g. the view index)."""
    if isinstance(key_or_seed, np.random.Generator):
        return key_or_seed
    if isinstance(key_or_seed, (int, np.integer)):
        words = [int(key_or_seed) & 0xFFFFFFFFFFFFFFFF]
    else:  # a JAX key: raw (uint32[2]) or typed
        import jax

        k = key_or_seed
        if hasattr(k, "dtype") and jax.dtypes.issubdtype(k.dtype, jax.dtypes.prng_key):
            k = jax.random.key_data(k)
        words = [int(w) for w in np.asarray(k, np.uint32).ravel()]
    return np.random.default_rng(np.random.SeedSequence(words + [0x50F1] + [int(s) for s in stream]))


def apply_depth_noise(
    depth: np.ndarray, key_or_seed=None, config: CameraConfig = CameraConfig(), *, stream: Sequence[int] = ()
) -> np.ndarray:
    """D435-like noisy copy of a metric ``depth`` image (see the module docstring).

    Gaussian noise of std ``config.noise_a · z²``, returns outside
    ``[min_depth, max_depth]`` and a ``dropout_rate`` fraction of pixels set to 0,
    pixels without a surface (0 or NaN) left at 0. ``key_or_seed``: int, JAX key or
    numpy ``Generator`` (``None``: ``config.seed``); ``stream`` picks an independent
    sub-stream of an int/key (e.g. ``(view,)``). Same seed, same result.
    """
    rng = _rng(config.seed if key_or_seed is None else key_or_seed, *stream)
    z = np.asarray(depth, np.float32)
    gauss = rng.standard_normal(z.shape, dtype=np.float32)
    drop = rng.random(z.shape, dtype=np.float32) < config.dropout_rate
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(z) & (z >= config.min_depth) & (z <= config.max_depth) & ~drop
    noisy = z + np.float32(config.noise_a) * np.square(z) * gauss
    return np.where(valid & (noisy > 0), noisy, np.float32(0)).astype(np.float32)


def add_noise(frames: Sequence[Frame], key_or_seed=None, config: CameraConfig = CameraConfig()) -> list[Frame]:
    """``frames`` with noisy depth, view ``i`` on sub-stream ``i`` of ``key_or_seed``."""
    key = config.seed if key_or_seed is None else key_or_seed
    return [f._replace(depth=apply_depth_noise(f.depth, key, config, stream=(i,))) for i, f in enumerate(frames)]


def render_plant(plant, rig: Sequence[Camera], renderer=None) -> list[Frame]:
    """Render every camera of ``rig`` on the current state of ``plant`` (a
    :class:`soijax.sim.Plant` of either backend; noise-free, as :func:`render`)."""
    return render(plant.mj_model, plant.mj_data(), rig, renderer)


def render_state(
    plant,
    state_vector,
    rig: Sequence[Camera],
    renderer=None,
    *,
    noise: CameraConfig | None = None,
    key_or_seed=None,
) -> list[Frame]:
    """Observations of a saved state vector (S,) (:meth:`soijax.sim.Plant.state`).

    Restores it with ``plant.set_state`` (the plant, a :class:`soijax.sim.Plant`, is
    left in that state) and renders (:func:`render_plant`); with ``noise`` a config,
    the depth is noised by :func:`add_noise` with ``key_or_seed`` (default
    ``noise.seed``). The same state (and seed) gives the same images.
    """
    plant.set_state(np.asarray(state_vector, np.float64))
    frames = render_plant(plant, rig, renderer)
    if noise is not None:
        frames = add_noise(frames, key_or_seed, noise)
    return frames


# ------------------------------------------------------------------------- geometry


def project(points: np.ndarray, cam) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(N, 2)`` (u, v) and z-depth ``(N,)`` of world points in
    ``cam`` (a :class:`Camera` or :class:`Frame`)."""
    T = np.asarray(cam.T_world_cam, np.float64)
    p = (np.asarray(points, np.float64).reshape(-1, 3) - T[:3, 3]) @ T[:3, :3]
    uvw = p @ np.asarray(cam.K, np.float64).T
    return uvw[:, :2] / uvw[:, 2:3], p[:, 2]


def backproject(depth: np.ndarray, cam, uv: np.ndarray | None = None) -> np.ndarray:
    """World points of depth pixels: ``(N, 3)`` for integer pixels ``uv`` (N, 2) as
    (column, row), or ``(H·W, 3)`` for the whole image (NaN where depth is 0)."""
    depth = np.asarray(depth)
    if uv is None:
        v, u = np.mgrid[: depth.shape[0], : depth.shape[1]]
        uv = np.stack([u.ravel(), v.ravel()], axis=1)
    uv = np.asarray(uv).reshape(-1, 2)
    z = depth[uv[:, 1].astype(int), uv[:, 0].astype(int)].astype(np.float64)
    z = np.where(z > 0, z, np.nan)
    rays = np.concatenate([uv.astype(np.float64), np.ones((len(uv), 1))], axis=1) @ np.linalg.inv(cam.K).T
    T = np.asarray(cam.T_world_cam, np.float64)
    return (rays * z[:, None]) @ T[:3, :3].T + T[:3, 3]


def point_cloud(frame: Frame, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """World points ``(N, 3)`` and their colours ``(N, 3)`` uint8 of the valid depth
    pixels of ``frame`` (every ``stride``-th row and column)."""
    v, u = np.mgrid[0 : frame.depth.shape[0] : stride, 0 : frame.depth.shape[1] : stride]
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    keep = frame.depth[uv[:, 1], uv[:, 0]] > 0
    uv = uv[keep]
    return backproject(frame.depth, frame, uv), frame.rgb[uv[:, 1], uv[:, 0]]


__all__ = [
    "Camera",
    "CameraConfig",
    "Frame",
    "add_cameras",
    "add_noise",
    "apply_depth_noise",
    "backproject",
    "camera_rig",
    "close_renderers",
    "ensure_gl",
    "get_renderer",
    "intrinsics",
    "look_at",
    "point_cloud",
    "project",
    "render",
    "render_plant",
    "render_state",
]
