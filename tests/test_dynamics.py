"""Tests for soijax.models: symmetries of the model, step/rollout, widths,
training on a dataset of known dynamics, the episode split and checkpoints.

One small model (hidden 32, 2 propagation steps, history 2, 32 particles) with
module-scoped parameters; each model function is jitted once for the module and
``train`` runs once (its result and checkpoint are shared by several tests).
"""

import dataclasses
import functools
import importlib
import json

import jax
import jax.numpy as jnp
import msgpack
import numpy as np
import pytest

from soijax import costs
from soijax.data import split_episodes, windows
from soijax.fileio import write_msgpack
from soijax.models import files as files_lib
from soijax.models import gnn as M
from soijax.scene import LoopParams, SceneSpec

# the training module (its `train` function is re-exported by soijax.models)
T = importlib.import_module("soijax.models.training")

N = 32
CFG = M.ModelConfig(hidden=32, propagation_steps=2, history=2)
TCFG = T.TrainConfig(
    epochs=8,
    batch_size=8,
    learning_rate=1e-3,
    eval_batch=8,
    cost=dataclasses.replace(T.TrainConfig().cost, sinkhorn_iterations=20),
)
SCENE = SceneSpec(loop=LoopParams(n_links=12, radius=0.1), n_particles=N, object="test")
E, F = 6, 6  # synthetic episodes x frames

_predict = jax.jit(functools.partial(M.predict_motion, CFG))
_step = jax.jit(functools.partial(M.step, CFG))
_rollout = jax.jit(functools.partial(M.rollout, CFG))


# ---------------------------------------------------------------------------
# fixtures
# ---------------------------------------------------------------------------


def _ring(rng, n, radius, noise, center=(0.0, 0.0, 0.0)):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    p = np.stack([radius * np.cos(t), radius * np.sin(t), np.zeros(n)], 1) + np.asarray(center)
    return p + noise * rng.normal(size=p.shape)


@pytest.fixture(scope="module")
def params():
    return M.init_params(CFG, jax.random.PRNGKey(0), N)


@pytest.fixture(scope="module")
def state():
    """A noisy loop with distinct per-particle velocities and handles under both grippers."""
    rng = np.random.default_rng(0)
    p0 = _ring(rng, N, 0.1, 0.003, center=(0.05, -0.02, 0.01))
    p1 = p0 + rng.normal(scale=0.004, size=p0.shape)
    grippers = np.array([[*p1[0], 0.1], [*p1[16], -0.3]])
    grippers[:, :3] += 0.004
    s = M.DynState(jnp.asarray(np.stack([p0, p1]), jnp.float32), jnp.asarray(grippers, jnp.float32))
    return s


@pytest.fixture(scope="module")
def action():
    return jnp.asarray([0.01, -0.005, 0.003, 0.05, -0.008, 0.002, 0.004, -0.02], jnp.float32)


def test_fixture_state_is_a_meaningful_graph(params, state, action):
    """Premises of the symmetry tests: edges, handles of both arms, no overflow."""
    node, edge, g = M.features(CFG, state, action)
    assert not bool(g.overflow)
    assert int(g.n_edges) >= 2 * N
    attrs = np.asarray(node[:, :3])
    assert attrs[:, 1].sum() >= 1 and attrs[:, 2].sum() >= 1
    motion, _ = _predict(params, state, action)
    assert motion.shape == (N, 3)
    m = np.asarray(motion)
    assert np.all(np.isfinite(m)) and np.std(m, axis=0).min() > 1e-6  # particles move differently


# ---------------------------------------------------------------------------
# symmetries
# ---------------------------------------------------------------------------


def test_permutation_equivariance(params, state, action):
    motion, _ = _predict(params, state, action)
    rng = np.random.default_rng(1)
    for _ in range(2):
        perm = rng.permutation(N)
        permuted = M.DynState(state.particles[:, perm], state.grippers)  # the same perm in every frame
        motion_p, g_p = _predict(params, permuted, action)
        assert not bool(g_p.overflow)
        np.testing.assert_allclose(np.asarray(motion_p), np.asarray(motion)[perm], atol=1e-7, rtol=1e-5)
    # control: scrambling the history frames differently changes the velocities and the prediction
    perm2 = rng.permutation(N)
    scrambled = M.DynState(jnp.stack([state.particles[0][perm2], state.particles[1][perm]]), state.grippers)
    motion_s, _ = _predict(params, scrambled, action)
    assert np.max(np.abs(np.asarray(motion_s) - np.asarray(motion)[perm])) > 1e-5


