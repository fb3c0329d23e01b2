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
