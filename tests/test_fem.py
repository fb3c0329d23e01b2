"""The discrete elastic rod baseline: rest, rigid motions, closed-form strains, gradients,
equilibrium, fitting, planning and its model files."""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from soijax import constraints as cons
from soijax import costs
from soijax.costs import CostConfig
from soijax.data import load_dataset
from soijax.models import FITTING, KINDS, PlanningModel, fem, kind_class, load_model, rod, save_model
from soijax.models.fem import ElasticRod, FEMConfig, fit_dataset
from soijax.models.gnn import DynState
from soijax.planning import PlannerConfig, plan
from soijax.sim.objects import preset

N = 16
BAG = preset("bag")
CONFIG = FEMConfig.from_loop(BAG.loop, nodes=16)
MODEL = ElasticRod(CONFIG, N)
PARAMS = MODEL.init_params(jax.random.PRNGKey(0))
NO_GRAVITY = dict(PARAMS, log_weight=jnp.asarray(-40.0))  # a weight of 4e-18 N
COST = CostConfig(sinkhorn_iterations=10)
FIT = dataclasses.replace(FITTING, epochs=3, batch_size=4, learning_rate=0.2, eval_batch=8, cost=COST)
# a loop ten times too heavy for its stiffness: what the fit must correct
MISFIT = dataclasses.replace(CONFIG, weight=10 * CONFIG.weight)
ASSETS = Path(__file__).resolve().parents[1] / "soijax" / "assets" / "models"

state_of = jax.jit(MODEL.state)
step = jax.jit(MODEL.step)
residual = jax.jit(fem.equilibrium_residual)
predict = jax.jit(fem.predict)


@jax.jit
def energy(nodes, frames, rest):
    """Elastic energy (no pre-stress) of a rod against rest strains ``rest``."""
    return rod.elastic_energy(rod.rigidities(PARAMS), nodes, frames, rest)


@pytest.fixture(scope="module")
def data_dir(bag16_dir):
    assert N == 16
    return bag16_dir


@pytest.fixture(scope="module")
def frames(data_dir):
    return load_dataset(str(data_dir)).action_frames()


@pytest.fixture(scope="module")
def obs(frames):
    particles, grippers, _ = frames
    return DynState(jnp.asarray(particles[0, 1:2]), jnp.asarray(grippers[0, 1]))


@pytest.fixture(scope="module")
def rest(obs):
    return state_of(obs)


def test_is_a_planning_model_and_validates():
    assert isinstance(MODEL, PlanningModel) and MODEL.kind == "fem" and MODEL.history == 1
    assert kind_class("fem") is ElasticRod and KINDS["fem"] is ElasticRod
    with pytest.raises(ValueError, match="FEMConfig.newton_steps"):
        FEMConfig(newton_steps=0)
    with pytest.raises(ValueError, match="FEMConfig.bend_rigidity"):
        FEMConfig(bend_rigidity=-1.0)
    with pytest.raises(ValueError, match="FEMConfig.clamp_neighbors"):
        FEMConfig(nodes=8, clamp_neighbors=2)
    hem = FEMConfig.from_loop(preset("hem").loop)
    assert hem.bend_rigidity == pytest.approx(0.12 * 2 * 0.16 * np.sin(np.pi / 16))
    assert hem.weight == pytest.approx(0.12 * 9.81) and hem.twist_rigidity == hem.bend_rigidity
    bag = FEMConfig.from_loop(BAG.loop)  # the defaults are the bag's
    for name in ("stretch_rigidity", "bend_rigidity", "twist_rigidity", "weight"):
        assert getattr(bag, name) == pytest.approx(getattr(FEMConfig(), name), rel=1e-4), name


