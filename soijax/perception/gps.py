"""Global Particle Sampling (GPS): the paper's Algorithm 1, from four RGB-D views to N particles.

    register views → HSV filter (SOI) → voxel grid (v_s) → SOR (k) → normals
    → ball pivoting → remove non-manifold edges / vertices → resample to N particles

plus the handles (HSV filter of their colour, two clusters) and the handle particles (those
within ``r`` of a handle). Each stage is a function of :mod:`soijax.perception.stages`;
:func:`global_particle_sampling` runs them in order and times each. A view holds ``rgb (H,
W, 3) uint8``, ``depth (H, W)`` (metric z-depth, m; 0, NaN or negative: no return), ``K (3,
3)`` and ``T_world_cam (4, 4)`` (OpenCV convention; :class:`soijax.sim.cameras.Frame`, or
stacked arrays through :func:`as_views`).

Bad input raises :class:`PerceptionError` saying why (no view with depth, no SOI pixel,
too few points, no triangle, a mesh that cannot be made manifold), with three documented
fallbacks recorded in the result's ``notes``: a view without depth is skipped; with
``mesh_fallback="points"`` the particles are sampled from the cleaned cloud instead of the
mesh; hidden handles are taken at the ``grippers`` given (they are welded to them).
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple, Sequence

import numpy as np

from soijax.perception import stages as S
from soijax.perception.stages import HSVRange, PerceptionError

# Paper table rows <- the stages timed here (ms). "ball_pivoting" in the paper is
# taken to include normals and the non-manifold cleanup, which it has no row for.
PAPER_ROWS = {
    "Point Cloud Registration": ("registration",),
    "SOI Extraction": ("soi_extraction",),
    "Down-sampling": ("downsampling",),
    "Outlier Removal": ("outlier_removal",),
    "Ball Pivoting": ("normals", "ball_pivoting", "mesh_cleanup"),
    "Particle Sampling": ("particle_sampling",),
}
PAPER_MS = {
    "Point Cloud Registration": 3.13,
    "SOI Extraction": 6.94,
    "Down-sampling": 7.05,
    "Outlier Removal": 8.75,
    "Ball Pivoting": 15.65,
    "Particle Sampling": 6.08,
}


@dataclasses.dataclass(frozen=True)
class PerceptionConfig:
    """Parameters of GPS (and LPS), with the reason for each default.

    The paper names ``v_s``, ``k``, ``r`` and ``N`` but gives no values; these are chosen
    for this scene (a 0.94 m rim of 6 mm capsules seen from ~0.94 m by 640×480 D435-like
    cameras, a pixel ≈ 2.2 mm there). The measurements behind them are in
    ``benchmarks/RESULTS.md``.

    Attributes:
      n_particles: ``N``: 64, the datasets' particle count, so that perceived and simulated
        states are interchangeable for the dynamics model.
      rim_hsv: HSV boxes of the SOI colour, flat ``(hue_min, hue_max, sat_min, val_min,
        sat_max, val_max)`` per box so that ``soijax.config`` can set it (:attr:`rim_boxes`).
        The rim's hue is 3.75°: 340–20°, saturation ≥ 0.5 (not the grey floor or
        highlights), value ≥ 0.1 (not the black background).
      handle_hsv: the handle colour's boxes, same layout: hue 226°, 205–250° (the green
        grippers and the rim fall outside). Empty: no handle colour.
      soi_includes_handles: the handle links are part of the loop in this scene (without
        them the SOI has two 6 cm gaps).
      filter_in_image: HSV-filter the pixels and back-project the matches: the points of
        Algorithm 1's order (``False``), without building the full-scene cloud.
      icp_max_distance: ICP correspondence distance refining the extrinsics, m; 0 (off):
        simulated extrinsics are exact and each corner view sees another side of the tube,
        so ICP adds error. ~0.01 for a hand-calibrated rig.
      icp_iterations, icp_max_correction: ICP iterations per view; a correction moving any
        point by more than this (m) is rejected.
      icp_voxel: ICP runs on clouds down-sampled to this voxel, m (half ``v_s``: fast).
      voxel_size: ``v_s``, m: 8 mm, two thirds of the rim's 12 mm tube and well above the
        depth noise; it leaves about the paper's ~500 points, and was the fastest of the
        equally accurate sizes.
      sor_k: ``k`` neighbours of SOR: 20 (Open3D's and PCL's customary value; ~6 cm of rim).
      sor_std_ratio: SOR threshold, standard deviations: 2.0 (customary).
      normal_radius: normal search radius in ``voxel_size``: 3, twice the tube's width, so
        the PCA sees a strip of rim.
      normal_max_nn: at most this many neighbours per normal.
      bpa_radii: ball radii in mean nearest-neighbour spacings: the smaller closes dense
        patches, the larger bridges a missing voxel.
      cleanup_rounds: rounds of non-manifold removal before giving up.
      sampling: ``"poisson"`` (farthest-point thinned; more accurate) or ``"uniform"``.
      oversample: uniform samples per particle before the thinning (Open3D's ``init_factor``).
      handle_radius: ``r`` of the handle ball, m: half the 5.9 cm handle link, and the
        dynamics model's ``ModelConfig.handle_radius``.
      min_points: fewest points after SOR to attempt a reconstruction.
      handle_min_points: fewest handle points per handle (after down-sampling).
      mesh_fallback: ``"raise"`` or ``"points"`` when the mesh cannot be made manifold.
      lps_cell: LPS only: edge of the grid cells that cut each view's cloud into pieces for
        their convex hulls, m: under one 5.9 cm link, so each piece is nearly straight.
      seed: seed of the particle sampling (deterministic output).
    """

    n_particles: int = 64
    rim_hsv: tuple = (340.0, 20.0, 0.5, 0.1, 1.0, 1.0)
    handle_hsv: tuple = (205.0, 250.0, 0.5, 0.1, 1.0, 1.0)
    soi_includes_handles: bool = True
    filter_in_image: bool = True
    icp_max_distance: float = 0.0
    icp_iterations: int = 20
    icp_max_correction: float = 0.02
    icp_voxel: float = 0.004
    voxel_size: float = 0.008
    sor_k: int = 20
    sor_std_ratio: float = 2.0
    normal_radius: float = 3.0
    normal_max_nn: int = 30
    bpa_radii: tuple = (1.5, 3.0)
    cleanup_rounds: int = 5
    sampling: str = "poisson"
    oversample: int = 5
    handle_radius: float = 0.03
    min_points: int = 20
    handle_min_points: int = 3
    mesh_fallback: str = "raise"
    lps_cell: float = 0.04
    seed: int = 0

    def __post_init__(self):
        for name in ("n_particles", "sor_k", "normal_max_nn", "oversample", "min_points", "handle_min_points"):
            if getattr(self, name) < 1:
                raise ValueError(f"PerceptionConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("icp_iterations", "cleanup_rounds"):
            if getattr(self, name) < 0:
                raise ValueError(f"PerceptionConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in (
            "voxel_size",
            "handle_radius",
            "sor_std_ratio",
            "normal_radius",
            "icp_voxel",
            "icp_max_correction",
            "lps_cell",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"PerceptionConfig.{name} must be positive, got {getattr(self, name)}")
        if not self.icp_max_distance >= 0:
            raise ValueError(f"PerceptionConfig.icp_max_distance must be >= 0 (0: no ICP), got {self.icp_max_distance}")
        if not self.bpa_radii or min(self.bpa_radii) <= 0:
            raise ValueError(f"PerceptionConfig.bpa_radii must be positive multiples, got {self.bpa_radii}")
        if self.sampling not in ("poisson", "uniform"):
            raise ValueError(f"PerceptionConfig.sampling must be 'poisson' or 'uniform', got {self.sampling!r}")
        if self.mesh_fallback not in ("raise", "points"):
            raise ValueError(f"PerceptionConfig.mesh_fallback must be 'raise' or 'points', got {self.mesh_fallback!r}")
        for name in ("rim_hsv", "handle_hsv"):
            object.__setattr__(self, name, _flat_boxes(getattr(self, name), name))

    @property
    def rim_boxes(self) -> tuple:
        """:attr:`rim_hsv` as :class:`HSVRange` boxes."""
        return _boxes(self.rim_hsv)

    @property
    def handle_boxes(self) -> tuple:
        """:attr:`handle_hsv` as :class:`HSVRange` boxes."""
        return _boxes(self.handle_hsv)


def _flat_boxes(value, name: str) -> tuple:
    """HSV boxes as one flat tuple of 6 floats per box; accepts HSVRange s, nested
    tuples, or flat tuples (4 numbers per box take the default maxima 1, 1)."""
    items = list(value)
    if items and all(isinstance(b, (tuple, list)) for b in items):  # nested / HSVRange
        out = []
        for b in items:
            out += list(HSVRange(*b))
        items = out
    if len(items) == 4:
        items += [1.0, 1.0]
    if len(items) % 6:
        raise ValueError(
            f"PerceptionConfig.{name}: want 6 numbers per HSV box (hue_min, hue_max, sat_min, val_min, sat_max, "
            f"val_max), got {len(items)}"
        )
    return tuple(float(x) for x in items)


def _boxes(flat: tuple) -> tuple:
    return tuple(HSVRange(*flat[i : i + 6]) for i in range(0, len(flat), 6))


class Perception(NamedTuple):
    """What perception returns (host-side numpy).

    Attributes:
      particles: (N, 3) SOI particles, m.
      handles: (2, 3) handle positions, m (ordered as the grippers if given).
      handle_mask: (N,) bool, particle within ``handle_radius`` of a handle.
      handle_arm: (N,) int8, the handle (0 or 1) of each handle particle, -1 elsewhere.
      timings: stage name -> wall time, ms (see :data:`PAPER_ROWS` for the paper's rows).
      cloud: (M, 3) the SOI cloud the surface was built from (after SOR), m.
      vertices, triangles: the cleaned mesh ((0, 3) arrays for LPS / the point fallback).
      notes: fallbacks taken, one line each (empty when none).
    """

    particles: np.ndarray
    handles: np.ndarray
    handle_mask: np.ndarray
    handle_arm: np.ndarray
    timings: dict
    cloud: np.ndarray
    vertices: np.ndarray
    triangles: np.ndarray
    notes: tuple = ()


def as_views(rgb, depth, K, T_world_cam) -> list[tuple]:
    """Views from stacked arrays: ``rgb (V, H, W, 3)``, ``depth (V, H, W)``, ``K (V, 3, 3)``
    or one ``(3, 3)`` for all, ``T_world_cam (V, 4, 4)`` (e.g. a dataset's observations
    with :func:`soijax.sim.cameras.camera_rig`)."""
    rgb, depth = np.asarray(rgb), np.asarray(depth)
    K = np.asarray(K, np.float64)
    T = np.asarray(T_world_cam, np.float64)
    if rgb.ndim != 4 or depth.ndim != 3 or len(rgb) != len(depth):
        raise PerceptionError(f"as_views: want rgb (V, H, W, 3) and depth (V, H, W), got {rgb.shape}, {depth.shape}")
    Ks = np.broadcast_to(K, (len(rgb), 3, 3)) if K.shape == (3, 3) else K
    if len(Ks) != len(rgb) or T.shape != (len(rgb), 4, 4):
        raise PerceptionError(f"as_views: {len(rgb)} views but K {K.shape} and T_world_cam {T.shape}")
    return [(rgb[i], depth[i], Ks[i], T[i]) for i in range(len(rgb))]


def _unpack(view, i):
    if isinstance(view, (tuple, list)) and len(view) == 4 and not hasattr(view, "rgb"):
        return S.check_frame(*view, name=f"view {i}")
    try:
        return S.check_frame(
            view.rgb, view.depth, view.K, view.T_world_cam, name=getattr(view, "name", "") or f"view {i}"
        )
    except AttributeError as e:
        raise PerceptionError(
            f"view {i}: want a Frame (rgb, depth, K, T_world_cam) or a 4-tuple, got {type(view)}"
        ) from e


def checked_views(views: Sequence) -> tuple[list[tuple], list[str]]:
    """Validate the views and drop those without any depth (returns ``(views, notes)``)."""
    if len(views) == 0:
        raise PerceptionError("no camera views given")
    checked = [_unpack(v, i) for i, v in enumerate(views)]
    notes, kept = [], []
    for i, v in enumerate(checked):
        if not np.any(v[1] > 0):
            notes.append(f"view {i}: no valid depth (all missing, zero or NaN); skipped")
        else:
            kept.append(v)
    if not kept:
        raise PerceptionError(f"none of the {len(checked)} views has any valid depth (all missing, zero or NaN)")
    return kept, notes


def camera_centres(views) -> np.ndarray:
    return np.stack([np.asarray(v[3])[:3, 3] for v in views])


class _Clock:
    def __init__(self):
        self.t = time.perf_counter()
        self.ms: dict = {}

    def lap(self, name):
        now = time.perf_counter()
        self.ms[name] = self.ms.get(name, 0.0) + (now - self.t) * 1e3
        self.t = now


def soi_ranges(config: PerceptionConfig) -> tuple:
    return config.rim_boxes + (config.handle_boxes if config.soi_includes_handles else ())


def extract_soi(views, config: PerceptionConfig, clock: _Clock | None = None):
    """Registration and SOI extraction (the order of ``config.filter_in_image``).

    Returns ``(soi points (M, 3), registered SOI cloud, handle points (H, 3))``.
    """
    clock = clock or _Clock()
    ranges = soi_ranges(config)
    icp = dict(
        icp_max_distance=config.icp_max_distance,
        icp_iterations=config.icp_iterations,
        icp_max_correction=config.icp_max_correction,
        icp_voxel=config.icp_voxel,
    )
    if config.filter_in_image:
        masks = [S.hsv_masks(v[0], ranges, config.handle_boxes) for v in views]
        clock.lap("soi_extraction")
        reg = S.register(views, [m | h for m, h in masks], **icp)
        clock.lap("registration")
        # per-point labels from the points' colours (a few thousand points: ~0.1 ms)
        is_soi, is_handle = S.hsv_masks(reg.colors, ranges, config.handle_boxes)
        clock.lap("soi_extraction")
    else:
        reg = S.register(views, **icp)
        clock.lap("registration")
        is_soi, is_handle = S.hsv_masks(reg.colors, ranges, config.handle_boxes)
        clock.lap("soi_extraction")
    n_soi = int(is_soi.sum())
    if n_soi == 0:
        raise PerceptionError(
            f"no SOI pixels: none of the {len(reg.points)} points with depth in {len(views)} views has the "
            f"SOI colour (HSV {list(map(tuple, ranges))}); check the colour ranges, the lighting and that "
            "the SOI is in view"
        )
    return reg.points[is_soi], reg, reg.points[is_handle]


def _handles(handle_points, config, grippers, notes, clock):
    try:
        if len(handle_points) == 0:
            raise PerceptionError("handles: no handle-coloured pixels with depth")
        hp = S.voxel_downsample(handle_points, config.voxel_size)
        handles = S.locate_handles(hp, config.handle_min_points, reference=grippers)
    except PerceptionError as e:
        if grippers is None:
            raise
        handles = np.asarray(grippers, np.float64)[:, :3].copy()
        notes.append(f"{e}; using the gripper positions as the handles")
    clock.lap("handles")
    return handles


def global_particle_sampling(
    views: Sequence, config: PerceptionConfig = PerceptionConfig(), grippers=None
) -> Perception:
    """SOI particles from multi-view RGB-D (the paper's Algorithm 1; see the module docstring).

    ``views``: :class:`soijax.sim.cameras.Frame` s or ``(rgb, depth, K, T_world_cam)``
    tuples. ``grippers``: optional (2, 3+) gripper positions, which order the handles as the
    arms and stand in for handles that cannot be seen. Raises :class:`PerceptionError`.
    """
    clock = _Clock()
    views, notes = checked_views(views)
    clock.lap("input_checks")
    soi, _, handle_points = extract_soi(views, config, clock)
    pts = S.voxel_downsample(soi, config.voxel_size)
    clock.lap("downsampling")
    if len(pts) < config.min_points:
        raise PerceptionError(
            f"too few SOI points: {len(pts)} after voxel down-sampling ({len(soi)} before), "
            f"at least {config.min_points} needed for outlier removal and ball pivoting"
        )
    pts, _ = S.remove_outliers(pts, min(config.sor_k, len(pts) - 1), config.sor_std_ratio)
    clock.lap("outlier_removal")
    if len(pts) < config.min_points:
        raise PerceptionError(
            f"too few SOI points for ball pivoting: {len(pts)} after outlier removal, at least {config.min_points}"
        )
    normals = S.estimate_normals(
        pts, config.normal_radius * config.voxel_size, config.normal_max_nn, viewpoints=camera_centres(views)
    )
    clock.lap("normals")
    spacing = S.mean_spacing(pts)
    empty_v, empty_t = np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    try:
        verts, tris = S.ball_pivoting(pts, normals, [f * spacing for f in config.bpa_radii])
        clock.lap("ball_pivoting")
        verts, tris = S.clean_mesh(verts, tris, config.cleanup_rounds)
        clock.lap("mesh_cleanup")
        particles = S.sample_mesh(verts, tris, config.n_particles, config.sampling, config.oversample, config.seed)
    except PerceptionError as e:
        if config.mesh_fallback != "points" or len(pts) < config.n_particles:
            raise
        clock.lap("mesh_cleanup")
        notes.append(f"{e}; particles sampled from the point cloud instead")
        verts, tris = empty_v, empty_t
        particles = pts[S.farthest_point_sampling(pts, config.n_particles)]
    clock.lap("particle_sampling")
    handles = _handles(handle_points, config, grippers, notes, clock)
    arm = S.handle_arms(particles, handles, config.handle_radius)
    return Perception(particles, handles, arm >= 0, arm, clock.ms, pts, verts, tris, tuple(notes))


def paper_rows(timings: dict) -> dict:
    """Stage timings (ms) summed into the rows of the paper's computation-time table."""
    return {row: sum(timings.get(s, 0.0) for s in stages) for row, stages in PAPER_ROWS.items()}


__all__ = [
    "PAPER_MS",
    "PAPER_ROWS",
    "Perception",
    "PerceptionConfig",
    "as_views",
    "camera_centres",
    "checked_views",
    "extract_soi",
    "global_particle_sampling",
    "paper_rows",
    "soi_ranges",
]
