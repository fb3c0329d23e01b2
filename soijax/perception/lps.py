"""Local Particle Sampling (LPS): the paper's baseline, behind the interface of GPS.

The paper's SOI partial clouds "encapsulated with different convex hulls", sampled and
combined. Here: per camera, the SOI pixels (GPS's HSV filter) back-projected, one partial
cloud per view, never fused; each cloud voxel-down-sampled and cut by a grid of cell
``lps_cell`` into local pieces (one hull around a ring would fill its inside), each piece
of at least four non-coplanar points replaced by its convex hull, smaller or flat ones kept
as points; ``N`` particles spread over all hulls in proportion to area (largest-remainder
rounding, so exactly ``N``). No global reconstruction, outlier removal or topology: the
overlapping hulls are simply combined, which is what GPS is compared against.
"""

from __future__ import annotations

import numpy as np

from soijax.perception import gps as G
from soijax.perception import stages as S
from soijax.perception.gps import Perception, PerceptionConfig
from soijax.perception.stages import PerceptionError


def _allocate(weights: np.ndarray, n: int) -> np.ndarray:
    """Integers summing to ``n`` proportional to ``weights`` (largest remainder)."""
    w = np.asarray(weights, np.float64)
    share = n * w / w.sum()
    out = np.floor(share).astype(np.int64)
    out[np.argsort(-(share - out))[: n - out.sum()]] += 1
    return out


def convex_pieces(points: np.ndarray, cell: float):
    """Convex hulls of the pieces of ``points`` in a grid of ``cell``-sized cubes.

    Returns ``(hulls, loose)``: a list of ``(vertices, triangles)`` (scipy Qhull) and a
    list of point arrays for the pieces too small or flat for a hull.
    """
    from scipy.spatial import ConvexHull, QhullError

    keys = np.floor(points / cell).astype(np.int64)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    splits = np.flatnonzero(np.diff(inv[order])) + 1
    hulls, loose = [], []
    for idx in np.split(order, splits):
        piece = points[idx]
        if len(piece) >= 4:
            try:
                h = ConvexHull(piece)
                hulls.append((piece, h.simplices.astype(np.int64)))
                continue
            except QhullError:  # flat or degenerate piece
                pass
        loose.append(piece)
    return hulls, loose


def local_particle_sampling(views, config: PerceptionConfig = PerceptionConfig(), grippers=None) -> Perception:
    """SOI particles by LPS; inputs, output and errors as :func:`soijax.perception.global_particle_sampling`.

    ``timings`` has ``soi_extraction``, ``registration`` (per-view back-projection),
    ``convex_hulls``, ``particle_sampling`` and ``handles``.
    """
    clock = G._Clock()
    views, notes = G.checked_views(views)
    clock.lap("input_checks")
    ranges = G.soi_ranges(config)
    masks = [S.hsv_masks(v[0], ranges, config.handle_boxes) for v in views]
    clock.lap("soi_extraction")
    partial, handle_pts = [], []
    for v, (soi, hnd) in zip(views, masks):
        p, _ = S.backproject_pixels(v[1], v[2], v[3], soi)
        if len(p):
            partial.append(p)
        q, _ = S.backproject_pixels(v[1], v[2], v[3], hnd)
        handle_pts.append(q)
    clock.lap("registration")
    if not partial:
        raise PerceptionError(
            f"no SOI pixels: no pixel with depth in {len(views)} views has the SOI colour "
            f"(HSV {list(map(tuple, ranges))}); check the colour ranges, the lighting and that the SOI is in view"
        )
    hulls, loose = [], []
    for p in partial:
        d = S.voxel_downsample(p, config.voxel_size)
        h, lo = convex_pieces(d, config.lps_cell)
        hulls += h
        loose += lo
    clock.lap("convex_hulls")
    n = config.n_particles
    areas = [float(S.triangle_areas(v, t).sum()) for v, t in hulls]
    # a loose piece counts as the area its points cover at the voxel size
    weights = np.array(areas + [len(p) * config.voxel_size**2 for p in loose])
    if len(weights) == 0 or not weights.sum() > 0:
        raise PerceptionError("LPS: the SOI points form no piece with area")
    counts = _allocate(weights, n)
    rng = np.random.default_rng(config.seed)
    out = []
    for (v, t), k in zip(hulls, counts[: len(hulls)]):
        if k:
            out.append(S.sample_triangles(v, t, int(k), rng))
    for p, k in zip(loose, counts[len(hulls) :]):
        if k:
            out.append(p[rng.choice(len(p), int(k), replace=len(p) < k)])
    particles = np.concatenate(out)
    clock.lap("particle_sampling")
    handles = G._handles(np.concatenate(handle_pts), config, grippers, notes, clock)
    arm = S.handle_arms(particles, handles, config.handle_radius)
    cloud = np.concatenate(partial)
    return Perception(
        particles, handles, arm >= 0, arm, clock.ms, cloud, np.zeros((0, 3)), np.zeros((0, 3), np.int64), tuple(notes)
    )


__all__ = ["convex_pieces", "local_particle_sampling"]
