"""The keypoint graph baseline: invariances, its action gradient, fitting, planning and its model file."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from soijax import constraints as cons
from soijax import costs
from soijax.costs import CostConfig
from soijax.data import load_dataset
from soijax.models import FITTING, PlanningModel, load_model
from soijax.models.gdoom import GDOOMConfig, KeypointGraph, KeypointState, fit_dataset
from soijax.models.gnn import DynState
from soijax.planning import PlannerConfig, plan
from soijax.sim.objects import preset

N = 16
CONFIG = GDOOMConfig(keypoints=8, hidden=16, message_steps=2, history=2)
COST = CostConfig(sinkhorn_iterations=5)
FIT = dataclasses.replace(FITTING, epochs=4, batch_size=4, learning_rate=1e-2, eval_batch=8, cost=COST)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory, make_bag_dataset):
    return make_bag_dataset(tmp_path_factory.mktemp("gdoom") / "ds", 20, N)


@pytest.fixture(scope="module")
def frames(data_dir):
    return load_dataset(str(data_dir)).action_frames()


@pytest.fixture(scope="module")
def fitted(data_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("gdoom_model") / "bag-gdoom.msgpack"
    return out, fit_dataset(data_dir, out, CONFIG, FIT, progress=False)


MODEL = KeypointGraph(CONFIG, N)
PARAMS = MODEL.init_params(jax.random.PRNGKey(1))
step = jax.jit(MODEL.step)
state = jax.jit(MODEL.state)  # eager, its sort and eigh would dispatch op by op


def _obs(frames, e=0, t=2):
    particles, grippers, _ = frames
    return DynState(jnp.asarray(particles[e, t - 1 : t + 1]), jnp.asarray(grippers[e, t]))


def test_is_a_planning_model_and_validates():
    assert isinstance(MODEL, PlanningModel) and MODEL.kind == "gdoom"
    with pytest.raises(ValueError, match="GDOOMConfig.keypoints"):
        GDOOMConfig(keypoints=2)
    with pytest.raises(ValueError, match="GDOOMConfig.message_steps"):
        GDOOMConfig(message_steps=0)
    with pytest.raises(ValueError, match="GDOOMConfig.action_scale"):
        GDOOMConfig(action_scale=(0.02, 0.02, 0.0, 0.1))


def test_prediction_shifts_with_the_observation(frames):
    """Shifting particles and grippers by v shifts the predicted keypoints by v: no absolute position is a feature."""
    obs = _obs(frames)
    action = jnp.asarray(frames[2][0, 2])
    v = jnp.asarray([0.31, -0.17, 0.12], jnp.float32)
    moved = DynState(obs.particles + v, obs.grippers + jnp.concatenate([v, jnp.zeros(1)]))
    a = step(PARAMS, state(obs), action)
    b = step(PARAMS, state(moved), action)
    motion = a.current - state(obs).current
    assert float(jnp.abs(motion).max()) > 1e-3  # the network does move the keypoints
    np.testing.assert_allclose(np.asarray(b.current), np.asarray(a.current + v), atol=2e-5)
    np.testing.assert_allclose(np.asarray(b.grippers[:, :3]), np.asarray(a.grippers[:, :3] + v), atol=1e-6)


def test_keypoints_ignore_the_particles_order(frames):
    """The state (and so the prediction) of a permuted particle set is the original's."""
    obs = _obs(frames)
    perm = np.random.default_rng(0).permutation(N)
    shuffled = DynState(obs.particles[:, perm], obs.grippers)
    a, b = state(obs), state(shuffled)
    assert a.keypoints.shape == (2, CONFIG.keypoints, 3)
    np.testing.assert_allclose(np.asarray(b.keypoints), np.asarray(a.keypoints), atol=1e-6)
    # not trivially: the keypoints are distinct points spread around the loop
    kp = np.asarray(a.current)
    assert np.linalg.norm(kp[:, None] - kp[None], axis=-1)[~np.eye(CONFIG.keypoints, dtype=bool)].min() > 0.02
    action = jnp.asarray(frames[2][0, 2])
    np.testing.assert_allclose(
        np.asarray(step(PARAMS, b, action).current), np.asarray(step(PARAMS, a, action).current), atol=1e-6
    )


