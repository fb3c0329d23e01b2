"""Tests for soijax.graph against brute-force float64 NumPy references.

Every check compares the library's (float32, jitted) graph with an independent
reference computed here: all pairwise distances, sorted, thresholded. Point sets
are drawn so that no pairwise distance lies within a small margin of the radius,
so float32 rounding can't flip an edge and the comparisons can be exact.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from soijax import graph

N = 48
RADIUS = 0.04
HANDLE_R = 0.03
MARGIN = 1e-4  # no pairwise distance within this of RADIUS


@functools.partial(jax.jit, static_argnames=("radius", "max_neighbors"))
def _graph_jit(points, attrs, radius, max_neighbors):
    return graph.radius_graph(points, attrs, radius, max_neighbors)


_attrs_jit = jax.jit(graph.particle_attributes, static_argnames="radius")


def _pairwise(p):
    p = np.asarray(p, np.float64)
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return d


def _well_separated(seed, n, scale, radius=RADIUS, center=None):
    """Uniform points in a cube of side ``scale`` with no distance near ``radius``."""
    rng = np.random.default_rng(seed)
    for _ in range(1000):
        p = rng.uniform(0, scale, (n, 3))
        if center is not None:
            p = p - scale / 2 + center
        p = p.astype(np.float32)
        d = _pairwise(p)
        if np.all(np.abs(d - radius) > MARGIN) and len(np.unique(np.round(d[np.isfinite(d)], 9))) == n * (n - 1) // 2:
            return p  # also: all distances distinct, so "the k nearest" is unique
    raise RuntimeError("could not draw a well-separated point set")


def _handle_flags_ref(points, handles, r):
    """Reference attributes: (n,) 0 rim, 1 handle 0, 2 handle 1 (open balls, nearer wins)."""
    d = np.linalg.norm(np.asarray(points, np.float64)[:, None] - np.asarray(handles, np.float64)[None], axis=-1)
    out = np.zeros(len(points), int)
    for i, (d0, d1) in enumerate(d):
        in0, in1 = d0 < r, d1 < r
        if in0 and in1:
            out[i] = 1 if d0 <= d1 else 2
        elif in0:
            out[i] = 1
        elif in1:
            out[i] = 2
    return out


def _rim_attrs(n):
    return jnp.asarray(np.tile([1.0, 0.0, 0.0], (n, 1)), jnp.float32)


@pytest.fixture(scope="module")
def sparse_points():
    # density chosen so a particle has a handful of neighbours within 4 cm (max ~10)
    return _well_separated(0, N, 0.15)


# ---------------------------------------------------------------------------
# radius_graph vs brute force
# ---------------------------------------------------------------------------


def _check_against_reference(p, g, k, radius=RADIUS):
    """Nearest-first, masked-prefix slots holding exactly the min(count, k) nearest in range."""
    d = _pairwise(p)
    senders, mask = np.asarray(g.senders), np.asarray(g.mask)
    assert senders.shape == (len(p), k) and mask.shape == (len(p), k)
    assert mask.dtype == bool
    total = 0
    for i in range(len(p)):
        in_range = np.flatnonzero(d[i] < radius)
        nearest = in_range[np.argsort(d[i, in_range])]
        m = min(len(nearest), k)
        total += m
        # the mask is a prefix: m real slots, then padding
        np.testing.assert_array_equal(mask[i], np.arange(k) < m, err_msg=f"receiver {i}")
        # the real slots are the m nearest in-range neighbours, nearest first
        np.testing.assert_array_equal(senders[i, :m], nearest[:m], err_msg=f"receiver {i}")
        assert i not in senders[i, :m], "self loop"
        assert np.all(d[i, senders[i, :m]] < radius), "an edge longer than the radius"
    assert int(g.n_edges) == total
    return total


@pytest.mark.parametrize("k", [12, 20])
def test_radius_graph_matches_brute_force_with_enough_capacity(sparse_points, k):
    p = sparse_points
    d = _pairwise(p)
    counts = np.sum(d < RADIUS, axis=1)
    assert counts.max() <= k and counts.min() >= 0 and counts.sum() > 2 * N  # a non-trivial graph
    g = _graph_jit(jnp.asarray(p), _rim_attrs(N), RADIUS, k)
    total = _check_against_reference(p, g, k)
    assert not bool(g.overflow)
    # every pair closer than the radius is an edge, in both directions (symmetric)
    edges = {(i, int(s)) for i in range(N) for s, m in zip(np.asarray(g.senders)[i], np.asarray(g.mask)[i]) if m}
    ref = {(i, j) for i in range(N) for j in range(N) if d[i, j] < RADIUS}
    assert edges == ref and total == len(ref)
    assert all((j, i) in edges for i, j in edges)


def test_overflow_flag_and_kept_edges_on_dense_cluster():
    # a tight cluster of 10 particles (all mutually within ~1 cm) among sparse ones
    rng = np.random.default_rng(1)
    for _ in range(1000):
        sparse = rng.uniform(0, 0.4, (30, 3))
        cluster = np.array([0.2, 0.2, 0.2]) + rng.uniform(-0.005, 0.005, (10, 3))
        p = np.concatenate([sparse, cluster]).astype(np.float32)
        d = _pairwise(p)
        if np.all(np.abs(d - RADIUS) > MARGIN) and len(np.unique(np.round(d[np.isfinite(d)], 9))) == 40 * 39 // 2:
            break
    else:
        raise RuntimeError("could not draw a well-separated point set")
    counts = np.sum(d < RADIUS, axis=1)
    k = 4
    assert counts.max() >= 9 > k  # cluster members see each other
    g = _graph_jit(jnp.asarray(p), _rim_attrs(len(p)), RADIUS, k)
    assert bool(g.overflow)
    total = _check_against_reference(p, g, k)  # the k nearest are the ones kept
    assert total == int(np.minimum(counts, k).sum()) < int(counts.sum())
    # the same points with capacity for every neighbour: no overflow, all edges kept
    k_big = int(counts.max())
    g_big = _graph_jit(jnp.asarray(p), _rim_attrs(len(p)), RADIUS, k_big)
    assert not bool(g_big.overflow)
    assert int(g_big.n_edges) == int(counts.sum())
    # exactly at capacity is not an overflow; one slot less is
    g_tight = _graph_jit(jnp.asarray(p), _rim_attrs(len(p)), RADIUS, k_big - 1)
    assert bool(g_tight.overflow)


def test_overflow_false_when_sparse_and_capacity_small():
    # particles on a line 3 cm apart: 2 neighbours each in a 4 cm radius (ends: 1)
    p = np.zeros((10, 3), np.float32)
    p[:, 0] = 0.03 * np.arange(10)
    g = _graph_jit(jnp.asarray(p), _rim_attrs(10), RADIUS, 2)
    assert not bool(g.overflow)
    assert int(g.n_edges) == 18
    _check_against_reference(p, g, 2)
    g1 = _graph_jit(jnp.asarray(p), _rim_attrs(10), RADIUS, 1)
    assert bool(g1.overflow)
    assert int(g1.n_edges) == 10


def test_fewer_particles_than_slots_pads_masked_slots():
    p = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.02, 0], [0.5, 0, 0], [0.5, 0.035, 0]], np.float32)
    k = 8
    attrs = jnp.asarray(np.eye(3)[[1, 0, 2, 0, 1]], jnp.float32)
    g = _graph_jit(jnp.asarray(p), attrs, RADIUS, k)
    assert g.senders.shape == (5, k) and g.mask.shape == (5, k) and g.edge_type.shape == (5, k, 3)
    assert not bool(g.overflow)
    _check_against_reference(p, g, k)
    assert int(g.n_edges) == 8  # 0-1, 0-2, 1-2 and 3-4, both ways
    # masked slots carry no edge type
    np.testing.assert_array_equal(np.asarray(g.edge_type)[~np.asarray(g.mask)], 0.0)


def test_isolated_particles_have_no_edges():
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    g = _graph_jit(jnp.asarray(p), _rim_attrs(4), RADIUS, 3)
    assert int(g.n_edges) == 0 and not bool(g.overflow)
    assert not np.any(np.asarray(g.mask))


# ---------------------------------------------------------------------------
# edge types
# ---------------------------------------------------------------------------


def test_edge_types_against_particle_attributes(sparse_points):
    p = sparse_points
    # handles on two particles of the set, so a few handle particles surround each
    handles = np.stack([p[3], p[17]]).astype(np.float32)
    attrs = _attrs_jit(jnp.asarray(p), jnp.asarray(handles), radius=HANDLE_R)
    flags = _handle_flags_ref(p, handles, HANDLE_R)
    np.testing.assert_array_equal(np.asarray(attrs), np.eye(3)[flags])
    is_handle = flags > 0
    assert 2 <= is_handle.sum() < N - 5

    g = _graph_jit(jnp.asarray(p), attrs, RADIUS, 20)
    senders, mask, et = np.asarray(g.senders), np.asarray(g.mask), np.asarray(g.edge_type)
    assert et.shape == (N, 20, graph.N_EDGE_TYPES)
    seen = np.zeros(3, int)
    for i in range(N):
        for s in range(20):
            if not mask[i, s]:
                np.testing.assert_array_equal(et[i, s], 0.0)
                continue
            j = senders[i, s]
            if is_handle[i] and is_handle[j]:
                want = graph.EDGE_HANDLE_HANDLE
            elif is_handle[i] or is_handle[j]:
                want = graph.EDGE_HANDLE_RIM
            else:
                want = graph.EDGE_RIM_RIM
            np.testing.assert_array_equal(et[i, s], np.eye(3)[want], err_msg=f"edge {j}->{i}")
            seen[want] += 1
    assert np.all(seen > 0), f"test data should exercise every edge type, saw {seen}"
    # one-hot per real edge
    np.testing.assert_array_equal(et.sum(-1), mask.astype(et.dtype))


def test_edge_type_handle_particles_of_either_arm_count_as_handles():
    # 0: handle of arm 0, 1: handle of arm 1, 2: rim; all mutually within the radius
    p = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.015, 0]], np.float32)
    attrs = jnp.asarray(np.eye(3)[[1, 2, 0]], jnp.float32)
    g = _graph_jit(jnp.asarray(p), attrs, RADIUS, 2)
    types = {}
    for i in range(3):
        for s in range(2):
            assert bool(g.mask[i, s])
            types[(int(g.senders[i, s]), i)] = int(np.argmax(np.asarray(g.edge_type[i, s])))
    assert types[(0, 1)] == types[(1, 0)] == graph.EDGE_HANDLE_HANDLE
    assert types[(0, 2)] == types[(2, 0)] == graph.EDGE_HANDLE_RIM
    assert types[(1, 2)] == types[(2, 1)] == graph.EDGE_HANDLE_RIM


# ---------------------------------------------------------------------------
# particle_attributes
# ---------------------------------------------------------------------------


def test_particle_attributes_random_against_reference():
    rng = np.random.default_rng(3)
    for _ in range(100):
        p = rng.uniform(-0.05, 0.05, (N, 3)).astype(np.float32)
        handles = rng.uniform(-0.02, 0.02, (2, 3)).astype(np.float32)
        dd = np.linalg.norm(p[:, None].astype(np.float64) - handles[None], axis=-1)
        # no distance at the ball boundary, no ties between the handles
        if np.all(np.abs(dd - HANDLE_R) > 1e-5) and np.all(np.abs(dd[:, 0] - dd[:, 1]) > 1e-5):
            break
    flags = _handle_flags_ref(p, handles, HANDLE_R)
    assert {0, 1, 2} <= set(flags.tolist())
    # some particles are inside both balls, so "the nearer wins" is exercised
    both = np.all(dd < HANDLE_R, axis=1)
    assert both.sum() > 0
    a = _attrs_jit(jnp.asarray(p), jnp.asarray(handles), radius=HANDLE_R)
    np.testing.assert_array_equal(np.asarray(a), np.eye(3)[flags])
    assert a.dtype == jnp.float32


def test_particle_attributes_open_ball_boundary():
    # distances exactly representable in float32: 0.3125 = 5/16 on-axis and off-axis (3-4-5)
    r = 0.3125
    handles = np.array([[0, 0, 0], [10, 10, 10]], np.float32)
    p = np.array(
        [
            [r, 0, 0],  # exactly r: NOT a handle (open ball)
            [0, 0, -r],  # exactly r
            [0.1875, 0.25, 0],  # exactly r off-axis
            [np.nextafter(np.float32(r), np.float32(0)), 0, 0],  # just inside
            [0.3, 0, 0],  # inside
            [0.32, 0, 0],  # outside
        ],
        np.float32,
    )
    d = np.asarray(jnp.linalg.norm(jnp.asarray(p) - jnp.asarray(handles[0]), axis=-1))
    assert np.all(d[:3] == np.float32(r))  # the premise of the test
    a = np.asarray(_attrs_jit(jnp.asarray(p), jnp.asarray(handles), radius=r))
    np.testing.assert_array_equal(a, np.eye(3)[[0, 0, 0, 1, 1, 0]])

    # the paper's r = 3 cm, point exactly 3 cm (float32) from the handle
    p3 = np.array([[0.03, 0, 0], [0, 0.029, 0]], np.float32)
    a3 = np.asarray(_attrs_jit(jnp.asarray(p3), jnp.zeros((2, 3), jnp.float32), radius=0.03))
    np.testing.assert_array_equal(a3, np.eye(3)[[0, 1]])


def test_particle_attributes_nearer_handle_wins():
    r = 0.03
    handles = np.array([[0, 0, 0], [0.04, 0, 0]], np.float32)  # overlapping balls on 1..3 cm
    p = np.array(
        [
            [0.015, 0, 0],  # both balls, nearer handle 0
            [0.025, 0, 0],  # both balls, nearer handle 1
            [0.019, 0.01, 0],  # both, nearer 0
            [0.021, -0.01, 0.005],  # both, nearer 1
            [-0.01, 0, 0],  # only ball 0
            [0.06, 0, 0],  # only ball 1
            [0.02, 0.05, 0],  # neither
        ],
        np.float32,
    )
    flags = _handle_flags_ref(p, handles, r)
    np.testing.assert_array_equal(flags, [1, 2, 1, 2, 1, 2, 0])
    a = np.asarray(_attrs_jit(jnp.asarray(p), jnp.asarray(handles), radius=r))
    np.testing.assert_array_equal(a, np.eye(3)[flags])
    # swapping the handles swaps the arms
    a_sw = np.asarray(_attrs_jit(jnp.asarray(p), jnp.asarray(handles[::-1].copy()), radius=r))
    np.testing.assert_array_equal(a_sw, np.eye(3)[[2, 1, 2, 1, 2, 1, 0]])


# ---------------------------------------------------------------------------
# jit and static shapes
# ---------------------------------------------------------------------------


def test_jit_equals_eager_and_shapes_are_static(sparse_points):
    p = jnp.asarray(sparse_points)
    handles = jnp.stack([p[3], p[17]])
    attrs_eager = graph.particle_attributes(p, handles, HANDLE_R)
    attrs_j = _attrs_jit(p, handles, radius=HANDLE_R)
    np.testing.assert_array_equal(np.asarray(attrs_eager), np.asarray(attrs_j))
    g_eager = graph.radius_graph(p, attrs_eager, RADIUS, 12)
    g_j = _graph_jit(p, attrs_j, RADIUS, 12)
    for name, a, b in zip(graph.Graph._fields, g_eager, g_j):
        assert a.shape == b.shape and a.dtype == b.dtype, name
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)

    # one compiled function, different data: the shapes don't depend on the graph
    @jax.jit
    def f(points):
        a = graph.particle_attributes(points, handles, HANDLE_R)
        return graph.radius_graph(points, a, RADIUS, 12)

    shapes = None
    for scale in (0.05, 0.15, 1.0):  # dense (overflowing), medium, nearly empty
        pts = jnp.asarray(np.random.default_rng(7).uniform(0, scale, (N, 3)), jnp.float32)
        g = f(pts)
        s = [x.shape for x in g]
        assert shapes is None or s == shapes
        shapes = s
        ref_count = np.sum(_pairwise(np.asarray(pts)) < RADIUS, axis=1)
        assert bool(g.overflow) == bool(ref_count.max() > 12)
        assert int(g.n_edges) == int(np.minimum(ref_count, 12).sum())
    assert f._cache_size() == 1
