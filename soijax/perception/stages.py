"""The stages of Global Particle Sampling, one function each, numpy in and numpy out.

Points are ``(M, 3)`` float64 metres, colours ``(M, 3)`` uint8, meshes ``vertices (V, 3)``
+ ``triangles (T, 3)`` int. Each stage validates its input and raises
:class:`PerceptionError` (a ``ValueError``) naming what was wrong, rather than handing
Open3D an input it would fail on deep inside or answer silently wrong. Open3D's legacy API
(the only one with ball pivoting) does down-sampling, outlier removal, normals, ball
pivoting, mesh cleanup and ICP; HSV filtering, back-projection and sampling are numpy.
:func:`soijax.perception.gps.global_particle_sampling` strings them together.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np


class PerceptionError(ValueError):
    """Perception cannot produce particles from this input; the message says why."""


class HSVRange(NamedTuple):
    """A box in HSV space: hue in degrees ``[0, 360)``, saturation and value in ``[0, 1]``.

    ``hue_min > hue_max`` wraps around 0° (red: ``340 .. 20``).
    """

    hue_min: float
    hue_max: float
    sat_min: float = 0.5
    val_min: float = 0.1
    sat_max: float = 1.0
    val_max: float = 1.0


# ----------------------------------------------------------------------- validation


def _o3d():
    try:
        import open3d as o3d
    except ImportError as e:  # pragma: no cover - depends on the machine
        raise ImportError(
            f"soijax.perception needs open3d ({e}); `pip install open3d` "
            "(on a bare Debian/Ubuntu also `apt-get install libusb-1.0-0 libgl1`)"
        ) from e
    return o3d


def check_points(points, name: str = "points", min_points: int = 1) -> np.ndarray:
    """``points`` as a finite ``(M, 3)`` float64 array with at least ``min_points`` rows."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise PerceptionError(f"{name}: expected an (M, 3) array, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise PerceptionError(f"{name}: {int(np.sum(~np.isfinite(p).all(1)))} of {len(p)} points are NaN or inf")
    if len(p) < min_points:
        raise PerceptionError(f"{name}: {len(p)} points, at least {min_points} needed")
    return p


def _pcd(points: np.ndarray):
    o3d = _o3d()
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(points)
    return pcd


def _mesh(vertices: np.ndarray, triangles: np.ndarray):
    o3d = _o3d()
    m = o3d.geometry.TriangleMesh()
    m.vertices = o3d.utility.Vector3dVector(np.asarray(vertices, np.float64))
    m.triangles = o3d.utility.Vector3iVector(np.asarray(triangles, np.int32))
    return m