def test_translation_invariance(params, state, action):
    motion, g = _predict(params, state, action)
    for v in ([0.37, -0.21, 0.05], [-1.5, 2.0, 0.3]):
        v = jnp.asarray(v, jnp.float32)
        moved = M.DynState(state.particles + v, state.grippers.at[:, :3].add(v))
        motion_t, g_t = _predict(params, moved, action)
        np.testing.assert_array_equal(np.asarray(g_t.senders * g_t.mask), np.asarray(g.senders * g.mask))
        # float32 positions near 2 m carry ~1e-7 m rounding; motions are ~1e-2 m
        np.testing.assert_allclose(np.asarray(motion_t), np.asarray(motion), atol=2e-6)
    # control: moving the particles but not the grippers is a different scene
    v = jnp.asarray([0.02, 0.0, 0.0], jnp.float32)
    motion_o, _ = _predict(params, M.DynState(state.particles + v, state.grippers), action)
    assert np.max(np.abs(np.asarray(motion_o) - np.asarray(motion))) > 1e-5


# ---------------------------------------------------------------------------
# step / rollout
# ---------------------------------------------------------------------------


def _actions(k, seed=2):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-1, 1, (k, 8)) * np.tile([0.01, 0.01, 0.005, 0.05], 2)
    return jnp.asarray(a, jnp.float32)


def test_step_shifts_history_and_applies_action(params, state, action):
    nxt = _step(params, state, action)
    motion, _ = _predict(params, state, action)
    assert nxt.particles.shape == state.particles.shape
    np.testing.assert_array_equal(np.asarray(nxt.particles[0]), np.asarray(state.particles[1]))
    np.testing.assert_allclose(np.asarray(nxt.particles[1]), np.asarray(state.particles[1] + motion), atol=1e-7)
    np.testing.assert_allclose(
        np.asarray(nxt.grippers), np.asarray(state.grippers) + np.asarray(action).reshape(2, 4), atol=1e-7
    )


def test_step_equals_one_step_rollout(params, state, action):
    s1 = _step(params, state, action)
    final, traj = _rollout(params, state, action[None])
    assert traj.shape == (1, N, 3)
    np.testing.assert_allclose(np.asarray(final.particles), np.asarray(s1.particles), atol=1e-7)
    np.testing.assert_allclose(np.asarray(final.grippers), np.asarray(s1.grippers), atol=1e-7)
    np.testing.assert_allclose(np.asarray(traj[0]), np.asarray(s1.current), atol=1e-7)


def test_rollout_equals_repeated_steps(params, state):
    acts = _actions(4)
    final, traj = _rollout(params, state, acts)
    assert traj.shape == (4, N, 3)
    s = state
    for t in range(4):
        s = _step(params, s, acts[t])
        np.testing.assert_allclose(np.asarray(traj[t]), np.asarray(s.current), atol=1e-6, err_msg=f"t={t}")
    np.testing.assert_allclose(np.asarray(final.particles), np.asarray(s.particles), atol=1e-6)
    np.testing.assert_allclose(np.asarray(final.grippers), np.asarray(s.grippers), atol=1e-6)
    # the trajectory really moves (a rollout returning the input would fail the checks above only by luck)
    assert np.max(np.abs(np.asarray(traj[-1]) - np.asarray(state.current))) > 1e-4


def test_jit_equals_eager(params, state, action):
    eager = M.step(CFG, params, state, action)
    jitted = _step(params, state, action)
    np.testing.assert_allclose(np.asarray(eager.particles), np.asarray(jitted.particles), atol=1e-6)
    np.testing.assert_allclose(np.asarray(eager.grippers), np.asarray(jitted.grippers), atol=1e-7)
    acts = _actions(4)
    with jax.disable_jit():
        f_e, traj_e = M.rollout(CFG, params, state, acts[:2])
    f_j, traj_j = _rollout(params, state, acts[:2])
    np.testing.assert_allclose(np.asarray(traj_e), np.asarray(traj_j), atol=1e-6)
    np.testing.assert_allclose(np.asarray(f_e.particles), np.asarray(f_j.particles), atol=1e-6)


