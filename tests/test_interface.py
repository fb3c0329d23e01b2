"""The dynamics-model interface: any PlanningModel is planned, closed-loop run and fitted like the GNN.

A toy model (the loop translated by a fitted fraction of the grippers' mean motion) stands
in for a baseline, so that these tests check the interface, not a baseline's physics.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from soijax import constraints as cons
from soijax.control import Controller, run_episode
from soijax.costs import CostConfig
from soijax.data import load_dataset
from soijax.models import (
    FITTING,
    GNN,
    ModelConfig,
    PlanningModel,
    TrainConfig,
    load_model,
    ring_nodes,
    ring_particles,
    save_model,
    train,
)
from soijax.models.gnn import DynState, apply_action, init_params
from soijax.planning import PlannerConfig
from soijax.sim.host import HostLoop
from soijax.sim.objects import preset

N = 16
PLANNER = PlannerConfig(horizon=2, samples=8, refine=1, lbfgs_steps=1, linesearch="none")
COST = CostConfig(sinkhorn_iterations=5)


@dataclasses.dataclass(frozen=True)
class Follow:
    """The loop moves rigidly by ``gain`` × the grippers' mean translation."""

    n_particles: int = N
    kind = "follow"
    config = None
    history = 1

    def init_params(self, key):
        return {"gain": jnp.zeros(())}

    def state(self, obs):
        return DynState(obs.particles[-1:], obs.grippers)

    def step(self, params, state, action):
        move = 0.5 * (action[:3] + action[4:7])
        return DynState(state.particles + params["gain"] * move, apply_action(state.grippers, action))

    def points(self, state):
        return state.particles[-1]

    def target_points(self, target):
        return target

    def grippers(self, state):
        return state.grippers


@pytest.fixture(scope="module")
def dataset(bag16_dir):
    assert N == 16
    return load_dataset(str(bag16_dir))


def test_models_satisfy_the_protocol():
    assert isinstance(Follow(), PlanningModel)
    assert isinstance(GNN(ModelConfig(hidden=8)), PlanningModel)


def test_fit_beats_the_initial_parameters_on_held_out_episodes(dataset):
    p, g, a = dataset.action_frames()
    fit = dataclasses.replace(FITTING, epochs=6, batch_size=4, learning_rate=0.2, cost=COST)
    res = train(Follow(), p, g, a, fit, progress=False)
    assert res.test < res.initial["test"]
    assert res.best_epoch >= 1 and float(res.params["gain"]) > 0.2  # the loop does follow its grippers
    assert len(res.history) == 6 and all(np.isfinite(h["val"]) for h in res.history)


def test_fit_config_validates():
    with pytest.raises(ValueError, match="TrainConfig.epochs"):
        dataclasses.replace(FITTING, epochs=0)
    with pytest.raises(ValueError, match="TrainConfig.learning_rate"):
        dataclasses.replace(FITTING, learning_rate=0.0)
    with pytest.raises(ValueError, match="TrainConfig.nonfinite"):
        TrainConfig(nonfinite="ignore")
    with pytest.raises(ValueError, match="TrainConfig.eval_windows"):
        TrainConfig(eval_windows=-1)


def test_each_kind_has_its_training_defaults():
    from soijax.models import KINDS, gdoom, msm

    assert tuple(KINDS) == ("gnn", "msm", "fem", "gdoom")
    assert TrainConfig.for_kind("gnn") == TrainConfig() and not TrainConfig().keep_initial
    assert TrainConfig.for_kind("msm") == msm.FIT and msm.FIT.keep_initial and msm.FIT.nonfinite == "skip"
    assert TrainConfig.for_kind("gdoom", epochs=2) == dataclasses.replace(gdoom.FIT, epochs=2)
    with pytest.raises(ValueError, match="unknown model kind 'vs'; known: gnn, msm, fem, gdoom"):
        TrainConfig.for_kind("vs")


