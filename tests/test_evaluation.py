"""soijax.models.evaluation against independent references, on tiny inputs.

References: brute-force numpy Chamfer, scipy's ``linear_sum_assignment`` and a search
over every permutation for the EMD, Floyd–Warshall on the k-nearest-neighbour graph for
GD, windows and predictions built by hand with numpy loops; and the committed study
results (``experiments/results/dynamics/``), whose windows and tables these functions
must reproduce.
"""

import itertools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from soijax.data import split_episodes
from soijax.models import DynState, ModelConfig, init_params, rollout
from soijax.models import evaluation as ev

RESULTS = Path(__file__).resolve().parent.parent / "experiments" / "results" / "dynamics"


def _pairwise(x, y):
    return np.sqrt(((x[:, None, :] - y[None, :, :]) ** 2).sum(-1))


def _chamfer_ref(x, y):
    d = _pairwise(x, y)
    return 0.5 * (np.mean([min(row) for row in d]) + np.mean([min(col) for col in d.T]))


def _emd_ref(x, y):
    d = _pairwise(x, y)
    return min(np.mean([d[i, p[i]] for i in range(len(x))]) for p in itertools.permutations(range(len(y))))


def _gd_ref(x, y, k=8):
    """GD as documented: the union's symmetrised kNN graph, all shortest paths, the EMD matching."""
    pts = np.concatenate([x, y])
    m = len(pts)
    d = _pairwise(pts, pts)
    g = np.full((m, m), np.inf)
    np.fill_diagonal(g, 0.0)
    for i in range(m):
        for j in np.argsort(d[i], kind="stable")[1 : min(k, m - 1) + 1]:
            g[i, j] = g[j, i] = d[i, j]
    for via in range(m):  # Floyd–Warshall
        g = np.minimum(g, g[:, via : via + 1] + g[via : via + 1, :])
    rows, cols = linear_sum_assignment(_pairwise(x, y))
    n = len(x)
    return np.mean([g[i, n + j] if np.isfinite(g[i, n + j]) else d[i, n + j] for i, j in zip(rows, cols)])


def _loops(rng, n_episodes, n_frames, n, scale=0.01):
    """(E, F, n, 3) noisy circles drifting a little from frame to frame (distinct points)."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([0.15 * np.cos(t), 0.15 * np.sin(t), 0.5 + 0 * t], -1)
    drift = np.cumsum(scale * rng.normal(size=(n_episodes, n_frames, 1, 3)), axis=1)
    return (ring + drift + 0.002 * rng.normal(size=(n_episodes, n_frames, n, 3))).astype(np.float32)


def test_metrics_match_brute_force():
    rng = np.random.default_rng(0)
    for n in (3, 5, 6):
        x, y = rng.normal(size=(n, 3)) * 0.05, rng.normal(size=(n, 3)) * 0.05
        cd, emd, gd = ev.metrics_cm(x.astype(np.float32), y.astype(np.float32))
        assert cd == pytest.approx(100 * _chamfer_ref(x, y), rel=1e-5)
        assert emd == pytest.approx(100 * _emd_ref(x, y), rel=1e-5)
        # scipy's assignment and the permutation search agree: the EMD reference is the optimum
        r, c = linear_sum_assignment(_pairwise(x, y))
        assert _emd_ref(x, y) == pytest.approx(_pairwise(x, y)[r, c].mean())
        assert gd == pytest.approx(100 * _gd_ref(x, y), rel=1e-5)
        assert gd >= emd - 1e-9


def test_metrics_of_identical_sets_are_zero():
    x = np.random.default_rng(1).normal(size=(6, 3)).astype(np.float32)
    assert ev.metrics_cm(x, x) == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)


def test_test_windows_are_test_episodes_with_a_whole_horizon():
    n_ep, n_frames, horizon, split = 12, 8, 3, (0.5, 0.25, 0.25)
    pairs = ev.sample_test_windows(n_ep, n_frames, horizon, split, 4, 10**6, np.random.default_rng(0))
    test = split_episodes(n_ep, split, 4)[2]
    every = {(e, t) for e in test for t in range(n_frames - horizon)}
    assert pairs.shape == (len(every), 2) and set(map(tuple, pairs.tolist())) == every
    few = ev.sample_test_windows(n_ep, n_frames, horizon, split, 4, 5, np.random.default_rng(0))
    assert len(few) == 5 and len(set(map(tuple, few.tolist()))) == 5 and set(map(tuple, few.tolist())) <= every
    with pytest.raises(ValueError, match="no test window"):
        ev.sample_test_windows(n_ep, n_frames, n_frames, split, 4, 5, np.random.default_rng(0))


def test_predictions_see_the_windows_history_grippers_and_actions():
    """A linear "model": the oldest history frame, moved by the running sum of the actions'
    (dx, dy, dz), plus the grippers' mean x; checked against windows built by hand."""
    rng = np.random.default_rng(2)
    E, F, n, h, T = 3, 6, 4, 3, 2
    particles = rng.normal(size=(E, F, n, 3)).astype(np.float32)
    grippers = rng.normal(size=(E, F, 2, 4)).astype(np.float32)
    actions = rng.normal(size=(E, F - 1, 8)).astype(np.float32)

    def linear(state, acts):
        moved = jnp.cumsum(acts[:, :3], axis=0)[:, None, :]
        return state.particles[0][None] + moved + jnp.mean(state.grippers[:, 0])

    pairs = np.array([[0, 0], [1, 1], [2, 3], [1, 3]])  # t = 0, 1: history before the first frame
    pred = ev.predict_windows(linear, h, particles, grippers, actions, pairs, T)
    assert pred.shape == (len(pairs), T, n, 3)
    for i, (e, t) in enumerate(pairs):
        oldest = particles[e, max(t - h + 1, 0)]
        for k in range(T):
            want = oldest + actions[e, t : t + k + 1, :3].sum(0) + grippers[e, t, :, 0].mean()
            np.testing.assert_allclose(pred[i, k], want, rtol=1e-5, atol=1e-5)