def test_strains_of_a_regular_polygon_and_a_twist_are_closed_form():
    """A regular m-gon in the xy plane, frames the in-plane normal: integrated curvature
    ``2 tan(π/m)`` about the normal, no twist; a straight pair of edges whose second frame
    is turned by α: twist α, no curvature."""
    m = 12
    phi = 2 * np.pi * np.arange(m) / m
    nodes = jnp.asarray(np.stack([0.2 * np.cos(phi), 0.2 * np.sin(phi), np.full(m, 0.5)], 1), jnp.float32)
    frames = jnp.cross(jnp.asarray([0.0, 0.0, 1.0]), rod.tangents(nodes))
    raw = rod.strains(rod.stencils(nodes, frames))
    np.testing.assert_allclose(raw[:, 0], 2 * 0.2 * np.sin(np.pi / m), rtol=1e-6)
    np.testing.assert_allclose(raw[:, 1], 2 * np.tan(np.pi / m), rtol=1e-5)
    np.testing.assert_allclose(raw[:, 2:], 0.0, atol=1e-6)
    col = lambda *v: jnp.asarray(v, jnp.float32)  # noqa: E731
    s = rod.stencil_strains(
        col(0.0, 0, 0), col(0.1, 0, 0), col(0.2, 0, 0), col(0.0, 1, 0), col(0.0, np.cos(0.3), np.sin(0.3))
    )
    np.testing.assert_allclose(s, [0.1, 0.0, 0.0, 0.3], atol=1e-6)


