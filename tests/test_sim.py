"""The MJX loop: it stays closed, follows its grippers, agrees with C MuJoCo.

One jitted function (compiled once for the module) rolls out ``B`` scenes of ``T``
random feasible actions from the data policy and records what the tests check; the
C MuJoCo reference replays the same actions on the host.

Tolerances (MJX runs in float32, the reference in float64), with what the default
scene measures (closing / weld solref 0.004 s, d_ub 0.36 m):

* closing residual < 1 mm after every action (measured <= 0.11 mm);
* handle centre within 0.5 mm of its gripper, and each action moves the handle by the
  commanded displacement within 0.5 mm (measured 0.03 mm / 0.013 mm);
* gripper yaw changes by the commanded yaw to 1e-5 rad; the welded handle follows it
  within 0.02 rad over +-1 rad of scripted yaw, 0.01 rad per action, 0.03 rad in the
  random scenes (measured 0.006 / 0.002 / 0.006 rad);
* MJX vs C MuJoCo from the same settled rest pose: loop vertices within 0.5 mm over
  20 actions (measured 0.008 mm);
* particles: on the polygon to 1e-6 m, evenly spaced in arc length to 1e-4 relative.

Every bound fails loudly for a broken scene: with a soft closing connect (solref
0.05) the residual reaches 9 mm, with a soft weld (solref 0.05) the handle drifts
17 mm and lags 0.6 rad in yaw.

The rollouts vmap 4 scenes: at most 4 wide, jaxlib 0.10's batched Cholesky stays on
its inline path on CPU (see ``soijax.sim.cholesky_safe_width``).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from soijax.constraints import Bounds, is_feasible
from soijax.data.policy import PolicyConfig, random_action
from soijax.sim import (
    HostLoop,
    LoopParams,
    SimParams,
    closing_residual,
    gripper_pose,
    handle_positions,
    loop_vertices,
    make_loop,
    particles,
    rest_mjx_data,
    step,
    step_reference,
)

B, T = 4, 25  # scenes x actions: rows 0..2 random policy actions, row 3 a scripted sequence
N_RANDOM = 3
N_REF = 20  # actions replayed in C MuJoCo
BOUNDS = Bounds()  # the data pipeline's defaults
POLICY = PolicyConfig()


def _yaw_of(xmat):
    """Yaw of body frames (their x axis, projected on the floor) from (..., 3, 3) rotations."""
    m = np.asarray(xmat)
    return np.arctan2(m[..., 1, 0], m[..., 0, 0])


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _record(loop, d):
    return dict(
        grippers=gripper_pose(loop, d),
        vertices=loop_vertices(loop, d),
        handles=handle_positions(loop, d),
        handle_rot=d.xmat[loop.handle_body],
        residual=closing_residual(loop, d),
    )


def _rollout(loop, data0, actions):
    """One scene through ``actions`` (T, 8); records after every action, and the end state."""

    def body(d, a):
        d = step(loop, d, a)
        return d, _record(loop, d)

    d_end, rec = jax.lax.scan(body, data0, actions)
    return d_end, _record(loop, data0), rec


def _scripted_actions():
    """(T, 8) feasible sequence: yaw each arm both ways, lift, pull apart, push together."""
    a = np.zeros((T, 2, 4))
    a[0:4, 0, 3] = 0.25  # arm 0 yaws +1 rad in 4 steps (weighted norm 0.025)
    a[4:9, :, 3] = -0.2  # both yaw -1 rad: arm 0 back to 0, arm 1 at -1
    a[9:13, 1, 3] = 0.25  # arm 1 back to 0
    a[13:16, :, 2] = 0.015  # both lift
    a[16:19, 0, 0], a[16:19, 1, 0] = 0.01, -0.01  # apart along x (grippers sit at +-x)
    a[19:22, 0, 0], a[19:22, 1, 0] = -0.01, 0.01  # together
    a[22:24, :, 1] = 0.02  # sideways; the last action is zero
    return a.reshape(T, 8)


def _policy_actions(grippers0, key):
    """(N_RANDOM, T, 8) actions of the data policy, drawn on the host step by step."""
    draw = jax.jit(jax.vmap(lambda k, g: random_action(k, BOUNDS, g, policy=POLICY)))
    g = np.repeat(np.asarray(grippers0, np.float32)[None], N_RANDOM, axis=0)
    acts = []
    for k in jax.random.split(key, T):
        a = np.asarray(draw(jax.random.split(k, N_RANDOM), g))
        g = g + a.reshape(N_RANDOM, 2, 4)
        acts.append(a)
    return np.stack(acts, axis=1)


@pytest.fixture(scope="module")
def sim():
    loop, mj_model = make_loop(LoopParams(), SimParams())
    data0 = rest_mjx_data(LoopParams(), SimParams(), mj_model)  # the settled rest pose episodes start from
    g0 = gripper_pose(loop, data0)
    actions = np.concatenate([_policy_actions(g0, jax.random.PRNGKey(1234)), _scripted_actions()[None]])
    run = jax.jit(jax.vmap(_rollout, in_axes=(None, None, 0)))
    d_end, first, rec = jax.device_get(run(loop, data0, jnp.asarray(actions, jnp.float32)))
    # prepend frame 0 (the rest state) to every record: arrays (B, T + 1, ...)
    frames = {k: np.concatenate([first[k][:, None], rec[k]], axis=1) for k in first}
    dist = np.linalg.norm(frames["grippers"][:, :, 0, :3] - frames["grippers"][:, :, 1, :3], axis=-1)
    return dict(
        loop=loop,
        mj_model=mj_model,
        data0=data0,
        d_end=d_end,
        frames=frames,
        actions=actions.astype(np.float32),
        dist=dist,
    )


def test_actions_are_feasible_and_nontrivial(sim):
    acts, g = sim["actions"], sim["frames"]["grippers"]
    for b in range(B):
        assert is_feasible(BOUNDS, g[b, 0], acts[b])
        assert g[b, :, :, 2].min() >= POLICY.z_min - 1e-6
    norms = np.linalg.norm(acts[:N_RANDOM] * BOUNDS.weights, axis=-1)
    assert np.mean(norms > 0.5 * BOUNDS.eps) > 0.5  # mostly real motions, not the zero fallback


def test_loop_stays_closed(sim):
    """The closing connects hold.

    The default loop's handle centres can be at most ~0.41 m apart (8 link lengths
    round each side, less when the handles are yawed): near that the loop is taut and
    the soft connects stretch, which ``Bounds.d_ub`` (0.36 m) keeps well away from.
    """
    res = sim["frames"]["residual"]  # (B, T+1, 2)
    assert res.shape == (B, T + 1, 2)
    assert np.all(np.isfinite(res))
    assert res.max() < 1e-3, f"closing residual reached {res.max() * 1e3:.3f} mm"
    assert sim["dist"].max() > 0.34  # the rollouts do pull the loop out
    # the polygon keeps its link lengths (no link pulled off its neighbour)
    v = sim["frames"]["vertices"]
    seg = np.linalg.norm(np.roll(v, -1, axis=2) - v, axis=-1)  # (B, T+1, n_links)
    rest = seg[0, 0].mean()
    assert np.abs(seg - rest).max() < 1e-3


def test_handles_follow_grippers(sim):
    f = sim["frames"]
    g, h, acts = f["grippers"], f["handles"], sim["actions"].reshape(B, T, 2, 4)
    gap = np.linalg.norm(h - g[..., :3], axis=-1)  # (B, T+1, 2)
    assert gap.max() < 0.5e-3, f"handle drifted {gap.max() * 1e3:.3f} mm from its gripper"
    moved = h[:, 1:] - h[:, :-1]
    err = np.linalg.norm(moved - acts[..., :3], axis=-1)
    assert err.max() < 0.5e-3, f"handle displacement off the command by {err.max() * 1e3:.3f} mm"
    # the grippers really moved, so the check has teeth
    assert np.linalg.norm(g[:, -1, :, :3] - g[:, 0, :, :3], axis=-1).max() > 0.02


def test_yaw_actions_rotate_grippers_and_handles(sim):
    f = sim["frames"]
    acts = sim["actions"].reshape(B, T, 2, 4)
    dyaw_cmd = acts[..., 3]
    # grippers: exactly the commanded yaw, every scene
    dyaw_grip = _wrap(f["grippers"][:, 1:, :, 3] - f["grippers"][:, :-1, :, 3])
    np.testing.assert_allclose(dyaw_grip, dyaw_cmd, atol=1e-5)
    # handles (welded) follow, within the weld's compliance: the scripted +-1 rad yaws
    hyaw = _yaw_of(f["handle_rot"])  # (B, T+1, 2)
    lag = np.abs(_wrap(hyaw - f["grippers"][..., 3]))
    assert lag[3].max() < 0.02, f"handle yaw lags its gripper by {lag[3].max():.3f} rad (scripted)"
    np.testing.assert_allclose(_wrap(hyaw[3, 4] - hyaw[3, 0]), [1.0, 0.0], atol=0.02)
    np.testing.assert_allclose(_wrap(hyaw[3, 9] - hyaw[3, 4]), [-1.0, -1.0], atol=0.02)
    dyaw_handle = _wrap(hyaw[:, 1:] - hyaw[:, :-1])
    assert np.abs(dyaw_handle - dyaw_cmd)[3].max() < 0.01
    # and in the random scenes (twists up to ~1.5 rad between the arms)
    assert lag.max() < 0.03, f"handle yaw lags its gripper by {lag.max():.3f} rad"


def test_mjx_matches_c_mujoco(sim):
    """Same start (the settled rest pose), same 20 actions: MJX (float32) vs C MuJoCo (float64)."""
    host = HostLoop(LoopParams(), SimParams())  # C twin, reset to the same settled rest pose
    v_mjx = sim["frames"]["vertices"][0]
    np.testing.assert_allclose(host.loop_vertices(), v_mjx[0], atol=1e-5)
    errs = []
    for t in range(N_REF):
        step_reference(host.model, host.data, sim["actions"][0, t], host.sim.move_steps, host.sim.settle_steps)
        errs.append(np.linalg.norm(host.loop_vertices() - v_mjx[t + 1], axis=-1).max())
    errs = np.array(errs)
    assert errs.max() < 0.5e-3, f"MJX vs C MuJoCo vertex error {errs.max() * 1e3:.3f} mm"
    # the scene really moved (the agreement is not that of two resting loops)
    assert np.linalg.norm(v_mjx[N_REF] - v_mjx[0], axis=-1).max() > 0.02


def _arc_positions(points, vertices):
    """Arc-length position of each point along the closed polygon, and its distance to it."""
    nxt = np.roll(vertices, -1, axis=0)
    seg = nxt - vertices
    L = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(L)])
    t = np.clip(np.einsum("pnk,nk->pn", points[:, None] - vertices[None], seg) / L**2, 0, 1)
    foot = vertices[None] + t[..., None] * seg[None]
    dist = np.linalg.norm(points[:, None] - foot, axis=-1)  # (P, n)
    j = np.argmin(dist, axis=1)
    s = cum[j] + t[np.arange(len(points)), j] * L[j]
    return s, dist[np.arange(len(points)), j], cum[-1]


@pytest.mark.parametrize("n", [64, 37])
def test_particles_evenly_spaced(sim, n):
    loop = sim["loop"]
    d_end = jax.tree_util.tree_map(lambda x: x[0], sim["d_end"])  # a deformed state
    for data in (sim["data0"], d_end):
        v = np.asarray(loop_vertices(loop, data), np.float64)
        p = np.asarray(particles(loop, data, n), np.float64)
        assert p.shape == (n, 3)
        s, off, perimeter = _arc_positions(p, v)
        assert off.max() < 1e-6  # every particle on the loop's centre line
        np.testing.assert_allclose(p[0], v[0], atol=1e-6)  # particle 0 at the start of link 0
        gaps = np.diff(np.concatenate([s, [s[0] + perimeter]]))
        gaps = np.where(gaps < -perimeter / 2, gaps + perimeter, gaps)
        np.testing.assert_allclose(gaps, perimeter / n, rtol=1e-4)
