"""Closed-loop MPC on the real MJX loop with a small, randomly initialised GNN.

The model is untrained, so nothing is asserted about reaching the target; what is
held is the machinery: the solve compiles once for the whole episode, every
executed action is feasible, the log is shaped and consistent, the simulated loop
stays closed. One episode (20 steps) is run for the module.
"""

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from soijax import costs
from soijax import sim as sim_lib
from soijax.constraints import is_feasible
from soijax.control import Controller, run_episode
from soijax.models import gnn as model_lib
from soijax.planning import CostConfig, PlannerConfig
from soijax.planning.problems import CLOSED_LOOP

STEPS = 20
# the loop benchmarks/tolerance_chunked.py measures too
N_PARTICLES, MODEL, PLANNER, COST, BOUNDS = CLOSED_LOOP
SHIFT = np.array([0.02, 0.0, 0.0])  # the target: the rest pose moved 2 cm along x


@pytest.fixture(scope="module")
def episode():
    plant = sim_lib.MjxLoop()  # the real MJX scene (sim.make_loop), default 16 links, at rest
    assert plant.params.n_links == 16
    params = model_lib.init_params(MODEL, jax.random.PRNGKey(0), N_PARTICLES)
    controller = Controller(MODEL, params, PLANNER, BOUNDS, COST)
    start_particles = np.asarray(plant.particles(N_PARTICLES))
    start_grippers = np.asarray(plant.gripper_pose())
    target = start_particles + SHIFT
    compiles, steps = [], []

    def listen(event, _secs, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(len(steps))

    jax.monitoring.register_event_duration_secs_listener(listen)
    t0 = time.perf_counter()
    try:
        log = run_episode(plant, controller, target, STEPS, N_PARTICLES, seed=0, on_step=lambda v: steps.append(1))
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    wall = time.perf_counter() - t0
    return dict(
        log=log,
        controller=controller,
        target=target,
        start_particles=start_particles,
        start_grippers=start_grippers,
        wall=wall,
        plant=plant,
        compiles_after_first=sum(1 for c in compiles if c >= 1),
    )


def test_compiled_once(episode):
    # one trace for the whole episode, and no executable compiled after the first solve
    assert episode["controller"].traces == 1
    assert episode["compiles_after_first"] == 0, f"{episode['compiles_after_first']} compiles after the first solve"


def test_the_loop_that_compiled_once_hoists_the_first_step(episode):
    # test_compiled_once is about the default planner, which computes the first step's
    # action-independent work once per solve (soijax/planning/hoist.py)
    assert episode["controller"].planner.hoist


def test_log_shapes(episode):
    log = episode["log"]
    assert log.particles.shape == (STEPS + 1, N_PARTICLES, 3)
    assert log.grippers.shape == (STEPS + 1, 2, 4)
    assert log.actions.shape == (STEPS, 8)
    assert log.distance.shape == (STEPS + 1,)
    assert log.plan_cost.shape == (STEPS,)
    assert log.solve_ms.shape == (STEPS,)
    assert log.closing_residual.shape == (STEPS + 1,)
    for name in (
        "particles",
        "grippers",
        "actions",
        "distance",
        "plan_cost",
        "solve_ms",
        "closing_residual",
        "observed",
    ):
        assert np.all(np.isfinite(getattr(log, name))), name
    assert log.perception_failures == 0 and not np.any(log.held)  # the simulator's particles are never refused


def test_log_is_consistent(episode):
    log = episode["log"]
    np.testing.assert_allclose(log.particles[0], episode["start_particles"], atol=1e-6)
    np.testing.assert_allclose(log.grippers[0], episode["start_grippers"], atol=1e-6)
    # the grippers did what the log says was executed (mocap bodies follow exactly)
    expected = episode["start_grippers"][None] + np.concatenate(
        [np.zeros((1, 8)), np.cumsum(log.actions.astype(np.float64), axis=0)]
    ).reshape(STEPS + 1, 2, 4)
    np.testing.assert_allclose(log.grippers, expected, atol=2e-5)
    # the loop moved, and the distance column is the hybrid metric of the particles
    assert np.abs(log.particles[-1] - log.particles[0]).max() > 1e-3
    for i in (0, STEPS // 2, STEPS):
        np.testing.assert_allclose(log.distance[i], costs.hybrid_metric(log.particles[i], episode["target"]), rtol=1e-5)
    assert np.all(log.distance > 0) and np.all(log.plan_cost > 0)


def test_executed_actions_feasible(episode):
    log = episode["log"]
    assert is_feasible(BOUNDS, episode["start_grippers"], log.actions)
    assert np.abs(log.actions).max() > 1e-4  # the controller did act


def test_loop_stays_closed(episode):
    assert episode["log"].closing_residual.max() < 1e-3
    # the log's last row is the plant's final state
    np.testing.assert_allclose(episode["log"].closing_residual[-1], episode["plant"].closing_residual().max())
    np.testing.assert_allclose(episode["log"].grippers[-1], episode["plant"].gripper_pose())


def test_episode_time(episode):
    print(
        f"closed loop: {STEPS} steps in {episode['wall']:.1f} s, first solve {episode['log'].solve_ms[0]:.0f} ms, "
        f"then median {np.median(episode['log'].solve_ms[1:]):.1f} ms; closing residual max "
        f"{episode['log'].closing_residual.max() * 1e3:.3f} mm; actions sum {np.abs(episode['log'].actions).sum():.6f}"
    )
    # the wall time: recorded, not asserted (the machine's load decides it); what bounds it, checked:
    # one compile, one solve a step
    assert episode["controller"].traces == 1 and len(episode["log"].solve_ms) == STEPS


# How far chunked and whole solves may land apart. The two programs fuse differently, so
# float32 rounds differently in the last bits, and the L-BFGS refinement amplifies that;
# measured by benchmarks/tolerance_chunked.py (jax 0.10.2, CPU, this module's controller;
# 24 draws of keys and target offsets, draw 0 this test's case), alike bit for bit under
# XLA's default threading and under one thread (XLA_FLAGS="--xla_cpu_multi_thread_eigen=false
# intra_op_parallelism_threads=1" taskset -c 0):
#   shooting_cost           rel 6.7e-7 max      (each sample's cost: 1.2e-6)
#   refined_costs           rel 2.5e-5 max
#   cost                    rel 1.5e-5 max
#   actions, |Δa·w| / ε         3.0e-4 max      (this test's case: 1.0e-4; abs 1.9e-5 m)
#   elites (top-`refine` sample indices): the same in every draw; the closest two of the
#     top refine+1 sample costs lay 9.8e-5 apart (relative), 80x the rounding of a cost.
# The float32 floor of the comparison, without any chunking: ulp-scale noise (x(1 + 1e-7 N))
# on the whole path's targets moves its actions by up to 1.0e-3 ε (24 draws x 2); on this
# test's case, on the targets or on the GNN's weights, by up to 7.1e-4 ε (100 draws each), so
# other rounding (another XLA, another fusion) moves them about as far. Not everywhere: in one
# other draw (seed 1), 11 of 40 weight perturbations flip a line-search decision and jump the
# actions by 1.0e-2 ε (no other candidate wins); this case showed no such jump in 200. The
# bounds below are 10x the largest chunking difference seen (the actions': 3x that floor).
CHUNKED_SHOOTING_RTOL = 1e-5
CHUNKED_REFINED_RTOL = 3e-4
CHUNKED_COST_RTOL = 2e-4
CHUNKED_ACTIONS_EPS = 3e-3  # of the step bound ε, in the action norm's weighted units


def assert_chunked_matches(chunked, whole):
    np.testing.assert_allclose(chunked.shooting_cost, whole.shooting_cost, rtol=CHUNKED_SHOOTING_RTOL)
    # the same elites, in the same order: refined_costs[j] is L-BFGS from the j-th best sample,
    # and the candidates' costs lie further apart than twice the bound, so two swapped elites
    # could not both match
    rc = np.sort(np.asarray(whole.refined_costs, np.float64), axis=-1)
    assert np.all(np.diff(rc, axis=-1) > 2 * CHUNKED_REFINED_RTOL * rc[..., 1:])
    np.testing.assert_allclose(chunked.refined_costs, whole.refined_costs, rtol=CHUNKED_REFINED_RTOL)
    w = np.asarray(BOUNDS.weights)
    np.testing.assert_allclose(
        np.asarray(chunked.actions, np.float64) * w / BOUNDS.eps,
        np.asarray(whole.actions, np.float64) * w / BOUNDS.eps,
        rtol=0,
        atol=CHUNKED_ACTIONS_EPS,
    )
    np.testing.assert_allclose(chunked.cost, whole.cost, rtol=CHUNKED_COST_RTOL)


def test_chunked_solves_match_one_vmap(episode):
    """shooting_batch (lax.map over sample chunks) and scene_batch (over scene chunks, with a
    remainder) compute what one vmap computes, within float32 rounding as amplified by L-BFGS
    (bounds measured, see above)."""
    import dataclasses

    params = episode["controller"].params
    p = jnp.asarray(episode["start_particles"], jnp.float32)
    state = model_lib.initial_state(p, jnp.asarray(episode["start_grippers"], jnp.float32), MODEL.history)
    b = 3
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), state)
    targets = p[None] + jnp.asarray([[0.02, 0, 0], [0, 0.02, 0], [-0.01, 0, 0.01]], jnp.float32)[:, None]
    keys = jax.random.split(jax.random.PRNGKey(5), b)
    whole = Controller(MODEL, params, PLANNER, BOUNDS, COST).solve_batch(states, targets, keys)
    chunk = Controller(MODEL, params, dataclasses.replace(PLANNER, shooting_batch=6), BOUNDS, COST, scene_batch=2)
    chunked = chunk.solve_batch(states, targets, keys)
    assert_chunked_matches(chunked, whole)
    # and it can fail: the chunked solve with another key for one scene (other samples there)
    wrong = chunk.solve_batch(states, targets, keys.at[2].set(jax.random.fold_in(keys[2], 1)))
    with pytest.raises(AssertionError):
        assert_chunked_matches(wrong, whole)
    with pytest.raises(ValueError, match="scene_batch"):
        Controller(MODEL, params, PLANNER, BOUNDS, COST, scene_batch=0)
    with pytest.raises(ValueError, match="shooting_batch"):
        PlannerConfig(shooting_batch=0)


def test_the_planning_cost_is_the_one_cost_definition():
    import soijax
    from soijax.control import particle_cost

    assert CostConfig is costs.CostConfig and soijax.CostConfig is costs.CostConfig
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(scale=0.1, size=(N_PARTICLES, 3)), jnp.float32)
    y = x + 0.01
    state = model_lib.DynState(jnp.stack([x, x]), jnp.zeros((2, 4), jnp.float32))
    got = jax.jit(particle_cost(COST))(state, y)
    want = jax.jit(lambda a, b: costs.hybrid(a, b, COST))(x, y)
    assert np.asarray(got).tobytes() == np.asarray(want).tobytes()