def test_controller_plans_any_model_in_the_closed_loop():
    """The MPC plans the toy model's step; the executed actions satisfy the bounds; no retrace."""
    obj = preset("bag")
    plant = HostLoop(obj.loop, obj.sim)
    start = plant.particles(N)
    target = start + np.array([0.03, 0.0, 0.0])
    model = Follow()
    ctrl = Controller(model, {"gain": jnp.ones(())}, PLANNER, obj.bounds, COST)
    log = run_episode(plant, ctrl, target, 3, N, seed=0)
    assert ctrl.traces == 1
    assert cons.is_feasible(obj.bounds, log.grippers[0], log.actions)
    # the grippers' mean motion, which is all the toy model sees, goes towards +x, where the target is
    assert (log.actions[:, 0] + log.actions[:, 4]).sum() > 0


def test_gnn_through_the_interface_plans_as_before():
    """Controller(ModelConfig) and Controller(GNN(ModelConfig)) are the same solve."""
    # tests/test_evaluate.py's model, planner and cost: its one-scene solve, compiled once
    mcfg = ModelConfig(hidden=16, propagation_steps=1)
    params = init_params(mcfg, jax.random.PRNGKey(0), N)
    obj = preset("bag")
    plant = HostLoop(obj.loop, obj.sim)
    obs = DynState(jnp.asarray(plant.particles(N), jnp.float32)[None], jnp.asarray(plant.gripper_pose(), jnp.float32))
    target = obs.particles[0] + 0.02
    key = jax.random.PRNGKey(3)
    a = Controller(mcfg, params, PLANNER, obj.bounds, COST).solve(obs, target, key)
    b = Controller(GNN(mcfg, N), params, PLANNER, obj.bounds, COST).solve(obs, target, key)
    np.testing.assert_array_equal(np.asarray(a.actions), np.asarray(b.actions))


def test_model_files_round_trip(tmp_path, dataset):
    mcfg = ModelConfig(hidden=8, propagation_steps=1)
    params = init_params(mcfg, jax.random.PRNGKey(0), N)
    path = save_model(tmp_path / "g.msgpack", GNN(mcfg, N), params, scene=dataset.scene, cost=COST)
    fm = load_model(path)
    assert fm.model == GNN(mcfg, N) and fm.cost == COST and fm.scene == dataset.scene
    jax.tree.map(np.testing.assert_array_equal, fm.params, params)
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(path.read_bytes()[:50])
    with pytest.raises(ValueError):
        load_model(bad)


def test_ring_nodes_ignore_the_particles_order():
    th = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    p = np.stack([0.15 * np.cos(th), 0.06 * np.sin(th) + 0.3, 0.5 + 0.01 * np.sin(2 * th)], 1).astype(np.float32)
    perm = np.random.default_rng(0).permutation(64)
    a = ring_nodes(jnp.asarray(p), 12)
    b = ring_nodes(jnp.asarray(p[perm]), 12)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    # the nodes lie on the loop, and the particles resampled from them cover it evenly
    d = np.linalg.norm(np.asarray(a)[:, None] - p[None], axis=-1).min(axis=1)
    assert d.max() < 0.01
    q = np.asarray(ring_particles(ring_nodes(jnp.asarray(p), 32), 64))  # chords of 32 nodes: sagitta < 1 cm
    assert q.shape == (64, 3) and np.linalg.norm(q[:, None] - p[None], axis=-1).min(axis=1).max() < 0.01


def test_ring_nodes_follow_a_level_loop_continuously():
    """A level loop shifted and tilted a little: its nodes move about as much as the loop does
    (an angle origin that switched axes turned them a quarter turn, 8-10x the shift)."""
    th = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    p = np.stack([0.15 * np.cos(th), 0.12 * np.sin(th), 0.5 + 0.002 * np.cos(3 * th)], 1)
    base = np.asarray(ring_nodes(jnp.asarray(p, jnp.float32), 16))
    for shift, tilt in ((0.02, 0.0), (0.0, 0.05), (-0.01, -0.08)):
        c, s = np.cos(tilt), np.sin(tilt)
        q = p @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]]).T + np.array([shift, 0.0, 0.0])
        moved = np.asarray(ring_nodes(jnp.asarray(q, jnp.float32), 16))
        assert np.linalg.norm(moved - base, axis=1).max() < 2 * np.abs(q - p).max() + 1e-3