def test_closed_form_jacobian_matches_finite_differences(rest):
    """The stencil Jacobian against central differences of the strains, frames carried by
    their edges (float64)."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(4)
        nodes = jnp.asarray(rest.nodes, jnp.float64) + 0.003 * jnp.asarray(rng.normal(size=rest.nodes.shape))
        frames = rod.carry_frames(
            jnp.asarray(rod.tangents(rest.nodes), jnp.float64),
            rod.tangents(nodes),
            jnp.asarray(rest.frames, jnp.float64),
        )
        st = rod.stencils(nodes, frames)
        jac = np.asarray(jax.jit(rod.stencil_jacobian)(st))
        h = 1e-6
        unit = lambda v: v / jnp.linalg.norm(v, axis=0)  # noqa: E731
        turn = lambda d, t, a: jnp.cos(a) * d + jnp.sin(a) * jnp.cross(t, d, axis=0)  # noqa: E731

        @jax.jit
        def central(direction):
            def strains_at(direction):
                dx = direction[:9].reshape(3, 3)[:, :, None]
                xp, xc, xn = st.xp + dx[0], st.xc + dx[1], st.xn + dx[2]
                t0, t1, u0, u1 = unit(st.xc - st.xp), unit(st.xn - st.xc), unit(xc - xp), unit(xn - xc)
                d0 = rod.transport(t0, u0, turn(st.d0, t0, direction[9]))
                d1 = rod.transport(t1, u1, turn(st.d1, t1, direction[10]))
                return rod.stencil_strains(xp, xc, xn, d0, d1).T

            return (strains_at(direction) - strains_at(-direction)) / (2 * h)

        fd = np.asarray(jax.vmap(central)(h * jnp.eye(11, dtype=jnp.float64)))  # (11, m, 4)
        np.testing.assert_allclose(jac, np.transpose(fd, (1, 2, 0)), rtol=1e-5, atol=1e-5)
    assert jnp.ones(1).dtype == jnp.float32


def test_at_rest_stays_at_rest(rest):
    """Zero action: without gravity nothing moves; with it the pre-stress holds the observed shape."""
    zero = jnp.zeros(8)
    np.testing.assert_allclose(step(NO_GRAVITY, rest, zero).nodes, rest.nodes, atol=1e-6)
    np.testing.assert_allclose(step(PARAMS, rest, zero).nodes, rest.nodes, atol=2e-5)
    assert float(energy(rest.nodes, rest.frames, rest.rest_strain)) < 1e-12


def _rotation(axis, angle):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def test_rigid_gripper_motion_moves_the_loop_rigidly(rest):
    """Gravity off: a common translation, and a common turn about the grippers' midpoint,
    carry the loop and its frames rigidly, and its elastic energy (zero at rest) stays zero."""
    d = np.array([0.012, -0.008, 0.01])
    moved = step(NO_GRAVITY, rest, jnp.asarray(np.concatenate([d, [0.0], d, [0.0]]), jnp.float32))
    np.testing.assert_allclose(moved.nodes, rest.nodes + d, atol=2e-6)
    np.testing.assert_allclose(moved.frames, rest.frames, atol=2e-5)
    g = np.asarray(rest.grippers, np.float64)
    mid, ang = g[:, :3].mean(0), 0.2
    rz = _rotation([0, 0, 1], ang)
    act = np.concatenate([np.concatenate([mid + rz @ (g[k, :3] - mid) - g[k, :3], [ang]]) for k in range(2)])
    turned = step(NO_GRAVITY, rest, jnp.asarray(act, jnp.float32))
    np.testing.assert_allclose(turned.nodes, mid + (np.asarray(rest.nodes) - mid) @ rz.T, atol=2e-6)
    np.testing.assert_allclose(turned.frames, np.asarray(rest.frames) @ rz.T, atol=2e-5)
    assert float(energy(turned.nodes, turned.frames, rest.rest_strain)) < 1e-9


def test_elastic_energy_is_invariant_under_rigid_transforms(rest, frames):
    """A deformed rod (after a real action) keeps its energy when nodes and frames are
    rotated and translated together, for a rotation about a tilted axis."""
    _, _, actions = frames
    bent = step(PARAMS, rest, jnp.asarray(actions[0, 1]))
    e0 = float(energy(bent.nodes, bent.frames, rest.rest_strain))
    assert e0 > 1e-7  # deformed: the check below is not 0 == 0
    r = jnp.asarray(_rotation([0.3, -0.5, 0.8], 1.1), jnp.float32)
    e1 = float(energy(bent.nodes @ r.T + jnp.asarray([0.3, -0.1, 0.2]), bent.frames @ r.T, rest.rest_strain))
    assert e1 == pytest.approx(e0, rel=1e-3)
    # not invariant to a deformation of the same size: the test can fail
    squashed = bent.nodes * jnp.asarray([1.0, 0.98, 1.0])
    assert abs(float(energy(squashed, bent.frames, rest.rest_strain)) - e0) > 1e-2 * e0


def test_step_reaches_equilibrium(rest, frames):
    """After a step (the default solver), the gradient of the total energy w.r.t. the free
    degrees of freedom is small next to the weight it balances, and far below where the
    solver started (the predictor)."""
    _, _, actions = frames
    m = CONFIG.nodes
    node_weight = CONFIG.weight / m
    for a in (actions[0, 1], actions[2, 0], 0.5 * actions[3, 2]):
        after = step(PARAMS, rest, jnp.asarray(a))
        start = rest._replace(
            **dict(zip(("nodes", "frames"), predict(rest, rest.nodes, rest.frames, rest.grippers, after.grippers)))
        )
        res, res0 = np.asarray(residual(PARAMS, after)), np.asarray(residual(PARAMS, start))
        assert np.max(np.abs(res[: 3 * m])) < 0.05 * node_weight, np.max(np.abs(res[: 3 * m]))
        assert np.linalg.norm(res) < 1e-2 * np.linalg.norm(res0)


def test_gradients_match_finite_differences(obs, frames):
    """Gradients of a step's nodes and frames w.r.t. the action and the parameters (float64,
    the solver run to convergence: the implicit derivative is the exact equilibrium's)."""
    _, _, actions = frames
    with jax.enable_x64(True):
        model = ElasticRod(dataclasses.replace(CONFIG, newton_steps=8), N)
        params = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), PARAMS)
        o = DynState(jnp.asarray(obs.particles, jnp.float64), jnp.asarray(obs.grippers, jnp.float64))
        state = model.state(o)
        act = jnp.asarray(actions[0, 1], jnp.float64)
        rng = np.random.default_rng(0)
        w, wf = (jnp.asarray(rng.normal(size=(CONFIG.nodes, 3))) for _ in range(2))

        def f(p, a):
            s = model.step(p, state, a)
            return jnp.sum(w * s.nodes) + 0.01 * jnp.sum(wf * s.frames)

        f = jax.jit(f)
        ga, gp = jax.jit(jax.grad(f, argnums=(1, 0)))(params, act)
        h = 1e-6
        fd_a = [(f(params, act.at[i].add(h)) - f(params, act.at[i].add(-h))) / (2 * h) for i in range(8)]
        np.testing.assert_allclose(ga, fd_a, rtol=1e-4, atol=1e-6)
        for name in params:
            up, dn = dict(params), dict(params)
            up[name], dn[name] = params[name] + h, params[name] - h
            fd = (f(up, act) - f(dn, act)) / (2 * h)
            np.testing.assert_allclose(gp[name], fd, rtol=1e-3, atol=1e-7, err_msg=name)
        assert abs(float(gp["log_weight"])) > 1e-4  # gravity matters
    assert jnp.ones(1).dtype == jnp.float32  # x64 did not leak


