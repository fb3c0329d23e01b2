"""The manipulation tasks: trials drawn reproducibly, reachable, of their categories, far from success."""

import math

import numpy as np
import pytest

from soijax import constraints as cons
from soijax.costs import hybrid_metric
from soijax.sim.objects import preset
from soijax.tasks import shapes
from soijax.tasks import trials as T


def test_task_names_and_errors():
    names = T.task_names()
    assert "servo:LO-SO" in names and "preserve:any" in names
    for obj, name in T.SERVO_TABLE + T.PRESERVE_BAG_TABLE + T.PRESERVE_OBJECT_TABLE:
        assert name in names and obj in ("bag", "collar", "hem")
    with pytest.raises(ValueError, match="unknown task 'servo:LO-LO'.*preserve:RO"):
        T.Task("servo:LO-LO")
    with pytest.raises(ValueError, match="Task.steps"):
        T.Task("servo:LO-SO", steps=0)
    with pytest.raises(ValueError, match="Task.carry_shift"):
        T.Task("preserve:LO", carry_shift=(0.1, 0.05))
    assert [T.Task("preserve:any").categories(i) for i in range(4)] == [
        ("LO", "LO"),
        ("RO", "RO"),
        ("SO", "SO"),
        ("LO", "LO"),
    ]


def test_carry_is_a_rigid_motion_and_has_no_shape_error():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(32, 3)) * 0.1
    g0 = np.array([[0.1, 0.0, 0.5, 0.0], [-0.1, 0.0, 0.5, 0.0]])
    turn = 0.4
    c, s = math.cos(turn), math.sin(turn)
    g1 = g0.copy()
    g1[:, :2] = g0[:, :2] @ np.array([[c, -s], [s, c]]).T + [0.05, -0.02]
    q = T.carry(p, g0, g1)
    # distances preserved, and the carried points are the rotated, shifted ones
    d = lambda a: np.linalg.norm(a[:, None] - a[None], axis=-1)  # noqa: E731
    np.testing.assert_allclose(d(q), d(p), atol=1e-12)
    expect = p.copy()
    expect[:, :2] = p[:, :2] @ np.array([[c, -s], [s, c]]).T + [0.05, -0.02]
    np.testing.assert_allclose(q, expect, atol=1e-12)
    assert T.shape_error(q, g1, p, g0) < 1e-9
    assert T.shape_error(p, g1, p, g0) > 0.02  # not carried: the shape is "somewhere else"


def test_move_actions_reach_the_pose_feasibly():
    b = preset("bag").bounds
    g0 = np.array([[0.11, 0.0, 0.5, 0.0], [-0.11, 0.0, 0.5, 0.0]])
    rest = g0
    g1 = T.pose_at(g0, 0.1205, 0.3, rest, shift=(0.05, 0.03, -0.01), turn=0.35)
    acts = T.move_actions(g0, g1, b, settle_actions=2)
    assert cons.is_feasible(b, g0, acts)
    np.testing.assert_allclose(g0 + acts.sum(0).reshape(2, 4), g1, atol=1e-12)
    assert np.all(acts[-2:] == 0)
    # the distance stays inside the bounds on the way although it ends at d_lb (a chord would not)
    pos = g0[None, :, :3] + np.cumsum(acts.reshape(-1, 2, 4)[:, :, :3], axis=0)
    dist = np.linalg.norm(pos[:, 0] - pos[:, 1], axis=1)
    assert dist.min() >= b.d_lb and dist.max() <= 0.22 + 1e-9


@pytest.fixture(scope="module")
def drawn():
    cases = [("bag", "servo:LO-SO"), ("bag", "preserve:SO"), ("collar", "servo:SO-RO")]
    return {c: [T.draw_trial(T.Task(c[1]), c[0], i, seed=3, n_particles=32) for i in range(3)] for c in cases}


def test_trials_are_reproducible_and_varied(drawn):
    a = drawn[("bag", "servo:LO-SO")]
    again = T.draw_trial(T.Task("servo:LO-SO"), "bag", 1, seed=3, n_particles=32)
    np.testing.assert_array_equal(again.start_state, a[1].start_state)
    np.testing.assert_array_equal(again.target_particles, a[1].target_particles)
    assert again.key == a[1].key == T.trial_key(3, "bag", "servo:LO-SO", 1)
    assert len({t.key for t in a}) == 3
    assert not np.allclose(a[0].start_grippers, a[1].start_grippers)
    assert not np.allclose(a[0].target_particles, a[1].target_particles)
    other_seed = T.draw_trial(T.Task("servo:LO-SO"), "bag", 1, seed=4, n_particles=32)
    assert not np.allclose(other_seed.start_state, a[1].start_state)


