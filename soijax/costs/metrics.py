"""Host-side (NumPy / SciPy) metrics between two particle sets, for evaluation and reports.

Inputs are validated ((n, d), finite, non-empty; the same n where a bijection is needed)
and computed in float64; results are Python floats. Not differentiable.
"""

from __future__ import annotations

import numpy as np
import scipy.optimize
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial
import scipy.spatial.distance

from soijax.costs.hybrid import ALPHA, BETA


def _check_cloud(a, name):
    """Validate one host-side point set: (n, d) finite, non-empty -> float64."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (n, d) array, got shape {a.shape}")
    if a.shape[0] == 0:
        raise ValueError(f"{name} is empty (shape {a.shape})")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    return a


def _check_pair(x, y, same_size):
    """Validate a pair of point sets; same_size for bijection-based metrics."""
    x = _check_cloud(x, "x")
    y = _check_cloud(y, "y")
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"x and y have different dimensions: {x.shape} vs {y.shape}")
    if same_size and x.shape[0] != y.shape[0]:
        raise ValueError(
            "exact EMD needs a bijection, so x and y must have the same number "
            f"of points; got {x.shape[0]} and {y.shape[0]}"
        )
    return x, y


def _reduce(values, reduction):
    if reduction == "mean":
        return float(np.mean(values))
    if reduction == "sum":
        return float(np.sum(values))
    raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")


def _assignment(x, y):
    """Validated inputs -> (lambda, Euclidean distance matrix)."""
    dist = scipy.spatial.distance.cdist(x, y)
    rows, cols = scipy.optimize.linear_sum_assignment(dist)
    lam = np.empty(x.shape[0], dtype=np.int64)
    lam[rows] = cols
    return lam, dist


def exact_assignment(x, y):
    """Optimal bijection of the exact EMD (Hungarian algorithm), (n, d), (n, d) -> (n,) int.

    ``x[i]`` is matched to ``y[lam[i]]``. Raises ValueError for different sizes, empty sets,
    a wrong rank or NaN/inf.
    """
    x, y = _check_pair(x, y, same_size=True)
    return _assignment(x, y)[0]


def exact_emd(x, y, reduction="mean"):
    """Exact EMD ``min_lambda sum_i |x_i - y_lambda(i)|`` over bijections (scipy's assignment).

    ``x``, ``y``: (n, d) arrays; ``reduction``: "mean" (per point) or "sum" (the paper's
    EMD). Raises ValueError as :func:`exact_assignment`.
    """
    x, y = _check_pair(x, y, same_size=True)
    lam, dist = _assignment(x, y)
    return _reduce(dist[np.arange(x.shape[0]), lam], reduction)


def _chamfer_mean_np(x, y, squared):
    d = scipy.spatial.distance.cdist(x, y, "sqeuclidean" if squared else "euclidean")
    return 0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean())


def hybrid_metric(x, y, alpha=ALPHA, beta=BETA):
    """Reporting metric ``alpha * chamfer_mean(squared=False) + beta * exact_emd(mean)``, metres.

    Both terms are per-point Euclidean lengths, so the result is a length: the reports'
    "hybrid distance in cm" is this times 100. ``x``, ``y``: (n, d) arrays (the same n).
    """
    x, y = _check_pair(x, y, same_size=True)
    return float(alpha * _chamfer_mean_np(x, y, squared=False) + beta * exact_emd(x, y, "mean"))


def geodesic_distance(x, y, k=8):
    """Geodesic distance ``GD = mean_i g(x_i, y_lambda(i))`` between sets on one kind of surface.

    ``g`` is the shortest-path length (Dijkstra) in the symmetrised k-nearest-neighbour
    graph of ``X u Y`` (Euclidean edge lengths), ``lambda`` the exact EMD's bijection; a
    pair in different components counts its Euclidean distance. Every path is at least its
    straight segment, so GD >= the exact per-point EMD.

    ``x``, ``y``: (n, d) arrays; ``k`` >= 1 neighbours per point (clipped to 2n - 1). A float.
    """
    x, y = _check_pair(x, y, same_size=True)
    if int(k) < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    n = x.shape[0]
    lam, dist = _assignment(x, y)
    euclid = dist[np.arange(n), lam]

    pts = np.concatenate([x, y], axis=0)
    kk = min(int(k), 2 * n - 1)
    # k + 1 because each point's nearest neighbour is itself.
    d_nn, i_nn = scipy.spatial.cKDTree(pts).query(pts, k=kk + 1)
    rows = np.repeat(np.arange(2 * n), kk)
    cols = i_nn[:, 1:].reshape(-1)
    w = d_nn[:, 1:].reshape(-1)
    # Duplicate particles give zero-length edges.  csgraph keeps explicitly
    # stored zeros as edges, but sparse arithmetic (e.g. G.maximum(G.T))
    # prunes them, so the kNN graph is passed as built and symmetrised by
    # directed=False (an edge is usable both ways if either end chose it).
    graph = scipy.sparse.csr_matrix((w, (rows, cols)), shape=(2 * n, 2 * n))
    geo = scipy.sparse.csgraph.dijkstra(graph, directed=False, indices=np.arange(n))
    g = geo[np.arange(n), n + lam]
    g = np.where(np.isfinite(g), g, euclid)
    # Dijkstra sums can undershoot the straight segment by rounding only.
    return float(np.mean(np.maximum(g, euclid)))
