"""Visual servoing (soijax.control.vs): its estimator on a known linear system, its
secant and least-squares updates against closed forms, feasibility, jit/vmap agreement,
and a short closed loop in the C MuJoCo bag scene."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from soijax import constraints as cons
from soijax.control import vs as V
from soijax.costs import hybrid_metric
from soijax.models.gnn import DynState

BOUNDS = cons.Bounds()
W = np.asarray(BOUNDS.weights, np.float32)
G0 = np.array([[0.12, 0.0, 0.5, 1.5], [-0.12, 0.0, 0.5, -1.5]], np.float32)


def _ring(rng, n, centre=(0.0, 0.0, 0.45), a=0.15, b=0.1, tilt=0.1, noise=0.002):
    """(n, 3) unordered points of a tilted, noisy ellipse."""
    t = np.sort(rng.uniform(0, 2 * np.pi, n))
    p = np.stack([a * np.cos(t), b * np.sin(t), tilt * a * np.cos(t) ** 2], axis=1) + np.asarray(centre)
    p = p + noise * rng.standard_normal(p.shape)
    return rng.permutation(p).astype(np.float32)


def _linear_system(seed, config):
    """``A`` (F, 8) well conditioned in weighted coordinates, and a wrong start ``J0``.

    ``J0 = A M`` (weighted coordinates) with ``M`` turning two planes of the action space by
    120°, plus noise: along those directions ``J0`` predicts the feature motion of an action
    pointing 120° away, so steps taken with ``J0`` alone make the error grow there.
    """
    rng = np.random.default_rng(seed)
    f = config.n_features
    q, _ = np.linalg.qr(rng.standard_normal((f, 8)))
    r, _ = np.linalg.qr(rng.standard_normal((8, 8)))
    sv = np.linspace(2.0, 0.7, 8) * math.sqrt(config.keypoints) / 2
    A_w = (q * sv) @ r.T
    M = np.eye(8)
    c, s = math.cos(2 * math.pi / 3), math.sin(2 * math.pi / 3)
    for i, j in ((0, 5), (2, 7)):
        M[i, i], M[i, j], M[j, i], M[j, j] = c, -s, s, c
    noise = rng.standard_normal((f, 8))
    J0_w = A_w @ M + 0.2 * noise * np.linalg.norm(A_w) / np.linalg.norm(noise)
    return (A_w * W).astype(np.float32), (J0_w * W).astype(np.float32)


# ----------------------------------------------------------------------------- 1. linear toy


@pytest.mark.parametrize("estimator", ["window", "broyden"])
def test_servoes_unknown_linear_system(estimator):
    """``s_{t+1} = s_t + A a_t``: from a wrong Jacobian, the error falls 10x, and the estimate
    learns ``A`` along the directions it moved in."""
    config = V.VSConfig(keypoints=8, estimator=estimator, patience=1000)
    A, J0 = _linear_system(1, config)
    rng = np.random.default_rng(2)
    s = rng.standard_normal(config.n_features).astype(np.float32) * 0.05
    d = np.array([0.05, -0.04, 0.02, 0.2, 0.03, -0.04, 0.02, -0.1], np.float32)  # ends 0.27 apart
    s_star = s + A @ d
    step = jax.jit(functools.partial(V.feature_step, config, BOUNDS))
    memory, g = V.initial_memory(config), G0.copy()
    errors, moves, estimates, learned = [np.linalg.norm(s - s_star)], [], [], []
    for _ in range(25):
        a, memory, info, after = step(jnp.asarray(s), jnp.asarray(s_star), jnp.asarray(g), memory, jnp.asarray(J0))
        a = np.asarray(a)
        assert cons.is_feasible(BOUNDS, g, a[None])
        np.testing.assert_allclose(np.asarray(after), g + a.reshape(2, 4), atol=1e-6)
        assert not bool(info.reset) or not moves  # the prior (J0) at the first step only
        learned.append(bool(info.updated))  # learned from the previous move
        estimates.append(np.asarray(memory.J))
        s, g = s + A @ a, g + a.reshape(2, 4)
        errors.append(np.linalg.norm(s - s_star))
        moves.append(a)
    assert errors[-1] < errors[0] / 10, errors
    # the estimate right after its last update, on the last three directions it learned from
    # (the window: motions well past `confidence`; Broyden: all, and exactly the newest)
    last = max(t for t in range(len(learned)) if learned[t])
    floor = 2 * config.confidence if estimator == "window" else config.min_motion
    recent = [moves[t - 1] for t in range(1, last + 1) if learned[t] and np.linalg.norm(moves[t - 1] * W) > floor]
    assert len(recent) >= 3
    ratios = [np.linalg.norm((estimates[last] - A) @ m) / np.linalg.norm((J0 - A) @ m) for m in recent[-3:]]
    assert max(ratios) < (0.2 if estimator == "window" else 0.7), ratios
    assert ratios[-1] < (0.2 if estimator == "window" else 1e-3), ratios


def test_wrong_jacobian_without_learning_does_worse():
    """The same loop with learning disabled (every motion below ``min_motion``) ends further
    from the target than it started: the toy needs the estimator (so the test above can fail)."""
    config = V.VSConfig(keypoints=8, estimator="broyden", patience=1000, min_motion=1.0)
    A, J0 = _linear_system(1, config)
    rng = np.random.default_rng(2)
    s = rng.standard_normal(config.n_features).astype(np.float32) * 0.05
    d = np.array([0.05, -0.04, 0.02, 0.2, 0.03, -0.04, 0.02, -0.1], np.float32)
    s_star = s + A @ d
    step = jax.jit(functools.partial(V.feature_step, config, BOUNDS))
    memory, g = V.initial_memory(config), G0.copy()
    e0 = np.linalg.norm(s - s_star)
    for _ in range(25):
        a, memory, _, _ = step(jnp.asarray(s), jnp.asarray(s_star), jnp.asarray(g), memory, jnp.asarray(J0))
        a = np.asarray(a)
        s, g = s + A @ a, g + a.reshape(2, 4)
    assert np.linalg.norm(s - s_star) > e0
    np.testing.assert_array_equal(np.asarray(memory.J), J0)


# ----------------------------------------------------------------------------- 2. updates


def test_broyden_secant_and_skip():
    config = V.VSConfig(keypoints=6, rate=1.0, max_update=1e6)
    rng = np.random.default_rng(3)
    J = rng.standard_normal((18, 8)).astype(np.float32)
    da = (rng.standard_normal(8) * 0.01 / W).astype(np.float32)
    ds = rng.standard_normal(18).astype(np.float32) * 0.01
    J1, ok = V.broyden_update(config, BOUNDS, jnp.asarray(J), jnp.asarray(ds), jnp.asarray(da))
    J1 = np.asarray(J1)
    assert bool(ok)
    np.testing.assert_allclose(J1 @ da, ds, atol=1e-6)
    # the least change in the weighted metric: no change along directions w²-orthogonal to da
    u = rng.standard_normal(8)
    u -= (u @ (W**2 * da)) / (da @ (W**2 * da)) * da
    np.testing.assert_allclose((J1 - J) @ u, 0, atol=1e-5)
    assert np.linalg.matrix_rank(J1 - J, tol=1e-5) == 1
    # a tiny motion is not learned from
    J2, ok2 = V.broyden_update(config, BOUNDS, jnp.asarray(J), jnp.asarray(ds), jnp.asarray(da * 1e-3))
    assert not bool(ok2)
    np.testing.assert_array_equal(np.asarray(J2), J)
    # the cap bounds one update's size (weighted Frobenius norm)
    capped = dataclasses.replace(config, max_update=0.01)
    J3, _ = V.broyden_update(capped, BOUNDS, jnp.asarray(J), jnp.asarray(ds * 100), jnp.asarray(da))
    assert np.linalg.norm((np.asarray(J3) - J) / W) <= 0.01 * math.sqrt(6) * (1 + 1e-4)
    # rate α applies the fraction α of the secant correction
    half = dataclasses.replace(config, rate=0.5)
    J4, _ = V.broyden_update(half, BOUNDS, jnp.asarray(J), jnp.asarray(ds), jnp.asarray(da))
    np.testing.assert_allclose(np.asarray(J4) @ da, J @ da + 0.5 * (ds - J @ da), atol=1e-6)


def test_window_least_squares_against_closed_form():
    """Exact linear data: the window recovers ``A`` on the span of its motions and keeps the
    previous ``J`` off it (the eigenvalue confidence criterion)."""
    config = V.VSConfig(keypoints=6, window=12, forget=0.9, max_update=1e6)
    rng = np.random.default_rng(4)
    A = rng.standard_normal((18, 8)).astype(np.float32)
    J = rng.standard_normal((18, 8)).astype(np.float32)
    dV = (rng.standard_normal((12, 8)) * 0.01).astype(np.float32)
    dS = dV @ (A / W).T
    J1, n_sure = V.window_update(config, BOUNDS, jnp.asarray(J), jnp.asarray(dS), jnp.asarray(dV), jnp.ones(12))
    assert int(n_sure) == 8
    np.testing.assert_allclose(np.asarray(J1), A, rtol=1e-3, atol=1e-3)
    # three motions: A along them, J unchanged on the weighted-orthogonal complement
    valid = np.zeros(12, np.float32)
    valid[:3] = 1
    J2, n_sure = V.window_update(config, BOUNDS, jnp.asarray(J), jnp.asarray(dS), jnp.asarray(dV), jnp.asarray(valid))
    J2 = np.asarray(J2)
    assert int(n_sure) == 3
    np.testing.assert_allclose((J2 / W) @ dV[:3].T, (A / W) @ dV[:3].T, atol=1e-4)
    basis, _ = np.linalg.qr(dV[:3].T, mode="complete")
    off = basis[:, 3:]
    np.testing.assert_allclose((J2 / W) @ off, (J / W) @ off, atol=1e-4)
    # motions below the confidence radius teach nothing
    small = dataclasses.replace(config, confidence=1.0)
    J3, n_sure = V.window_update(small, BOUNDS, jnp.asarray(J), jnp.asarray(dS), jnp.asarray(dV), jnp.ones(12))
    assert int(n_sure) == 0
    np.testing.assert_allclose(np.asarray(J3), J, atol=1e-6)


def test_features_and_prior():
    """Keypoints ignore the particles' order and translate with the cloud; the rigid prior
    moves every keypoint with a common motion of both grippers."""
    config = V.VSConfig(keypoints=12)
    feats = jax.jit(functools.partial(V.features, config))
    rng = np.random.default_rng(5)
    x = _ring(rng, 40)
    t = np.array([0.03, -0.02, 0.01], np.float32)
    y = x + 2e-4 * rng.standard_normal(x.shape).astype(np.float32)
    f, f_perm, f_moved, f_near = np.asarray(
        jax.vmap(feats)(jnp.asarray(np.stack([x, x[rng.permutation(40)], x + t, y])))
    )
    assert f.shape == (36,)
    np.testing.assert_allclose(f_perm, f, atol=1e-6)
    np.testing.assert_allclose(f_moved, f + np.tile(t, 12), atol=1e-5)
    # continuity: a sub-millimetre perturbation moves no keypoint by more than a few mm
    assert np.max(np.abs(f_near - f)) < 3e-3
    J0, k = jax.jit(lambda p, g: (V.rigid_prior(config, p, g), V.keypoints(config, p)))(jnp.asarray(x), jnp.asarray(G0))
    J0, k = np.asarray(J0), np.asarray(k)
    common = np.concatenate([t, [0.0], t, [0.0]]).astype(np.float32)
    np.testing.assert_allclose(J0 @ common, np.tile(t, 12), atol=1e-6)
    # a yaw of gripper 0 turns the keypoints about it: motion orthogonal to the offset
    yaw = J0[:, 3].reshape(12, 3)
    np.testing.assert_allclose(np.sum(yaw * (k - G0[0, :3]), axis=1), 0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(yaw, axis=1) > 0, True)


def test_config_validation():
    with pytest.raises(ValueError, match="VSConfig.keypoints"):
        V.VSConfig(keypoints=2)
    with pytest.raises(ValueError, match="VSConfig.estimator"):
        V.VSConfig(estimator="newton")
    with pytest.raises(ValueError, match="VSConfig.gain"):
        V.VSConfig(gain=0.0)
    with pytest.raises(ValueError, match="VSConfig.forget"):
        V.VSConfig(forget=1.5)


# ----------------------------------------------------------------------------- 3./4. controller

B, N = 12, 32
CONFIG = V.VSConfig(keypoints=8)


@pytest.fixture(scope="module")
def scenes():
    """``B`` random scenes: observations, targets and memories of every kind (first step,
    learned, wild Jacobians), grippers anywhere in the distance bounds."""
    rng = np.random.default_rng(6)
    parts, grips, targets = [], [], []
    for i in range(B):
        d = [BOUNDS.d_lb * 1.0002, BOUNDS.d_ub * 0.9998, rng.uniform(BOUNDS.d_lb, BOUNDS.d_ub)][i % 3]
        phi = rng.uniform(-np.pi, np.pi)
        u = np.array([np.cos(phi), np.sin(phi), rng.uniform(-0.2, 0.2)])
        u = u / np.linalg.norm(u)
        m = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.5])
        g = np.stack([np.r_[m + d / 2 * u, rng.uniform(-2, 2)], np.r_[m - d / 2 * u, rng.uniform(-2, 2)]])
        grips.append(g.astype(np.float32))
        parts.append(_ring(rng, N, centre=m - [0, 0, 0.05], a=d / 2))
        targets.append(_ring(rng, N, centre=m + rng.uniform(-0.2, 0.2, 3), a=rng.uniform(0.06, 0.2)))
    memory = V.initial_memory(CONFIG)
    mems = []
    for i in range(B):
        f = CONFIG.n_features
        scale = [1.0, 1e-3, 1e3][i % 3]
        mems.append(
            memory._replace(
                J=jnp.asarray(rng.standard_normal((f, 8)) * scale, jnp.float32),
                f_prev=jnp.asarray(rng.standard_normal(f) * 0.1, jnp.float32),
                g_prev=jnp.asarray(grips[i] + rng.standard_normal((2, 4)) * 0.01, jnp.float32),
                err_prev=jnp.asarray(rng.uniform(0, 1), jnp.float32),
                grow=jnp.asarray(rng.integers(0, 3), jnp.int32),
                step=jnp.asarray(i % 4, jnp.int32),
                dS=jnp.asarray(rng.standard_normal((CONFIG.window, f)) * 0.01, jnp.float32),
                dV=jnp.asarray(rng.standard_normal((CONFIG.window, 8)) * 0.01, jnp.float32),
                valid=jnp.asarray(rng.integers(0, 2, CONFIG.window), jnp.float32),
            )
        )
    obs = DynState(jnp.asarray(np.stack(parts))[:, None], jnp.asarray(np.stack(grips)))
    mem = jax.tree.map(lambda *x: jnp.stack(x), *mems)
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    return obs, jnp.asarray(np.stack(targets)), keys, mem


@pytest.fixture(scope="module")
def controller():
    return V.VisualServo(CONFIG, BOUNDS, N)


def _scene(tree, i):
    return jax.tree.map(lambda x: np.asarray(x)[i], tree)


def test_actions_feasible(controller, scenes):
    obs, targets, keys, mem = scenes
    res, new = controller.act_batch(obs, targets, keys, mem)
    assert res.actions.shape == (B, 1, 8) and res.grippers.shape == (B, 1, 2, 4)
    assert res.refined_costs.shape == (B, 1)
    acts, after = np.asarray(res.actions), np.asarray(res.grippers)
    assert np.all(np.isfinite(acts)) and np.any(np.abs(acts) > 1e-4)
    for i in range(B):
        g = np.asarray(obs.grippers[i])
        assert cons.is_feasible(BOUNDS, g, acts[i]), i
        np.testing.assert_allclose(after[i, 0], g + acts[i, 0].reshape(2, 4), atol=1e-6)
    assert np.all(np.asarray(new.step) == np.asarray(mem.step) + 1)
    # a first step (step 0) starts from the rigid prior
    first = int(np.flatnonzero(np.asarray(mem.step) == 0)[0])
    prior = jax.jit(functools.partial(V.rigid_prior, CONFIG))(obs.particles[first, -1], obs.grippers[first])
    np.testing.assert_allclose(np.asarray(new.J)[first], np.asarray(prior), atol=1e-6)


def test_jit_matches_eager_and_batch(controller, scenes):
    obs, targets, keys, mem = scenes
    res_b, new_b = _scene(controller.act_batch(obs, targets, keys, mem), slice(None))
    before = None
    for i in range(B):
        o, t, k, m = _scene((obs, targets, keys, mem), i)
        res, new = controller.act(o, t, k, m)
        before = controller.traces if before is None else before
        np.testing.assert_allclose(np.asarray(res.actions), res_b.actions[i], rtol=1e-4, atol=1e-6)
        for a, b in zip(new, _scene(new_b, i)):
            np.testing.assert_allclose(np.asarray(a), b, rtol=1e-4, atol=1e-6)
        if i == 1:  # op by op (slow to dispatch): one scene
            a_eager, m_eager, _ = V.servo_step(CONFIG, BOUNDS, o, t, m)
            np.testing.assert_allclose(np.asarray(res.actions[0]), np.asarray(a_eager), rtol=1e-4, atol=1e-6)
            np.testing.assert_allclose(np.asarray(new.J), np.asarray(m_eager.J), rtol=1e-4, atol=1e-6)
    assert controller.traces == before  # traced at most once, by the first call
    assert controller.history == 1 and controller.horizon == 1


# ----------------------------------------------------------------------------- 5. simulator


def test_closed_loop_bag():
    """12 steps servo the C MuJoCo bag to a target carried by a rigid motion of the grippers."""
    from soijax.sim.host import HostLoop
    from soijax.sim.objects import preset
    from soijax.tasks import trials as T

    p = preset("bag")
    plant = HostLoop(p.loop, p.sim)
    g0 = plant.gripper_pose()
    m, _ = T.gripper_frame(g0)
    turn, shift = 0.25, np.array([0.05, -0.03, 0.0])
    c, s = math.cos(turn), math.sin(turn)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    gt = np.concatenate([(g0[:, :3] - m) @ rz.T + m + shift, g0[:, 3:] + turn], axis=1)
    for a in T.move_actions(g0, gt, p.bounds, 3):
        plant.step(a)
    target = plant.particles(N)
    plant.reset()
    ctl = V.VisualServo(V.VSConfig(), p.bounds, N)
    memory, key = ctl.initial_memory(), jax.random.PRNGKey(0)
    tj = jnp.asarray(target, jnp.float32)
    d = [hybrid_metric(plant.particles(N), target)]
    for _ in range(12):
        g = plant.gripper_pose()
        obs = DynState(jnp.asarray(plant.particles(N), jnp.float32)[None], jnp.asarray(g, jnp.float32))
        res, memory = ctl.act(obs, tj, key, memory)
        a = np.asarray(res.actions[0])
        assert cons.is_feasible(p.bounds, g, a[None])
        plant.step(a)
        d.append(hybrid_metric(plant.particles(N), target))
    assert d[0] > 0.04
    assert d[-1] < 0.2 * d[0] and d[-1] < 0.01, d
    assert ctl.traces == 1