def _reference_gnn(config, params, node, edge, senders, mask):
    """The GNN written as the paper's equations, with concatenations (numpy, float64)."""
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), params)
    relu = lambda x: np.maximum(x, 0.0)  # noqa: E731

    def mlp(sub, x, last_relu):
        for i in range(len(sub)):
            x = x @ sub[f"Dense_{i}"]["kernel"] + sub[f"Dense_{i}"]["bias"]
            x = relu(x) if (i < len(sub) - 1 or last_relu) else x
        return x

    def dense(sub, x):
        return x @ sub["kernel"] + sub["bias"]

    node, edge = np.asarray(node, np.float64), np.asarray(edge, np.float64)
    senders, maskf = np.asarray(senders), np.asarray(mask, np.float64)[..., None]
    z_node = mlp(p["particle_encoder"], node, True)
    z_edge = mlp(p["edge_encoder"], edge, True)
    h = z_node
    for _ in range(config.propagation_steps):
        msg = np.concatenate([z_edge, np.broadcast_to(h[:, None], z_edge.shape), h[senders]], -1)
        agg = np.sum(relu(dense(p["relation_propagator"], msg)) * maskf, axis=1)
        h = relu(dense(p["particle_propagator"], np.concatenate([z_node, agg, h], -1))) + h
    return mlp(p["motion_predictor"], h, False)


def test_factored_propagation_equals_concatenated_equations(params, state, action):
    node, edge, g = M.features(CFG, state, action)
    got = M.ParticleGNN(CFG).apply({"params": params}, node, edge, g.senders, g.mask)
    want = _reference_gnn(CFG, params, node, edge, g.senders, g.mask)
    assert float(np.max(np.abs(want))) > 1e-3  # a non-trivial output
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-5 * np.max(np.abs(want)))


# ---------------------------------------------------------------------------
# widths
# ---------------------------------------------------------------------------


def _dense_kernels(tree):
    """{module: [kernel shapes of its Dense layers, in order]}."""
    out = {}
    for name, sub in tree.items():
        if "kernel" in sub:
            out[name] = [tuple(sub["kernel"].shape)]
        else:
            out[name] = [tuple(sub[f"Dense_{i}"]["kernel"].shape) for i in range(len(sub))]
            assert sorted(sub) == [f"Dense_{i}" for i in range(len(sub))]
    return out


@pytest.mark.parametrize("hidden", [300, 17])
def test_widths_configurable(hidden):
    cfg = M.ModelConfig(hidden=hidden, propagation_steps=3, history=3)
    shapes = jax.eval_shape(lambda k: M.init_params(cfg, k, N), jax.random.PRNGKey(0))  # no compute
    layers = _dense_kernels(shapes)
    w = hidden
    # node features: 3 attributes, 3 per past velocity, 6 gripper offsets, 8 action, 4 own-arm action
    f_node = 3 + 3 * (cfg.history - 1) + 6 + 8 + 4
    f_edge = 3 + 1 + 3  # offset, length, edge type
    assert set(layers) == {
        "particle_encoder",
        "edge_encoder",
        "relation_propagator",
        "particle_propagator",
        "motion_predictor",
    }
    assert layers["particle_encoder"] == [(f_node, w), (w, w), (w, w)]  # 3-layer MLP
    assert layers["edge_encoder"] == [(f_edge, w), (w, w), (w, w)]  # 3-layer MLP
    assert layers["motion_predictor"] == [(w, w), (w, w), (w, 3)]  # 3-layer MLP, output 3
    assert layers["relation_propagator"] == [(3 * w, w)]  # [edge, receiver, sender]
    assert layers["particle_propagator"] == [(3 * w, w)]  # [encoding, aggregated effect, state]
    for leaf in jax.tree.leaves(shapes):
        assert leaf.dtype == jnp.float32
    # widths of the default config are the paper's 300
    assert M.ModelConfig().hidden == 300


# ---------------------------------------------------------------------------
# training on known dynamics
# ---------------------------------------------------------------------------