def test_a_model_is_scored_on_its_own_rollouts():
    rng = np.random.default_rng(3)
    E, F, n, T = 3, 5, 16, 2
    particles = _loops(rng, E, F, n)
    grippers = np.zeros((E, F, 2, 4), np.float32)
    grippers[..., 0, :3], grippers[..., 1, :3] = particles[:, :, 0], particles[:, :, n // 2]
    actions = (0.005 * rng.normal(size=(E, F - 1, 8))).astype(np.float32)
    cfg = ModelConfig(hidden=8, propagation_steps=1)
    params = init_params(cfg, jax.random.PRNGKey(0), n)
    pairs = np.array([[0, 0], [2, 2]])
    m = ev.evaluate_model(cfg, params, particles, grippers, actions, pairs, T)
    assert m.shape == (2, T, 3)
    for i, (e, t) in enumerate(pairs):
        state = DynState(particles[e, t : t + 1], grippers[e, t])
        pred = np.asarray(rollout(cfg, params, state, actions[e, t : t + T])[1])
        for k in range(T):
            np.testing.assert_allclose(m[i, k], ev.metrics_cm(pred[k], particles[e, t + 1 + k]), rtol=1e-4, atol=1e-5)


def test_the_no_motion_reference_and_a_perfect_prediction():
    rng = np.random.default_rng(4)
    particles = _loops(rng, 2, 5, 6)
    pairs = np.array([[0, 1], [1, 0]])
    ref = ev.evaluate_model(ModelConfig(), None, particles, None, None, pairs, 3)
    for i, (e, t) in enumerate(pairs):
        for k in range(3):
            x, y = particles[e, t], particles[e, t + 1 + k]
            assert ref[i, k] == pytest.approx(
                (100 * _chamfer_ref(x, y), 100 * _emd_ref(x, y), 100 * _gd_ref(x, y)), rel=1e-5
            )
    future = np.stack([particles[e, t + 1 : t + 4] for e, t in pairs])
    np.testing.assert_allclose(ev.score_windows(future, particles, pairs), 0.0, atol=1e-6)


def test_summary_and_table_by_hand():
    m = np.arange(2 * 3 * 3, dtype=float).reshape(2, 3, 3)  # (W, T, 3)
    s = ev.summarize_metrics(m)
    np.testing.assert_allclose(s.one_step_mean, [4.5, 5.5, 6.5])
    np.testing.assert_allclose(s.one_step_std, [4.5, 4.5, 4.5])
    np.testing.assert_allclose(s.horizon_mean, [7.5, 8.5, 9.5])
    np.testing.assert_allclose(ev.horizon_curves(m), [[4.5, 5.5, 6.5], [7.5, 8.5, 9.5], [10.5, 11.5, 12.5]])
    text = ev.metrics_table("loss", {"A": {"metrics": m.tolist(), "best_epoch": 7}}, 2)
    assert (
        "| A | 4.500 ± 4.500 | 5.500 ± 4.500 | 6.500 ± 4.500 | 7.500 ± 4.500 | 8.500 ± 4.500 | 9.500 ± 4.500 | 7 |"
        in text
    )
    assert text.startswith("| loss variant | CD (cm) one step |") and text.endswith("over 2 test windows.\n")


@pytest.mark.parametrize("study", ["loss", "history"])
def test_committed_studies_are_reproduced(study):
    """The committed study's windows are what ``sample_test_windows`` draws from its arguments,
    and its table is what ``metrics_table`` makes of its numbers."""
    d = json.loads((RESULTS / f"{study}.json").read_text())
    a = d["args"]
    pairs = ev.sample_test_windows(
        a["episodes"],
        a["actions"] + 1,
        a["horizon"],
        (0.7, 0.15, 0.15),
        a["seed"],
        a["windows"],
        np.random.default_rng(a["seed"]),
    )
    assert pairs.tolist() == d["windows"]
    assert ev.metrics_table(study, d["results"], len(pairs)) in (RESULTS / f"{study}.md").read_text()


def test_horizon_figure_is_written(tmp_path):
    m = np.abs(np.random.default_rng(5).normal(size=(4, 3, 3)))
    path = tmp_path / "h.png"
    ev.horizon_png({"a": {"metrics": m}, "b": {"metrics": m + 1}}, path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