def test_trials_are_what_their_task_says(drawn):
    for (obj, name), ts in drawn.items():
        task = T.Task(name)
        for t in ts:
            assert t.initial_distance >= task.min_initial > task.threshold
            assert t.initial_distance == pytest.approx(hybrid_metric(t.start_particles, t.target_particles))
            assert shapes.classify(t.start_particles, shapes.gripper_axis(t.start_grippers)) == t.start_category
            assert shapes.classify(t.target_particles, shapes.gripper_axis(t.target_grippers)) == t.target_category
            b = preset(obj).bounds
            for g in (t.start_grippers, t.target_grippers):
                assert b.d_lb <= np.linalg.norm(g[0, :3] - g[1, :3]) <= b.d_ub


def test_preserving_target_is_the_start_carried(drawn):
    for t in drawn[("bag", "preserve:SO")]:
        # quasi-static and contact-free: a rigid motion of the grippers carries the loop rigidly
        err = T.shape_error(t.target_particles, t.target_grippers, t.start_particles, t.start_grippers)
        assert err < 0.01, err
        m0, h0 = T.gripper_frame(t.start_grippers)
        m1, h1 = T.gripper_frame(t.target_grippers)
        assert 0.06 - 1e-6 <= np.linalg.norm((m1 - m0)[:2]) <= 0.10 + 1e-6
        assert 0.15 - 1e-6 <= abs(h1 - h0) <= 0.4 + 1e-6


def test_start_state_replays_in_a_plant(drawn):
    from soijax.sim.host import HostLoop

    p = preset("collar")
    t = drawn[("collar", "servo:SO-RO")][0]
    plant = HostLoop(p.loop, p.sim)
    plant.set_state(t.start_state)
    np.testing.assert_allclose(plant.particles(32), t.start_particles, atol=1e-12)
    np.testing.assert_allclose(plant.gripper_pose(), t.start_grippers, atol=1e-12)


# ----------------------------------------------------------------------------- physics of a trial


def _reach(loop, sim, bounds, grippers, settle: int, n: int) -> np.ndarray:
    """(n, 3) particles of a scene of ``loop`` moved from rest to ``grippers`` as a trial's start is."""
    from soijax.sim.host import HostLoop

    plant = HostLoop(loop, sim)
    for a in T.move_actions(plant.gripper_pose(), grippers, bounds, settle):
        plant.step(a)
    return plant.particles(n)


def _same(a: T.Trial, b: T.Trial) -> bool:
    return all(np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y for x, y in zip(a, b, strict=True))


def test_a_trials_physics_is_drawn_from_its_key_and_simulated(drawn):
    from soijax.scene import FACTOR_FIELDS, PhysicsRanges
    from soijax.sim.objects import FABRIC_RANGES

    task, p = T.Task("servo:LO-SO"), preset("bag")
    fixed = drawn[("bag", "servo:LO-SO")][1]
    assert fixed.physics is None and _same(T.draw_trial(task, "bag", 1, seed=3, n_particles=32, physics="fixed"), fixed)
    with pytest.raises(ValueError, match="a trial's physics must be one of"):
        T.draw_trial(task, "bag", 1, seed=3, physics="unseen")
    for kind in ("train", "held_out"):
        t = T.draw_trial(task, "bag", 1, seed=3, n_particles=32, physics=kind)
        assert _same(t, T.draw_trial(task, "bag", 1, seed=3, n_particles=32, physics=kind))  # reproducible
        assert t.key == fixed.key and t.physics in T.trial_loops("bag", t.key, kind)
        for k in FACTOR_FIELDS:
            lo, hi = getattr(FABRIC_RANGES, k)
            f = getattr(t.physics, k) / getattr(p.loop, k) if getattr(p.loop, k) else 1.0
            inside = lo - 1e-12 <= f <= hi + 1e-12
            assert inside if kind == "train" or not getattr(p.loop, k) else not lo < f < hi, (kind, k, f)
        # the start and the target are where that loop, not the preset's, goes on the way to their poses
        for grippers, particles in ((t.start_grippers, t.start_particles), (t.target_grippers, t.target_particles)):
            own = _reach(t.physics, p.sim, p.bounds, grippers, task.settle_actions, 32)
            nominal = _reach(p.loop, p.sim, p.bounds, grippers, task.settle_actions, 32)
            np.testing.assert_allclose(own, particles, atol=1e-9)  # the same path up to the poses' rounding
            assert np.abs(nominal - particles).max() > 1e-3
    narrow = T.draw_trial(
        task, "bag", 1, seed=3, n_particles=32, physics="train", ranges=PhysicsRanges(mass=(1.1, 1.2))
    )
    assert 1.1 <= narrow.physics.mass / p.loop.mass <= 1.2 and narrow.physics.bend_stiffness == p.loop.bend_stiffness


