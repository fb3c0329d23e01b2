"""The mass-spring baseline: rest, conservation laws, gradients, fitting, planning, model files."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from soijax import constraints as cons
from soijax.costs import CostConfig, hybrid
from soijax.data import GenerateConfig, generate, load_dataset
from soijax.models import FITTING, load_model, save_model, train
from soijax.models.gnn import DynState
from soijax.models.msm import Coefficients, MassSpring, MSMConfig, integrate, spring_accelerations, spring_energy
from soijax.planning import PlannerConfig, plan

DATA = GenerateConfig(n_episodes=6, actions_per_episode=4, batch_size=6, backend="mujoco", n_particles=16, seed=5)
CONFIG = MSMConfig(nodes=10, substeps=6)
MODEL = MassSpring(CONFIG, 16)
PARAMS = MODEL.init_params(jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("msm") / "data"
    generate(DATA, str(d), progress=False)
    return load_dataset(str(d))


@pytest.fixture(scope="module")
def frames(dataset):
    return dataset.action_frames()


def _obs(frames, e=0, t=0, dtype=jnp.float32):
    particles, grippers, _ = frames
    return DynState(jnp.asarray(particles[e, t][None], dtype), jnp.asarray(grippers[e, t], dtype))


def test_config_names_the_bad_field():
    with pytest.raises(ValueError, match=r"MSMConfig.substeps must be >= 1, got 0"):
        MSMConfig(substeps=0)
    with pytest.raises(ValueError, match=r"MSMConfig.stability"):
        MSMConfig(stability=1.0)


STATE = jax.jit(MODEL.state)
STEP = jax.jit(MODEL.step)  # one compile for every test that steps MODEL (parameters are traced)


def test_a_loop_at_rest_stays_at_rest(frames):
    s = STATE(_obs(frames))
    weightless = dict(PARAMS, log_gravity=jnp.asarray(-jnp.inf))  # gravity scale exp(-inf) = 0
    nxt = STEP(weightless, s, jnp.zeros(8))
    np.testing.assert_allclose(np.asarray(nxt.nodes), np.asarray(s.nodes), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(nxt.grippers), np.asarray(s.grippers))
    # not trivially: with gravity the same state sags
    sag = STEP(PARAMS, s, jnp.zeros(8))
    assert float(jnp.max(s.nodes[:, 2] - sag.nodes[:, 2])) > 1e-4


def test_held_nodes_follow_their_gripper_rigidly(frames):
    s = STATE(_obs(frames))
    held = np.asarray(s.held)
    assert held.sum() >= 4 and set(np.asarray(s.owner)[held]) == {0, 1}  # each gripper holds its node and neighbours
    action = jnp.array([0.01, -0.005, 0.004, 0.2, -0.006, 0.0, -0.003, -0.15])
    nxt = STEP(PARAMS, s, action)
    g0, g1 = np.asarray(s.grippers), np.asarray(nxt.grippers)
    np.testing.assert_allclose(g1, g0 + np.asarray(action).reshape(2, 4), atol=1e-7)
    for k in range(2):
        mine = held & (np.asarray(s.owner) == k)
        before = np.asarray(s.nodes)[mine] - g0[k, :3]
        after = np.asarray(nxt.nodes)[mine] - g1[k, :3]
        c, sn = np.cos(g1[k, 3] - g0[k, 3]), np.sin(g1[k, 3] - g0[k, 3])
        rz = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
        np.testing.assert_allclose(after, before @ rz.T, atol=1e-6)


def _free_ring(m=12, seed=0):
    """A ring of m nodes with rest lengths from a circle, perturbed off it, with random velocities (float64)."""
    rng = np.random.default_rng(seed)
    theta = 2 * np.pi * np.arange(m) / m
    circle = np.stack([0.1 * np.cos(theta), 0.1 * np.sin(theta), np.zeros(m)], axis=1)
    spans = (1, 2)
    rest = np.stack([np.linalg.norm(np.roll(circle, -s, axis=0) - circle, axis=1) for s in spans])
    x = circle + 0.005 * rng.normal(size=(m, 3))
    v = 0.05 * rng.normal(size=(m, 3))
    return jnp.asarray(x), jnp.asarray(v), jnp.asarray(rest), spans


def test_undamped_free_ring_conserves_momentum_and_keeps_its_energy():
    # float64, so that what is tested is the integrator, not float32 rounding over 2000 substeps
    with jax.enable_x64(True):
        x, v, rest, spans = _free_ring()
        h = 1e-3
        stiffness = jnp.array([0.1, 0.05]) / h**2  # k·h² well inside the stability bound
        zero = jnp.asarray(0.0)
        coef = Coefficients(
            stiffness=stiffness, damping=zero, settle_damping=zero, gravity=jnp.zeros(3), rest_scale=jnp.asarray(1.0)
        )
        held = jnp.zeros(x.shape[0], bool)
        energy = lambda x, v: 0.5 * jnp.sum(v * v) + spring_energy(x, rest, stiffness, spans)  # noqa: E731

        @jax.jit
        def run(x, v):
            def chunk(xv, _):
                xv = integrate(*xv, rest, held, lambda i: jnp.zeros_like(x), coef, h, 50, 50, spans)
                return xv, (jnp.sum(xv[1], axis=0), energy(*xv))

            return jax.lax.scan(chunk, (x, v), None, length=40)[1]  # 2000 substeps

        momentum, energies = (np.asarray(a) for a in run(x, v))
        p0, e0 = np.asarray(jnp.sum(v, axis=0)), float(energy(x, v))
        g = np.asarray(jax.grad(lambda x: spring_energy(x, rest, stiffness, spans))(x))
        acc = np.asarray(spring_accelerations(x, rest, stiffness, spans))
    np.testing.assert_allclose(momentum, np.broadcast_to(p0, momentum.shape), atol=1e-10)
    # symplectic Euler: the energy oscillates (by O(h·ω), ~15 % at these stiffnesses) but does
    # not drift; explicit Euler would grow it by up to (1 + λh²) a substep, orders of magnitude here
    assert np.abs(energies - e0).max() < 0.25 * e0
    assert abs(energies[-10:].mean() - energies[:10].mean()) < 0.05 * e0
    assert np.abs(energies - e0).max() > 0  # the springs were loaded: energy moved between its terms
    # the spring force is the negative gradient of the energy
    np.testing.assert_allclose(acc, -g, rtol=1e-8, atol=1e-8 * np.abs(g).max())


def test_gradients_match_finite_differences(frames):
    w = np.random.default_rng(3).normal(size=(16, 3))
    action = frames[2][0, 1]
    with jax.enable_x64(True):
        params = jax.tree.map(lambda p: jnp.asarray(p, jnp.float64), PARAMS)
        s = jax.jit(MODEL.state)(_obs(frames, dtype=jnp.float64))
        wj, a0 = jnp.asarray(w), jnp.asarray(action, jnp.float64)

        def scalar(a, p):
            return jnp.sum(wj * MODEL.points(MODEL.step(p, s, a)))

        vg = jax.jit(jax.value_and_grad(scalar, argnums=(0, 1)))  # one compile for the gradient and the differences
        f = lambda a, p: float(vg(a, p)[0])  # noqa: E731
        ga, gp = vg(a0, params)[1]
        h = 1e-6
        fd_a = np.array([(f(a0.at[i].add(h), params) - f(a0.at[i].add(-h), params)) / (2 * h) for i in range(8)])
        fd_p = {
            k: (f(a0, dict(params, **{k: params[k] + h})) - f(a0, dict(params, **{k: params[k] - h}))) / (2 * h)
            for k in params
        }
    assert np.asarray(ga).dtype == np.float64 and np.abs(np.asarray(ga)).max() > 1e-2
    np.testing.assert_allclose(np.asarray(ga), fd_a, rtol=1e-5, atol=1e-7)
    for k in params:
        np.testing.assert_allclose(float(gp[k]), fd_p[k], rtol=1e-4, atol=1e-7, err_msg=k)
    assert max(abs(v) for v in fd_p.values()) > 1e-3  # the parameters act on the step
    assert jnp.ones(1).dtype == jnp.float32  # x64 did not leak


@pytest.fixture(scope="module")
def fitted(frames):
    config = dataclasses.replace(
        FITTING,
        epochs=3,
        batch_size=4,
        eval_batch=8,
        learning_rate=0.1,
        cost=dataclasses.replace(CostConfig(), sinkhorn_iterations=10),
    )
    return train(MODEL, *frames, config, progress=False)


def test_fitted_model_beats_its_initial_parameters_on_held_out_data(fitted):
    assert fitted.test < fitted.initial["test"]
    assert fitted.best_epoch >= 1 and set(fitted.params) == set(PARAMS)


def test_planned_actions_satisfy_the_bounds(frames, dataset):
    bounds = dataset.scene.bounds
    particles, grippers, _ = frames
    s = STATE(_obs(frames, 1, 0))
    cfg = PlannerConfig(horizon=2, samples=4, refine=1, lbfgs_steps=1, linesearch="none")  # compiles fastest
    result = jax.jit(
        lambda s, g, t, k: plan(
            lambda s, a: MODEL.step(PARAMS, s, a),
            lambda s, t: hybrid(MODEL.points(s), t, CostConfig()),
            s,
            g,
            t,
            k,
            cfg,
            bounds,
        )
    )(s, jnp.asarray(grippers[1, 0]), jnp.asarray(particles[1, -1]), jax.random.PRNGKey(0))
    actions = np.asarray(result.actions)
    assert actions.shape == (2, 8) and np.isfinite(float(result.cost))
    assert np.abs(actions).max() > 0  # it moved
    assert cons.is_feasible(bounds, grippers[1, 0], actions)


def test_model_file_round_trip(tmp_path, dataset, fitted):
    path = save_model(
        tmp_path / "m.msgpack", MODEL, fitted.params, scene=dataset.scene, cost=CostConfig(), extra={"note": 1}
    )
    back = load_model(path)
    assert back.model == MODEL and back.model.kind == "msm" and back.scene == dataset.scene
    assert back.extra == {"note": 1} and back.cost == CostConfig()
    assert set(back.params) == set(fitted.params)
    for k in fitted.params:
        np.testing.assert_array_equal(np.asarray(back.params[k]), np.asarray(fitted.params[k]))
        assert back.params[k].dtype == fitted.params[k].dtype


DATA_PARALLEL = """
import dataclasses, sys
import jax, numpy as np
from soijax.costs import CostConfig
from soijax.models import FITTING, train
from soijax.models.msm import MassSpring, MSMConfig
d = np.load(sys.argv[1])
cfg = dataclasses.replace(FITTING, epochs=2, batch_size=4, eval_batch=8, learning_rate=0.1,
                          cost=dataclasses.replace(CostConfig(), sinkhorn_iterations=10))