def test_action_gradient_matches_finite_differences(frames):
    obs = _obs(frames)
    w = np.random.default_rng(2).normal(size=(CONFIG.keypoints, 3))
    with jax.enable_x64(True):
        params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), PARAMS)
        s = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), state(obs))
        a0 = jnp.asarray(frames[2][0, 2], jnp.float64)
        wj = jnp.asarray(w)

        def scalar(a):
            nxt = MODEL.step(params, s, a)
            return jnp.sum(wj * nxt.current) + jnp.sum(nxt.grippers**2)

        f = jax.jit(jax.value_and_grad(scalar))  # one compile for the gradient and the differences
        g = np.asarray(f(a0)[1])
        h = 1e-6
        fd = np.array([(float(f(a0.at[i].add(h))[0]) - float(f(a0.at[i].add(-h))[0])) / (2 * h) for i in range(8)])
    assert g.dtype == np.float64 and np.abs(g).max() > 1e-2
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7)
    assert jnp.ones(1).dtype == jnp.float32  # x64 did not leak


def test_training_beats_the_initial_parameters_on_held_out_data(fitted):
    out, res = fitted
    assert res.test < res.initial["test"]
    assert res.best_epoch >= 1 and len(res.history) == FIT.epochs
    fm = load_model(out)
    assert fm.extra["test"] == pytest.approx(res.test) and fm.extra["best_epoch"] == res.best_epoch
    err = fm.extra["test_particles"]
    # resampled into particles, the prediction cannot beat the true next keypoints resampled the same way by much
    assert err["metric"] > 0.5 * err["metric_floor"] > 0 and np.isfinite(err["hybrid"])
    history = json.loads(out.with_suffix(".history.json").read_text())
    assert [h["epoch"] for h in history] == list(range(1, FIT.epochs + 1))


def test_planned_actions_are_feasible(frames, fitted):
    out, res = fitted
    particles, grippers, _ = frames
    bounds = preset("bag").bounds
    obs = _obs(frames)
    target = jnp.asarray(particles[0, -1])

    def stage_cost(s: KeypointState, target_kp):
        return costs.hybrid(MODEL.points(s), target_kp, COST)

    planner = PlannerConfig(horizon=2, samples=8, refine=1, lbfgs_steps=1, linesearch="none")
    r = jax.jit(
        lambda p, o, t, k: plan(
            lambda s, a: MODEL.step(p, s, a),
            stage_cost,
            MODEL.state(o),
            o.grippers,
            MODEL.target_points(t),
            k,
            planner,
            bounds,
        )
    )(res.params, obs, target, jax.random.PRNGKey(0))
    assert r.actions.shape == (2, 8) and np.isfinite(float(r.cost)) and float(r.cost) <= float(r.shooting_cost)
    assert cons.is_feasible(bounds, np.asarray(grippers[0, 2]), np.asarray(r.actions))
    assert float(np.abs(np.asarray(r.actions)).max()) > 1e-3  # it does move


def test_model_file_round_trip(fitted, frames):
    out, res = fitted
    fm = load_model(out)
    assert fm.model == MODEL and fm.cost == COST and fm.scene.object == "bag"
    assert fm.extra["fit_config"] == json.loads(json.dumps(dataclasses.asdict(FIT)))
    jax.tree.map(np.testing.assert_array_equal, fm.params, res.params)
    s = state(_obs(frames))
    a = jnp.asarray(frames[2][0, 2])
    np.testing.assert_array_equal(np.asarray(step(fm.params, s, a).current), np.asarray(step(res.params, s, a).current))