def check_mesh(vertices, triangles, name: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """A validated ``(vertices (V, 3) float64, triangles (T, 3) int64)`` pair."""
    v = check_points(vertices, f"{name} vertices")
    t = np.asarray(triangles)
    if t.ndim != 2 or t.shape[1] != 3 or (t.size and not np.issubdtype(t.dtype, np.integer)):
        raise PerceptionError(f"{name}: triangles must be an (T, 3) integer array, got {t.shape} {t.dtype}")
    t = t.astype(np.int64)
    if t.size and (t.min() < 0 or t.max() >= len(v)):
        raise PerceptionError(f"{name}: triangle indices outside [0, {len(v)})")
    return v, t


# ------------------------------------------------------------------------------ HSV


def _in_ranges(h, s, v, ranges) -> np.ndarray:
    hit = np.zeros(h.shape, bool)
    for rg in ranges:
        if rg.hue_min <= rg.hue_max:
            in_h = (h >= rg.hue_min) & (h <= rg.hue_max)
        else:  # wraps around 0 degrees
            in_h = (h >= rg.hue_min) | (h <= rg.hue_max)
        hit |= in_h & (s >= rg.sat_min) & (s <= rg.sat_max) & (v >= rg.val_min) & (v <= rg.val_max)
    return hit


def hsv_masks(rgb, *range_sets: Sequence[HSVRange]) -> tuple[np.ndarray, ...]:
    """One ``(...)`` bool mask per set of HSV boxes for ``rgb`` ``(..., 3)`` uint8: colour in any box.

    HSV as :func:`colorsys.rgb_to_hsv` (hue in degrees). A conservative integer test (chroma
    ``max - min >= 255 · s_min · v_min``) picks the candidates, so HSV is computed for those
    only, once for all sets.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim < 1 or rgb.shape[-1] != 3:
        raise PerceptionError(f"colours: expected (..., 3), got shape {rgb.shape}")
    if rgb.dtype != np.uint8:
        raise PerceptionError(f"colours: expected uint8 RGB, got {rgb.dtype}")
    shape = rgb.shape[:-1]
    outs = [np.zeros(int(np.prod(shape)), bool) for _ in range_sets]
    boxes = [rg for rs in range_sets for rg in rs]
    if not boxes:
        return tuple(o.reshape(shape) for o in outs)
    r, g, b = rgb[..., 0].ravel(), rgb[..., 1].ravel(), rgb[..., 2].ravel()
    mx = np.maximum(np.maximum(r, g), b)
    c = mx - np.minimum(np.minimum(r, g), b)  # uint8, no overflow
    c_lo = max(int(np.floor(255.0 * min(rg.sat_min * rg.val_min for rg in boxes))), 1)
    cand = np.flatnonzero(c >= c_lo)
    if cand.size:
        r, g, b, mx, c = (a[cand].astype(np.float32) for a in (r, g, b, mx, c))
        h = np.where(mx == r, (g - b) / c, np.where(mx == g, 2.0 + (b - r) / c, 4.0 + (r - g) / c))
        h = (60.0 * h) % 360.0
        s, v = c / mx, mx / 255.0
        for out, rs in zip(outs, range_sets):
            out[cand[_in_ranges(h, s, v, rs)]] = True
    return tuple(o.reshape(shape) for o in outs)


def hsv_mask(rgb, ranges: Sequence[HSVRange]) -> np.ndarray:
    """The mask of :func:`hsv_masks` for one set of HSV boxes."""
    return hsv_masks(rgb, ranges)[0]


# -------------------------------------------------------------------- registration


def check_frame(rgb, depth, K, T_world_cam, name: str = "view") -> tuple:
    """Validated ``(rgb uint8 (H, W, 3), depth float32 (H, W), K (3, 3), T (4, 4))``.

    Depth that is NaN, infinite or not positive means "no return" (the simulated D435
    writes 0): NaN and +inf become 0, and no stage makes a point of depth <= 0.
    """
    rgb, depth = np.asarray(rgb), np.asarray(depth)
    K, T = np.asarray(K, np.float64), np.asarray(T_world_cam, np.float64)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise PerceptionError(f"{name}: rgb must be an (H, W, 3) uint8 image, got {rgb.shape} {rgb.dtype}")
    if depth.shape != rgb.shape[:2]:
        raise PerceptionError(f"{name}: depth {depth.shape} does not match the rgb image {rgb.shape[:2]}")
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise PerceptionError(f"{name}: intrinsics K must be a finite (3, 3) pinhole matrix, got {K.tolist()}")
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise PerceptionError(f"{name}: extrinsics T_world_cam must be a finite (4, 4) matrix")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
        raise PerceptionError(f"{name}: T_world_cam[:3, :3] is not a rotation")
    depth = depth.astype(np.float32, copy=False)
    # one pass finds NaN and +inf (both fail ``< inf``); negative depth is dropped by
    # every later ``depth > 0`` test, and is zeroed here too only when a copy is made
    finite = depth < np.inf
    if not finite.all():
        depth = np.where(finite & (depth > 0), depth, np.float32(0))
    return rgb, depth, K, T


def backproject_pixels(depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, mask=None):
    """World points ``(M, 3)`` of the pixels with depth (and ``mask``), and their flat indices.

    ``p_world = R · z·K⁻¹[u, v, 1] + t`` (OpenCV convention, metric z-depth), in float64.
    """
    valid = depth > 0
    if mask is not None:
        valid &= mask
    idx = np.flatnonzero(valid)
    h, w = depth.shape
    z = depth.ravel()[idx].astype(np.float64)
    v, u = np.divmod(idx, w)
    xs = (np.arange(w) - K[0, 2]) / K[0, 0]  # normalised image coordinates per column / row
    ys = (np.arange(h) - K[1, 2]) / K[1, 1]
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    # p = R @ (z * [x, y, 1]) + t, one column of R at a time
    a, b = xs[u], ys[v]
    pts = np.empty((len(idx), 3))
    for i in range(3):
        pts[:, i] = z * (R[i, 0] * a + R[i, 1] * b + R[i, 2]) + t[i]
    return pts, idx


class Registered(NamedTuple):
    """A multi-view cloud in the world frame: ``points (M, 3)``, ``colors (M, 3)`` uint8,
    ``view (M,)`` the camera each point came from, ``transforms (V, 4, 4)`` the
    camera-to-world poses used (extrinsics, ICP-refined where accepted)."""

    points: np.ndarray
    colors: np.ndarray
    view: np.ndarray
    transforms: np.ndarray


def register(
    views: Sequence[tuple],
    masks: Sequence[np.ndarray] | None = None,
    *,
    icp_max_distance: float = 0.0,
    icp_iterations: int = 20,
    icp_max_correction: float = 0.02,
    icp_voxel: float = 0.004,
) -> Registered:
    """Back-project every view into the world frame and merge them (multi-view registration).

    Args:
      views: ``(rgb, depth, K, T_world_cam)`` per camera, checked by :func:`check_frame`.
      masks: optional ``(H, W)`` bool per view: only those pixels become points.
      icp_max_distance: > 0 refines each view after the first by point-to-point ICP onto
        the views before it, with this correspondence distance (m); 0 trusts the extrinsics.
      icp_iterations: ICP iterations per view.
      icp_max_correction: a correction moving any point by more than this (m) is rejected
        (ICP on a thin structure seen from one side can slide along it).
      icp_voxel: ICP runs on clouds down-sampled to this voxel (m; 0: full resolution); its
        correction is applied to every point.
    """
    pts, cols, vid, Ts = [], [], [], []
    for i, (rgb, depth, K, T) in enumerate(views):
        m = None if masks is None else masks[i]
        p, idx = backproject_pixels(depth, K, T, m)
        pts.append(p)
        cols.append(rgb.reshape(-1, 3)[idx])
        vid.append(np.full(len(p), i, np.int16))
        Ts.append(np.array(T, np.float64))
    if icp_max_distance > 0:
        o3d = _o3d()
        reg = o3d.pipelines.registration
        thin = (lambda q: _pcd(q).voxel_down_sample(icp_voxel)) if icp_voxel > 0 else _pcd
        for i in range(1, len(pts)):
            target = np.concatenate(pts[:i])
            if len(pts[i]) < 10 or len(target) < 10:
                continue
            res = reg.registration_icp(
                thin(pts[i]),
                thin(target),
                icp_max_distance,
                np.eye(4),
                reg.TransformationEstimationPointToPoint(),
                reg.ICPConvergenceCriteria(max_iteration=int(icp_iterations)),
            )
            D = np.asarray(res.transformation)
            moved = pts[i] @ D[:3, :3].T + D[:3, 3]
            if res.fitness > 0 and np.max(np.linalg.norm(moved - pts[i], axis=1)) <= icp_max_correction:
                pts[i] = moved
                Ts[i] = D @ Ts[i]
    if not pts:
        raise PerceptionError("no camera views given")
    return Registered(np.concatenate(pts), np.concatenate(cols), np.concatenate(vid), np.stack(Ts))


# ----------------------------------------------------------------- point-cloud stages


def voxel_downsample(points, voxel_size: float) -> np.ndarray:
    """Voxel-grid down-sampling (VGD): the centroid of the points in each ``voxel_size`` cube."""
    p = check_points(points, "voxel down-sampling input")
    if not voxel_size > 0:
        raise PerceptionError(f"voxel size must be > 0, got {voxel_size}")
    return np.asarray(_pcd(p).voxel_down_sample(float(voxel_size)).points)


def remove_outliers(points, k: int, std_ratio: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Statistical outlier removal (SOR): drop points whose mean distance to their ``k``
    nearest neighbours exceeds the cloud's mean of it by ``std_ratio`` standard deviations.

    Returns ``(kept points, kept indices)``. Needs more than ``k`` points.
    """
    p = check_points(points, "outlier-removal input")
    if int(k) < 1:
        raise PerceptionError(f"SOR neighbours k must be >= 1, got {k}")
    if len(p) <= k:
        raise PerceptionError(f"outlier removal: {len(p)} points, more than k = {k} needed")
    _, idx = _pcd(p).remove_statistical_outlier(nb_neighbors=int(k), std_ratio=float(std_ratio))
    idx = np.asarray(idx, np.int64)
    return p[idx], idx


def estimate_normals(points, radius: float, max_nn: int = 30, viewpoints=None) -> np.ndarray:
    """Unit normals ``(M, 3)`` by PCA of each point's neighbourhood (<= ``max_nn`` within ``radius``).

    Each is flipped to face the one of ``viewpoints`` (C, 3) (the camera centres) it faces
    most squarely, so that ball pivoting sees a consistent orientation; without, +z.
    """
    o3d = _o3d()
    p = check_points(points, "normal-estimation input", min_points=3)
    pcd = _pcd(p)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=int(max_nn)))
    n = np.asarray(pcd.normals)
    if viewpoints is None:
        flip = n[:, 2] < 0
    else:
        c = np.asarray(viewpoints, np.float64).reshape(-1, 3)
        d = c[None, :, :] - p[:, None, :]
        d /= np.linalg.norm(d, axis=2, keepdims=True)
        cos = np.einsum("mcj,mj->mc", d, n)
        best = np.argmax(np.abs(cos), axis=1)
        flip = cos[np.arange(len(p)), best] < 0
    n[flip] *= -1
    return n