def _synthetic_dataset(seed=0):
    """Loops translating rigidly with the mean of the two grippers' translations.

    The actions share a common drift (8, 4, 0) mm plus a few mm of jitter, so a
    handful of Adam steps on 20 windows learn most of the motion (with purely
    random actions the model needs hundreds of steps to generalise).
    """
    rng = np.random.default_rng(seed)
    particles = np.zeros((E, F, N, 3))
    grippers = np.zeros((E, F, 2, 4))
    drift = np.tile([0.008, 0.004, 0.0, 0.0], 2)
    actions = drift + rng.uniform(-1, 1, (E, F - 1, 8)) * np.tile([0.003, 0.003, 0.002, 0.05], 2)
    for e in range(E):
        center = rng.uniform(-0.1, 0.1, 3) * [1, 1, 0]
        p = _ring(rng, N, 0.12, 0.002, center)
        particles[e, 0] = p
        grippers[e, 0] = [[*p[0], 0.0], [*p[N // 2], np.pi]]
        for t in range(F - 1):
            a = actions[e, t].reshape(2, 4)
            grippers[e, t + 1] = grippers[e, t] + a
            particles[e, t + 1] = particles[e, t] + 0.5 * (a[0, :3] + a[1, :3])
    return particles.astype(np.float32), grippers.astype(np.float32), actions.astype(np.float32)


@pytest.fixture(scope="module")
def dataset():
    # seed 1: the best validation epoch (5) is not the last, so "best weights" and
    # "last weights" differ and the tests below can tell them apart
    return _synthetic_dataset(seed=1)


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "dyn.msgpack"
    result = T.train(M.GNN(CFG, N), *dataset, TCFG, checkpoint=path, progress=False, extra={"note": "t"}, scene=SCENE)
    return result, path


@jax.jit
def _window_loss(params, hist, grippers, action, target):
    """Independent re-implementation of one validation window's loss (K = 1)."""
    nxt = M.step(CFG, params, M.DynState(hist, grippers), action)
    return costs.hybrid(nxt.current, target, TCFG.cost)


def _val_loss(params, dataset):
    particles, grippers, actions = dataset
    _, val_eps, _ = split_episodes(E, TCFG.split, TCFG.seed)
    losses = []
    for e in val_eps:
        for t in range(F - 1):
            frames = [max(t - CFG.history + 1 + i, 0) for i in range(CFG.history)]  # the first frame repeats
            losses.append(
                float(_window_loss(params, particles[e, frames], grippers[e, t], actions[e, t], particles[e, t + 1]))
            )
    assert len(losses) == len(val_eps) * (F - 1)
    return float(np.mean(losses))


def test_synthetic_dataset_follows_its_dynamics(dataset):
    particles, grippers, actions = dataset
    assert particles.shape == (E, F, N, 3) and grippers.shape == (E, F, 2, 4) and actions.shape == (E, F - 1, 8)
    step = particles[:, 1:] - particles[:, :-1]
    want = 0.5 * (actions[..., 0:3] + actions[..., 4:7])
    np.testing.assert_allclose(step, np.broadcast_to(want[:, :, None], step.shape), atol=1e-6)


def test_training_reduces_validation_loss(trained, dataset, params):
    result, _ = trained
    hist = result.history
    assert [h["epoch"] for h in hist] == list(range(TCFG.epochs))
    vals = np.array([h["val"] for h in hist])
    assert np.all(np.isfinite(vals))
    init_val = _val_loss(M.init_params(CFG, jax.random.PRNGKey(TCFG.seed), N), dataset)
    assert vals[-1] < 0.8 * vals[0], vals
    assert result.best_val < 0.6 * init_val, (result.best_val, init_val)
    assert hist[-1]["train"] < hist[0]["train"]
    # against the known dynamics: the mean predicted displacement of the loop moves
    # towards the true rigid translation on the validation episodes
    particles, grippers, actions = dataset
    _, val_eps, _ = split_episodes(E, TCFG.split, TCFG.seed)

    def translation_error(p):
        errs = []
        for e in val_eps:
            for t in range(1, F - 1):
                s = M.DynState(jnp.asarray(particles[e, t - 1 : t + 1]), jnp.asarray(grippers[e, t]))
                motion, _ = _predict(p, s, jnp.asarray(actions[e, t]))
                true = 0.5 * (actions[e, t, 0:3] + actions[e, t, 4:7])
                errs.append(np.linalg.norm(np.asarray(motion).mean(0) - true))
        return float(np.mean(errs))

    err0 = translation_error(M.init_params(CFG, jax.random.PRNGKey(TCFG.seed), N))
    err1 = translation_error(result.params)
    assert err1 < 0.7 * err0, (err1, err0)


def test_train_result_holds_best_epoch_weights(trained, dataset):
    result, _ = trained
    vals = [h["val"] for h in result.history]
    assert result.best_epoch == int(np.argmin(vals))
    assert result.best_val == min(vals)
    assert result.best_epoch < TCFG.epochs - 1 and vals[-1] > 1.05 * result.best_val  # premise
    # recompute the validation loss of the returned weights independently
    assert _val_loss(result.params, dataset) == pytest.approx(result.best_val, rel=1e-5)


def test_train_checkpoint_holds_best_weights_and_fingerprint(trained, dataset):
    result, path = trained
    ck = files_lib.load_model(path)
    assert ck.model == M.GNN(CFG, N)
    assert jax.tree.structure(ck.params) == jax.tree.structure(result.params)
    for a, b in zip(jax.tree.leaves(ck.params), jax.tree.leaves(result.params)):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert _val_loss(ck.params, dataset) == pytest.approx(result.best_val, rel=1e-5)
    particles, grippers, actions = dataset
    fp = T.fingerprint({"particles": particles, "grippers": grippers, "actions": actions})
    assert ck.extra["dataset_fingerprint"] == fp
    assert ck.extra["epoch"] == result.best_epoch
    assert ck.extra["val_loss"] == pytest.approx(result.best_val, rel=1e-12)
    assert ck.extra["train_config"] == json_roundtrip(dataclasses.asdict(TCFG))
    assert ck.extra["note"] == "t"
    assert ck.scene == SCENE and ck.cost == TCFG.cost  # typed: what it learned and the loss it learned it with
    # the fingerprint is sensitive to the data
    changed = particles.copy()
    changed[0, 0, 0, 0] += 1e-3
    assert T.fingerprint({"particles": changed, "grippers": grippers, "actions": actions}) != fp


def json_roundtrip(d):
    return json.loads(json.dumps(d))


def test_train_rejects_bad_datasets(dataset):
    particles, grippers, actions = dataset
    with pytest.raises(ValueError, match="inconsistent"):
        T.train(M.GNN(CFG, N), particles, grippers, actions[:, :-1], TCFG, progress=False)
    bad = particles.copy()
    bad[1, 2, 3, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        T.train(M.GNN(CFG, N), bad, grippers, actions, TCFG, progress=False)
    with pytest.raises(ValueError, match="at least 3 episodes"):
        T.train(M.GNN(CFG, N), particles[:2], grippers[:2], actions[:2], TCFG, progress=False)


# ---------------------------------------------------------------------------
# split and windows
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("n", [3, 4, 6, 7, 20, 101])
def test_split_episodes_disjoint_covering_deterministic(n):
    tr, va, te = split_episodes(n, (0.7, 0.15, 0.15), seed=5)
    assert len(tr) and len(va) and len(te)
    allidx = np.concatenate([tr, va, te])
    assert len(allidx) == n and set(allidx.tolist()) == set(range(n))  # disjoint and covering
    for a in (tr, va, te):
        assert np.all(np.diff(a) > 0)  # sorted, no repeats
    again = split_episodes(n, (0.7, 0.15, 0.15), seed=5)
    for a, b in zip((tr, va, te), again):
        np.testing.assert_array_equal(a, b)
    if n >= 20:
        assert abs(len(va) - 0.15 * n) <= 1 and abs(len(te) - 0.15 * n) <= 1
        other = split_episodes(n, (0.7, 0.15, 0.15), seed=6)
        assert any(not np.array_equal(a, b) for a, b in zip((tr, va, te), other))


def test_split_episodes_extreme_fractions_stay_disjoint_and_non_empty():
    # a large test fraction once left validation empty and test overlapping train
    for fractions in [(0.01, 0.01, 0.98), (0.1, 0.1, 0.8), (0.1, 0.45, 0.45), (0.98, 0.01, 0.01), (0.2, 0.7, 0.1)]:
        for n in range(3, 25):
            parts = split_episodes(n, fractions, seed=n)
            assert all(len(p) >= 1 for p in parts), (fractions, n, parts)
            allidx = np.concatenate(parts)
            assert len(allidx) == n and set(allidx.tolist()) == set(range(n)), (fractions, n, parts)


@pytest.mark.parametrize("n", [0, 1, 2])
def test_split_episodes_needs_three(n):
    with pytest.raises(ValueError, match="at least 3"):
        split_episodes(n)


def test_split_episodes_rejects_bad_fractions():
    with pytest.raises(ValueError):
        split_episodes(10, (0.7, 0.3, 0.0))
    with pytest.raises(ValueError):
        split_episodes(10, (0.5, 0.5))


@pytest.mark.parametrize("k", [1, 2])
def test_windows(k):
    eps = np.array([4, 1, 7])
    w = windows(eps, n_frames=6, rollout_steps=k)
    assert w.shape == (3 * (6 - k), 2)
    assert sorted(map(tuple, w.tolist())) == sorted((e, t) for e in eps.tolist() for t in range(6 - k))
    assert w[:, 1].max() + k == 5  # the last start frame still has K frames after it


def test_device_data_pads_history_with_first_frame(dataset):
    particles, grippers, actions = dataset
    d = T.device_data(particles, grippers, actions, history=3)
    padded = np.asarray(d["padded"])
    assert padded.shape == (E, F + 2, N, 3)
    np.testing.assert_array_equal(padded[:, 0], particles[:, 0])
    np.testing.assert_array_equal(padded[:, 1], particles[:, 0])
    np.testing.assert_array_equal(padded[:, 2:], particles)


# ---------------------------------------------------------------------------
# checkpoints
# ---------------------------------------------------------------------------


_CKPT_CFG = M.ModelConfig(
    hidden=32, propagation_steps=2, history=2, radius=0.05, max_neighbors=10, action_scale=(0.01, 0.02, 0.03, 0.2)
)
_CKPT_COST = costs.CostConfig(
    alpha=0.3,
    beta=0.7,
    sinkhorn_epsilon=1e-3,
    sinkhorn_iterations=7,
    sinkhorn_solver="ott",
    sinkhorn_unroll=False,
    reduction="sum",
)


def _assert_trees_bit_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()


def test_checkpoint_roundtrip_bit_exact(params, state, action, tmp_path):
    # perturb the parameters so the values are not the initialiser's (zeros biases etc.)
    key = jax.random.PRNGKey(3)
    leaves, treedef = jax.tree.flatten(params)
    noisy = jax.tree.unflatten(
        treedef, [x + 1e-3 * jax.random.normal(k, x.shape) for x, k in zip(leaves, jax.random.split(key, len(leaves)))]
    )
    extra = {"epoch": 3, "val_loss": 0.125, "nested": {"a": [1, 2]}}
    path = files_lib.save_model(
        tmp_path / "sub" / "c.msgpack", M.GNN(_CKPT_CFG, N), noisy, scene=SCENE, cost=_CKPT_COST, extra=extra
    )
    assert path.is_file() and not list(path.parent.glob("*.tmp"))  # no temporary file left, dotted or not
    ck = files_lib.load_model(path)
    _assert_trees_bit_equal(ck.params, noisy)
    assert ck.model.config == _CKPT_CFG and ck.model.config != CFG and ck.model.n_particles == N
    assert isinstance(ck.model.config.action_scale, tuple)
    assert ck.extra == extra
    assert ck.scene == SCENE and ck.cost == _CKPT_COST
    assert isinstance(ck.scene.bounds, type(SCENE.bounds)) and ck.scene.loop.n_links == 12
    # predictions of the restored parameters equal the original's exactly
    a = _step(noisy, state, action)
    b = _step(ck.params, state, action)
    assert np.asarray(a.particles).tobytes() == np.asarray(b.particles).tobytes()
    assert not np.array_equal(np.asarray(_step(params, state, action).particles), np.asarray(a.particles))


def test_checkpoint_missing(tmp_path):
    with pytest.raises(FileNotFoundError):
        files_lib.load_model(tmp_path / "nope.msgpack")


def test_checkpoint_truncated(params, tmp_path):
    path = files_lib.save_model(
        tmp_path / "c.msgpack", M.GNN(CFG, N), params, scene=SCENE, cost=TCFG.cost, extra={"epoch": 1}
    )
    data = path.read_bytes()
    for cut in (len(data) - 1, len(data) // 2, 40, 1):
        bad = tmp_path / f"cut{cut}.msgpack"
        bad.write_bytes(data[:cut])
        with pytest.raises(ValueError, match="truncated or corrupted"):
            files_lib.load_model(bad)
    empty = tmp_path / "empty.msgpack"
    empty.write_bytes(b"")
    with pytest.raises(ValueError):
        files_lib.load_model(empty)


def test_checkpoint_foreign_msgpack(params, tmp_path):
    cases = {
        "map": msgpack.packb({"hello": [1, 2, 3], "format": "other"}),
        "list": msgpack.packb([1, 2, 3]),
        "int": msgpack.packb(7),
        "random": np.random.default_rng(0).bytes(256),
    }
    for name, blob in cases.items():
        p = tmp_path / f"{name}.msgpack"
        p.write_bytes(blob)
        with pytest.raises(ValueError):
            files_lib.load_model(p)
    # right format tag, wrong version / missing fields / non-finite weights: in the format written
    # now (4) and in a GNN checkpoint of version 2, which the one reader also reads
    path = files_lib.save_model(tmp_path / "ok.msgpack", M.GNN(CFG, N), params, scene=None, cost=TCFG.cost)
    v2 = _write_v2(tmp_path / "ok2.msgpack", params, CFG, scene=None, cost=TCFG.cost)
    for ok, fields in ((path, ("kind", "model", "scene", "cost")), (v2, ("model_config", "scene", "cost"))):
        state = msgpack.unpackb(ok.read_bytes(), raw=False, strict_map_key=False)
        v9 = dict(state, version=9)
        (tmp_path / "v9.msgpack").write_bytes(msgpack.packb(v9))
        with pytest.raises(ValueError, match="version 9 is not supported"):
            files_lib.load_model(tmp_path / "v9.msgpack")
        for field in fields:
            damaged = dict(state, payload={k: v for k, v in state["payload"].items() if k != field})
            (tmp_path / "damaged.msgpack").write_bytes(msgpack.packb(damaged))
            with pytest.raises(ValueError, match="damaged"):
                files_lib.load_model(tmp_path / "damaged.msgpack")
        bad = json.dumps(dict(TCFG.cost.to_dict(), reduction="max"))
        bad_cost = dict(state, payload=dict(state["payload"], cost=bad))
        (tmp_path / "badcost.msgpack").write_bytes(msgpack.packb(bad_cost))
        with pytest.raises(ValueError, match="damaged.*reduction"):
            files_lib.load_model(tmp_path / "badcost.msgpack")
    # version 3 (the same payload, written for baselines only before the GNN shared the format) reads
    (tmp_path / "v3.msgpack").write_bytes(msgpack.packb(dict(state_of(path), version=3)))
    _assert_trees_bit_equal(files_lib.load_model(tmp_path / "v3.msgpack").params, params)
    nan_params = jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), params)
    files_lib.save_model(tmp_path / "nan.msgpack", M.GNN(CFG, N), nan_params, scene=None, cost=TCFG.cost)
    _write_v2(tmp_path / "nan2.msgpack", nan_params, CFG, scene=None, cost=TCFG.cost)
    for name in ("nan.msgpack", "nan2.msgpack"):
        with pytest.raises(ValueError, match="not finite"):
            files_lib.load_model(tmp_path / name)


def state_of(path):
    return msgpack.unpackb(path.read_bytes(), raw=False, strict_map_key=False)


def _write_v2(path, params, config, *, scene, cost, extra=None):
    """A GNN checkpoint as soijax wrote it before every kind shared one format (version 2)."""
    payload = {
        "model_config": json.dumps(dataclasses.asdict(config)),
        "scene": json.dumps(None if scene is None else scene.to_dict()),
        "cost": json.dumps(cost.to_dict()),
        "extra": json.dumps(extra or {}),
        "params": jax.tree.map(np.asarray, params),
    }
    return write_msgpack(path, "soijax-checkpoint", 2, payload)


def test_version_2_checkpoint_reads_as_the_gnn_bit_exactly(params, tmp_path):
    path = _write_v2(tmp_path / "v2.msgpack", params, _CKPT_CFG, scene=SCENE, cost=_CKPT_COST, extra={"epoch": 3})
    ck = files_lib.load_model(path)
    _assert_trees_bit_equal(ck.params, params)
    assert ck.model == M.GNN(_CKPT_CFG, SCENE.n_particles)  # the particle count from the scene
    assert ck.scene == SCENE and ck.cost == _CKPT_COST and ck.extra == {"epoch": 3}
    sceneless = files_lib.load_model(_write_v2(tmp_path / "s.msgpack", params, CFG, scene=None, cost=_CKPT_COST))
    assert sceneless.scene is None and sceneless.model == M.GNN(CFG, 128)


def test_checkpoint_cost_recorded_before_chamfer_reads_as_squared(params, tmp_path):
    # checkpoints written before CostConfig.chamfer existed were trained with the squared Chamfer
    path = files_lib.save_model(tmp_path / "c.msgpack", M.GNN(CFG, N), params, scene=None, cost=TCFG.cost)
    assert files_lib.load_model(path).cost == TCFG.cost and TCFG.cost.chamfer == "euclidean"
    state = msgpack.unpackb(path.read_bytes(), raw=False, strict_map_key=False)
    old_cost = {k: v for k, v in TCFG.cost.to_dict().items() if k != "chamfer"}
    old = dict(state, payload=dict(state["payload"], cost=json.dumps(old_cost)))
    (tmp_path / "old.msgpack").write_bytes(msgpack.packb(old))
    assert files_lib.load_model(tmp_path / "old.msgpack").cost == dataclasses.replace(TCFG.cost, chamfer="squared")


def test_train_config_cost_is_the_planners():
    # one cost for training and planning: what a model learns is what the planner minimises
    assert T.TrainConfig().cost == costs.CostConfig()


def test_checkpoint_without_a_scene_round_trips_as_none(params, tmp_path):
    path = files_lib.save_model(tmp_path / "c.msgpack", M.GNN(CFG, N), params, scene=None, cost=TCFG.cost)
    ck = files_lib.load_model(path)
    assert ck.scene is None and ck.cost == TCFG.cost


def test_version_1_checkpoint_is_refused_with_what_to_do(params, tmp_path):
    """A version-1 file (the format before scene and cost were recorded) says what it is and what to do."""
    v1 = {
        "format": "soijax-checkpoint",
        "version": 1,
        "model_config": json.dumps(dataclasses.asdict(CFG)),
        "extra": json.dumps({"epoch": 0}),
        "params": jax.tree.map(np.asarray, params),
    }
    path = tmp_path / "old.msgpack"
    from flax import serialization

    path.write_bytes(serialization.msgpack_serialize(v1))
    with pytest.raises(ValueError) as err:
        files_lib.load_model(path)
    msg = str(err.value)
    assert str(path) in msg and "version-1 soijax checkpoint" in msg  # what it is
    assert "scene" in msg and "cost" in msg and "not read" in msg  # why it is not read
    assert "soijax train" in msg  # what to do


def test_checkpoint_of_another_kind_names_both(params, tmp_path):
    path = write_msgpack(tmp_path / "state.msgpack", "soijax-train-state", 2, {"epoch": 0})
    with pytest.raises(ValueError, match="not a checkpoint.*'soijax-train-state'"):
        files_lib.load_model(path)


def test_bfloat16_products_stay_close_to_float32(params, state, action):
    """compute_dtype="bfloat16" runs the same parameters with bf16 products and f32 sums."""
    full, _ = _predict(params, state, action)
    half, _ = M.predict_motion(dataclasses.replace(CFG, compute_dtype="bfloat16"), params, state, action)
    assert half.dtype == full.dtype == jnp.float32
    scale = float(jnp.max(jnp.abs(full)))
    err = float(jnp.max(jnp.abs(half - full)))
    assert 0 < err < 0.05 * scale  # rounded (not the float32 program), but close
    with pytest.raises(ValueError, match="compute_dtype"):
        M.ModelConfig(compute_dtype="float16")


def test_bfloat16_keeps_activations_in_bfloat16(params, state, action):
    """The edge-sized activations (most of a GPU's memory traffic) are bf16 in bf16 mode.

    Products come out of ``dot_general`` in float32 and are rounded at once (XLA fuses the
    rounding into the product), and the 12-slot sum is taken in float32; those two are the
    only float32 edge-sized values allowed."""
    node, edge, g = M.features(CFG, state, action)
    bf = dataclasses.replace(CFG, compute_dtype="bfloat16")
    jaxpr = jax.make_jaxpr(lambda p: M.ParticleGNN(bf).apply({"params": p}, node, edge, g.senders, g.mask))(params)
    edge_shaped = [
        v.aval
        for eqn in jaxpr.jaxpr.eqns
        for v in eqn.outvars
        if v.aval.shape[:2] == (N, CFG.max_neighbors)
        and v.aval.shape[-1] == CFG.hidden
        and eqn.primitive.name not in ("dot_general", "convert_element_type")
    ]
    assert edge_shaped and all(a.dtype == jnp.bfloat16 for a in edge_shaped)


def test_onehot_gather_is_the_indexed_gather_with_a_dense_gradient():
    """``ModelConfig.gather="onehot"``: the same step and the same gradients (w.r.t. actions,
    particles and parameters) as the indexed gather, whose gradient is a scatter-add."""
    cfg = M.ModelConfig(hidden=16)
    n = 24
    params = M.init_params(cfg, jax.random.PRNGKey(0), n)
    t = jnp.linspace(0, 2 * jnp.pi, n, endpoint=False)
    pts = jnp.stack([0.05 * jnp.cos(t), 0.05 * jnp.sin(t), 0.01 * jnp.sin(3 * t)], -1)
    grippers = jnp.array([[0.05, 0, 0, 0], [-0.05, 0, 0, 0.0]])

    def value_and_grads(c):
        def loss(params, a, p):
            return jnp.sum(jnp.sin(50 * M.step(c, params, M.DynState(p[None], grippers), a).current))

        return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))(params, 0.01 * jnp.arange(8.0) / 8, pts)

    ref = value_and_grads(cfg)
    got = value_and_grads(dataclasses.replace(cfg, gather="onehot"))
    for r, g in zip(jax.tree.leaves(ref), jax.tree.leaves(got)):
        np.testing.assert_allclose(np.asarray(g), np.asarray(r), rtol=1e-4, atol=1e-4 * float(jnp.abs(r).max()) + 1e-9)
    # the dense gradient really is used: the one-hot product, not a scatter, in the backward program
    hlo = (
        jax.jit(jax.grad(lambda p: jnp.sum(M.gather(p, jnp.array([[1, 0], [0, 1]]), "onehot"))))
        .lower(pts[:2])
        .as_text()
    )
    assert "scatter" not in hlo and "dot" in hlo
    with pytest.raises(ValueError, match="ModelConfig.gather"):
        M.ModelConfig(gather="sparse")