model = MassSpring(MSMConfig(nodes=10, substeps=6), 16)
runs = [train(model, d["p"], d["g"], d["a"], dataclasses.replace(cfg, devices=n), progress=False) for n in (1, 2)]
assert jax.device_count() == 2
np.savez(sys.argv[2], **{f"{k}{i}": np.asarray(r.params[k]) for i, r in enumerate(runs) for k in r.params},
         val=[r.best_val for r in runs], epoch=[r.best_epoch for r in runs])
"""


def test_a_baseline_trains_data_parallel_as_on_one_device(frames, tmp_path):
    # the one trainer shards every kind: two (forced host) devices, the global batch split between them
    import os
    import subprocess
    import sys

    particles, grippers, actions = frames
    np.savez(tmp_path / "d.npz", p=particles, g=grippers, a=actions)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    cmd = [sys.executable, "-c", DATA_PARALLEL, str(tmp_path / "d.npz"), str(tmp_path / "out.npz")]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    out = np.load(tmp_path / "out.npz")
    assert out["epoch"][0] == out["epoch"][1]
    np.testing.assert_allclose(out["val"][1], out["val"][0], rtol=1e-5)  # float32 summation order only
    for k in PARAMS:
        np.testing.assert_allclose(out[f"{k}1"], out[f"{k}0"], rtol=1e-5, atol=1e-6, err_msg=k)