def mean_spacing(points) -> float:
    """Mean distance from each point to its nearest neighbour."""
    p = check_points(points, "spacing input", min_points=2)
    return float(np.mean(np.asarray(_pcd(p).compute_nearest_neighbor_distance())))


def ball_pivoting(points, normals, radii: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Surface reconstruction by ball pivoting (Open3D). Returns ``(vertices, triangles)``.

    Raises :class:`PerceptionError` with fewer than ``min 4`` points or when no ball of
    ``radii`` finds a triangle (points too sparse for the radii).
    """
    o3d = _o3d()
    p = check_points(points, "ball-pivoting input")
    if len(p) < 4:
        raise PerceptionError(f"ball pivoting: {len(p)} points, at least 4 needed")
    n = np.asarray(normals, np.float64)
    if n.shape != p.shape or not np.all(np.isfinite(n)):
        raise PerceptionError(f"ball pivoting: normals must be finite and shaped like the points {p.shape}")
    radii = [float(r) for r in radii]
    if not radii or min(radii) <= 0:
        raise PerceptionError(f"ball pivoting: radii must be positive, got {radii}")
    pcd = _pcd(p)
    pcd.normals = o3d.utility.Vector3dVector(n)
    mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(pcd, o3d.utility.DoubleVector(radii))
    tri = np.asarray(mesh.triangles, np.int64)
    if len(tri) == 0:
        raise PerceptionError(
            f"ball pivoting found no triangle on {len(p)} points with radii {[round(r, 4) for r in radii]} m "
            "(points too sparse or too few for these radii)"
        )
    return np.asarray(mesh.vertices), tri


def is_manifold(vertices, triangles) -> bool:
    """Edge-manifold (boundary edges allowed: every edge in one or two triangles) and
    vertex-manifold (every vertex's triangles form one fan)."""
    m = _mesh(*check_mesh(vertices, triangles))
    return bool(m.is_edge_manifold(allow_boundary_edges=True) and m.is_vertex_manifold())


def clean_mesh(vertices, triangles, max_rounds: int = 5, min_triangles: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Remove non-manifold edges and vertices (and degenerate, duplicated, unreferenced parts).

    Removing a vertex can leave a neighbour non-manifold, so it repeats, up to ``max_rounds``
    times; :class:`PerceptionError` if still non-manifold or under ``min_triangles`` left.
    """
    v, t = check_mesh(vertices, triangles)
    m = _mesh(v, t)
    n_in = len(t)
    m.remove_duplicated_triangles()
    m.remove_degenerate_triangles()
    # afterwards every edge has at most two triangles; removing vertices (and with
    # them triangles) below never adds a triangle to an edge, so this holds throughout
    m.remove_non_manifold_edges()
    for _ in range(int(max_rounds)):
        if len(m.triangles) < min_triangles:
            break
        bad = np.asarray(m.get_non_manifold_vertices())
        if len(bad) == 0:
            m.remove_unreferenced_vertices()
            return np.asarray(m.vertices), np.asarray(m.triangles, np.int64)
        m.remove_vertices_by_index(bad.tolist())
    if len(m.triangles) < min_triangles:
        raise PerceptionError(
            f"mesh cleanup left {len(m.triangles)} of {n_in} triangles: the reconstruction was "
            "non-manifold everywhere (e.g. triangles meeting only at vertices)"
        )
    raise PerceptionError(f"mesh still non-manifold after {max_rounds} cleanup rounds ({len(m.triangles)} triangles)")


# ------------------------------------------------------------------------- sampling


def _rng(seed) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def triangle_areas(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_triangles(vertices, triangles, n: int, seed=0) -> np.ndarray:
    """``n`` points uniformly distributed over the surface (area-weighted triangles,
    uniform barycentric coordinates)."""
    v, t = check_mesh(vertices, triangles)
    area = triangle_areas(v, t)
    total = float(area.sum())
    if len(t) == 0 or not total > 0:
        raise PerceptionError("cannot sample a mesh of zero area")
    rng = _rng(seed)
    tri = rng.choice(len(t), size=int(n), p=area / total)
    r1, r2 = rng.random(int(n)), rng.random(int(n))
    s = np.sqrt(r1)
    a, b, c = (v[t[tri, i]] for i in range(3))
    return (1 - s)[:, None] * a + (s * (1 - r2))[:, None] * b + (s * r2)[:, None] * c


def farthest_point_sampling(points, n: int, start: int = 0) -> np.ndarray:
    """Indices of ``n`` points of ``points`` chosen greedily farthest from those chosen
    before (from ``start``): an even spread whatever the input density."""
    p = check_points(points, "farthest-point input")
    n = int(n)
    if n > len(p):
        raise PerceptionError(f"farthest-point sampling: {n} wanted from {len(p)} points")
    idx = np.empty(n, np.int64)
    idx[0] = start
    d = np.sum((p - p[start]) ** 2, axis=1)
    for i in range(1, n):
        idx[i] = int(np.argmax(d))
        d = np.minimum(d, np.sum((p - p[idx[i]]) ** 2, axis=1))
    return idx


def sample_mesh(vertices, triangles, n: int, method: str = "poisson", oversample: int = 5, seed=0) -> np.ndarray:
    """``n`` particles on a mesh: the fixed-size, uniform resampling of GPS.

    ``"uniform"``: independent area-weighted samples (clumpy). ``"poisson"``: ``oversample ·
    n`` of them thinned to ``n`` by farthest-point sampling, an even spread like Open3D's
    ``sample_points_poisson_disk`` but seeded without touching global state.
    """
    n = int(n)
    if n < 1:
        raise PerceptionError(f"number of particles must be >= 1, got {n}")
    if method == "uniform":
        return sample_triangles(vertices, triangles, n, seed)
    if method != "poisson":
        raise PerceptionError(f"unknown sampling method {method!r} (want 'poisson' or 'uniform')")
    dense = sample_triangles(vertices, triangles, max(int(oversample), 1) * n, seed)
    return dense[farthest_point_sampling(dense, n)]


# -------------------------------------------------------------------------- handles


def two_clusters(points, iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Split ``points`` into two groups by 2-means, seeded with a farthest pair.

    Returns ``(centres (2, 3), labels (M,))``.
    """
    p = check_points(points, "handle points", min_points=2)
    a = p[np.argmax(np.sum((p - p.mean(0)) ** 2, axis=1))]
    b = p[np.argmax(np.sum((p - a) ** 2, axis=1))]
    centres = np.stack([a, b])
    labels = np.zeros(len(p), np.int64)
    for _ in range(int(iterations)):
        d = np.sum((p[:, None, :] - centres[None]) ** 2, axis=2)
        labels = np.argmin(d, axis=1)
        new = np.stack([p[labels == k].mean(0) if np.any(labels == k) else centres[k] for k in range(2)])
        if np.allclose(new, centres):
            break
        centres = new
    return centres, labels


def locate_handles(points, min_points: int = 5, min_separation: float = 0.05, reference=None) -> np.ndarray:
    """The two handle positions ``(2, 3)`` from the handle-coloured points.

    Each handle is the median of one of :func:`two_clusters` (robust to stray points),
    ordered as ``reference`` (2, 3) (e.g. the grippers) when given, else by decreasing x
    (arm 0 holds the +x handle at rest). :class:`PerceptionError` when a cluster has under
    ``min_points`` points or the two are closer than ``min_separation`` (one handle seen).
    """
    p = check_points(points, "handle points")
    if len(p) < 2 * min_points:
        raise PerceptionError(f"handles: {len(p)} handle-coloured points, at least {2 * min_points} needed")
    _, labels = two_clusters(p)
    counts = np.bincount(labels, minlength=2)
    if counts.min() < min_points:
        raise PerceptionError(f"handles: one handle has only {counts.min()} points (< {min_points}); is it occluded?")
    h = np.stack([np.median(p[labels == k], axis=0) for k in range(2)])
    if np.linalg.norm(h[0] - h[1]) < min_separation:
        raise PerceptionError(
            f"handles: the two handle clusters are {np.linalg.norm(h[0] - h[1]):.3f} m apart "
            f"(< {min_separation} m): only one handle is visible"
        )
    if reference is not None:
        ref = np.asarray(reference, np.float64)[:, :3]
        straight = np.linalg.norm(h - ref, axis=1).sum()
        swapped = np.linalg.norm(h[::-1] - ref, axis=1).sum()
        return h[::-1].copy() if swapped < straight else h
    return h if h[0, 0] >= h[1, 0] else h[::-1].copy()


def handle_arms(particles, handles, radius: float) -> np.ndarray:
    """Arm of each particle ``(N,)`` int8: ``k`` inside the open ball of ``radius`` around
    handle ``k`` (the nearer one if inside both), -1 for rim particles. The numpy twin
    of :func:`soijax.graph.particle_attributes`."""
    p = np.asarray(particles, np.float64)
    h = np.asarray(handles, np.float64)
    d = np.linalg.norm(p[:, None, :] - h[None, :, :], axis=2)
    arm = np.argmin(d, axis=1)
    return np.where(d[np.arange(len(p)), arm] < radius, arm, -1).astype(np.int8)


__all__ = [
    "HSVRange",
    "PerceptionError",
    "Registered",
    "backproject_pixels",
    "ball_pivoting",
    "check_frame",
    "check_mesh",
    "check_points",
    "clean_mesh",
    "estimate_normals",
    "farthest_point_sampling",
    "handle_arms",
    "hsv_mask",
    "hsv_masks",
    "is_manifold",
    "locate_handles",
    "mean_spacing",
    "register",
    "remove_outliers",
    "sample_mesh",
    "sample_triangles",
    "triangle_areas",
    "two_clusters",
    "voxel_downsample",
]