def test_trial_plants_are_built_with_each_trials_physics():
    from soijax.control.runner import PlantList
    from soijax.sim.batch import HostBatch
    from soijax.tasks import evaluation as E

    p, task = preset("bag"), T.Task("servo:LO-SO")
    chunk = [T.draw_trial(task, "bag", i, seed=3, n_particles=32, physics="train") for i in range(2)]
    plants = E.trial_plants("mujoco", p, chunk, 2)
    assert isinstance(plants, PlantList) and plants.size == 2
    for scene, t in zip(plants.plants, chunk):  # the MJCF writes 9 significant digits
        np.testing.assert_allclose(scene.model.jnt_stiffness[-1], t.physics.bend_stiffness, rtol=1e-8)
        np.testing.assert_allclose(scene.model.body_mass[scene.layout.link_body].sum(), t.physics.mass, rtol=1e-8)
    fixed = [T.draw_trial(task, "bag", i, seed=3, n_particles=32) for i in range(2)]
    batch = E.trial_plants("mujoco", p, fixed, 2)
    assert isinstance(batch, HostBatch)
    # a PlantList of the preset's scenes steps as the batch does, to the bit
    same = PlantList([type(batch.plants[0])(p.loop, p.sim) for _ in range(2)])
    actions = np.random.default_rng(0).uniform(-1, 1, (3, 2, 8)) * p.bounds.eps * 0.1
    for b in (batch, same):
        b.set_states(np.stack([t.start_state for t in fixed]))
        for a in actions:
            b.step(a)
    np.testing.assert_array_equal(same.particles(32), batch.particles(32))
    np.testing.assert_array_equal(same.gripper_pose(), batch.gripper_pose())
    np.testing.assert_array_equal(same.closing_residual(), batch.closing_residual())


@pytest.mark.slow
def test_an_evaluation_runs_each_trial_in_its_own_physics(tmp_path):
    """``EvaluateConfig.physics``: the log's trials replay, action by action, in their recorded loop only."""
    import dataclasses

    import jax

    from soijax.control import Controller
    from soijax.costs import CostConfig
    from soijax.models import GNN, ModelConfig, load_model, save_model
    from soijax.models.gnn import init_params
    from soijax.planning import PlannerConfig
    from soijax.scene import SceneSpec
    from soijax.sim.host import HostLoop
    from soijax.tasks import evaluation as E

    n, p = 16, preset("bag")
    planner, cost = (
        PlannerConfig(horizon=2, samples=8, refine=1, lbfgs_steps=1, linesearch="none"),
        CostConfig(sinkhorn_iterations=5),
    )
    mcfg = ModelConfig(hidden=16, propagation_steps=1)
    scene = SceneSpec(loop=p.loop, sim=p.sim, bounds=p.bounds, n_particles=n, object="bag")
    params = init_params(mcfg, jax.random.PRNGKey(0), n)
    path = save_model(tmp_path / "bag.msgpack", GNN(mcfg, n), params, scene=scene, cost=cost)
    ckpt = load_model(path)
    controller = Controller(ckpt.model.config, ckpt.params, planner, p.bounds, cost)
    cfg = E.EvaluateConfig(
        task="servo:LO-SO", object="bag", trials=3, steps=2, model=str(path), out=str(tmp_path / "log.jsonl"),
        batch=2, backend="mujoco", planner=planner, solver="batch", cost=cost, physics="held_out",
    )  # fmt: skip
    res = E.evaluate(cfg, progress=False, controller=controller, echo=lambda *a: None)
    header = E.read_log(res.path)["header"]
    assert header["config"]["physics"] == "held_out" and header["config"]["backend"] == "mujoco"
    assert "physics" not in E._header(dataclasses.replace(cfg, physics="fixed"), {}, scene, planner, cost, 2, "m", "b")
    for r in res.records:
        t = T.draw_trial(cfg.task_spec, "bag", r["index"], cfg.seed, n, physics="held_out")
        assert r["physics"] == {k: getattr(t.physics, k) for k in r["physics"]}
        for loop, same in ((t.physics, True), (p.loop, False)):
            plant = HostLoop(loop, p.sim)
            plant.set_state(t.start_state)
            for a in np.asarray(r["actions"]):
                plant.step(a)
            d = 100 * hybrid_metric(plant.particles(n), t.target_particles)
            if same:  # the logged actions are rounded to 1e-9: the replay is that close
                assert abs(d - r["final_cm"]) < 1e-4, (d, r["final_cm"])
            else:
                assert abs(d - r["final_cm"]) > 1e-3