@pytest.fixture(scope="module")
def fitted(data_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("fem_model") / "bag-fem.msgpack"
    return out, fit_dataset(data_dir, out, MISFIT, FIT, progress=False)


def test_fit_beats_initial_parameters_and_round_trips(fitted):
    out, result = fitted
    assert result.test < result.initial["test"]
    assert float(result.params["log_weight"]) < float(result.initial_params["log_weight"])
    assert result.best_epoch >= 1 and np.isfinite(result.best_val)
    loaded = load_model(out)
    assert loaded.model == ElasticRod(MISFIT, N) and loaded.cost == COST and loaded.scene.object == "bag"
    for k in PARAMS:
        np.testing.assert_array_equal(loaded.params[k], result.params[k])
    assert loaded.extra["test"] == pytest.approx(result.test) and loaded.extra["best_epoch"] == result.best_epoch
    assert loaded.extra["initial_test"] == pytest.approx(result.initial["test"])
    assert json.loads(out.with_suffix(".history.json").read_text()) == result.history


def test_save_load_round_trip(tmp_path):
    params = dict(PARAMS, log_bend=jnp.asarray(-5.5, jnp.float32))
    model = ElasticRod(dataclasses.replace(CONFIG, newton_steps=3, load_steps=2), 24)
    path = save_model(tmp_path / "m.msgpack", model, params, scene=None, cost=COST, extra={"note": 1})
    back = load_model(path)
    assert back.model == model and back.cost == COST and back.scene is None and back.extra == {"note": 1}
    assert jax.tree.structure(back.params) == jax.tree.structure(params)
    for k in params:
        np.testing.assert_array_equal(back.params[k], params[k])


def test_planned_actions_are_feasible(obs, frames):
    particles, _, _ = frames
    bounds = BAG.bounds
    target = jnp.asarray(particles[1, 3])
    solve = jax.jit(
        lambda state, grippers, target, key: plan(
            lambda s, a: MODEL.step(PARAMS, s, a),
            lambda s, t: costs.hybrid(MODEL.points(s), MODEL.target_points(t), COST),
            state,
            grippers,
            target,
            key,
            PlannerConfig(horizon=2, samples=6, refine=2, lbfgs_steps=2, linesearch="none"),
            bounds,
        )
    )
    result = solve(state_of(obs), obs.grippers, target, jax.random.PRNGKey(3))
    assert np.all(np.isfinite(np.asarray(result.actions))) and np.isfinite(float(result.cost))
    assert cons.is_feasible(bounds, np.asarray(obs.grippers), np.asarray(result.actions))
    assert float(result.cost) <= float(result.shooting_cost) + 1e-6


@pytest.mark.parametrize("obj", ["bag", "hem", "collar"])
def test_shipped_models(obj):
    """Each object's shipped model loads, is this kind, and beat its initial parameters on the test split."""
    path = ASSETS / f"{obj}-fem.msgpack"
    if not path.exists():
        pytest.skip(f"{path.name} not made yet")
    fitted = load_model(path)
    assert fitted.model.kind == "fem" and fitted.scene.object == obj
    assert fitted.model.config.bend_rigidity == pytest.approx(FEMConfig.from_loop(preset(obj).loop).bend_rigidity)
    assert fitted.extra["test"] < fitted.extra["initial_test"]
    assert path.with_suffix(".history.json").exists()
