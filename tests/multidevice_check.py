"""Sharded against single-device results on forced CPU devices; run by tests/test_distributed.py.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python tests/multidevice_check.py OUT.json [PART ...]

PART is ``generate``, ``train`` or ``plan`` (all three by default). Every part computes
the same thing with ``devices=1`` (the single-device code) and with all devices, and
writes the largest differences (and timings) to OUT.json; the test asserts on them.
Tiny configurations: the time is XLA compilation (the persistent cache of
tests/conftest.py is used, so a second run is much faster).
"""

import json
import os
import sys
import tempfile
import time

import jax

jax.config.update("jax_compilation_cache_dir", os.environ.get("SOIJAX_JAX_CACHE", "/tmp/soijax_jax_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402


def _maxdiff(a, b) -> float:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    return max(
        float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)), initial=0.0))
        for x, y in zip(la, lb)
    )


def synthetic_episodes(E: int = 6, F: int = 5, N: int = 16, seed: int = 0):
    """(particles (E, F, N, 3), grippers, actions, ring (N, 3)): a jittered ring, for the training checks."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 2 * np.pi, N, endpoint=False)
    ring = np.stack([0.1 * np.cos(t), 0.1 * np.sin(t), np.zeros(N)], 1)
    particles = (ring + 0.003 * rng.normal(size=(E, F, N, 3))).astype(np.float32)
    grippers = np.zeros((E, F, 2, 4), np.float32)
    grippers[..., 0, :3], grippers[..., 1, :3] = particles[:, :, 0], particles[:, :, N // 2]
    actions = (0.005 * rng.normal(size=(E, F - 1, 8))).astype(np.float32)
    return particles, grippers, actions, ring


def check_generate() -> dict:
    from soijax.data import GenerateConfig, generate, load_dataset
    from soijax.scene import LoopParams

    # 5 episodes in chunks of 4: the sharded call pads 4 -> 4 and 1 -> 4 (vmap width 1, 4 devices)
    cfg = GenerateConfig(
        n_episodes=5,
        actions_per_episode=2,
        n_particles=8,
        seed=3,
        batch_size=4,
        backend="mjx",
        loop=LoopParams(n_links=8),
        vmap_width=1,
    )
    d = tempfile.mkdtemp(prefix="soijax_md_")
    generate(cfg, os.path.join(d, "one"), progress=False, devices=1)
    generate(cfg, os.path.join(d, "all"), progress=False, devices=0)
    a, b = load_dataset(os.path.join(d, "one")), load_dataset(os.path.join(d, "all"))
    meta = json.load(open(os.path.join(d, "all", "meta.json")))
    return {
        "max_abs": {k: _maxdiff(v, getattr(b, k)) for k, v in a.arrays().items()},
        "equal": all(np.array_equal(v, getattr(b, k)) for k, v in a.arrays().items()),
        "devices": meta.get("devices"),
        "one_devices": json.load(open(os.path.join(d, "one", "meta.json"))).get("devices"),
    }


def check_train() -> dict:
    import dataclasses

    from soijax.models import gnn as M
    from soijax.models import training as T

    particles, grippers, actions, _ = synthetic_episodes()
    E, F, N = particles.shape[:3]
    mcfg = M.ModelConfig(hidden=16, propagation_steps=1, history=2)
    # batch 6 over 4 devices: two zero-weight windows pad it; eval batch 5 likewise
    tcfg = T.TrainConfig(
        epochs=2,
        batch_size=6,
        learning_rate=1e-3,
        eval_batch=5,
        devices=1,
        cost=dataclasses.replace(T.TrainConfig().cost, sinkhorn_iterations=5),
    )
    r1 = T.train(M.GNN(mcfg, N), particles, grippers, actions, tcfg, progress=False)
    r4 = T.train(M.GNN(mcfg, N), particles, grippers, actions, dataclasses.replace(tcfg, devices=0), progress=False)

    # one loss and gradient, sharded against single-device
    import optax

    from soijax import distributed as dist
    from soijax.data import windows
    from soijax.models.parallel import make_sharded_steps

    params = M.init_params(mcfg, jax.random.PRNGKey(0), N)
    data = T.device_data(particles, grippers, actions, mcfg.history)
    idx = windows(np.arange(E), F, 1)[:7]
    w = np.ones(7, np.float32)
    _, ev1 = T.make_steps(M.GNN(mcfg, N), tcfg, optax.adam(1e-3))
    mesh = dist.make_mesh(0)
    _, ev4 = make_sharded_steps(M.GNN(mcfg, N), tcfg, optax.adam(1e-3), mesh)
    l1 = float(ev1(params, data, jnp.asarray(idx), jnp.asarray(w)))
    l4 = float(ev4(dist.replicate(params, mesh), dist.replicate(data, mesh), idx, w))
    return {
        "train_loss": [[h["train"] for h in r1.history], [h["train"] for h in r4.history]],
        "val_loss": [[h["val"] for h in r1.history], [h["val"] for h in r4.history]],
        "params_max_abs": _maxdiff(r1.params, jax.device_get(r4.params)),
        "eval_loss": [l1, l4],
        "n_devices": mesh.size,
    }


def check_plan() -> dict:
    from soijax.control import Controller
    from soijax.control.sharded import ShardedController
    from soijax.models import gnn as M
    from soijax.planning import CostConfig, PlannerConfig

    N, B = 16, 6  # 6 scenes over 4 devices: padded to 8, stripped back to 6
    mcfg = M.ModelConfig(hidden=16, propagation_steps=1, history=2)
    ctrl = Controller(
        mcfg,
        M.init_params(mcfg, jax.random.PRNGKey(0), N),
        PlannerConfig(samples=8, refine=2, lbfgs_steps=2, horizon=2, linesearch="none"),
        cost=CostConfig(sinkhorn_iterations=5),
    )
    t = jnp.linspace(0, 2 * jnp.pi, N, endpoint=False)
    p = jnp.stack([0.15 * jnp.cos(t), 0.15 * jnp.sin(t), 0.5 + 0 * t], -1)
    grip = jnp.array([[0.147, 0.0, 0.5, 1.5708], [-0.147, 0.0, 0.5, -1.5708]])
    states = M.DynState(jnp.broadcast_to(p, (B, 2, N, 3)), jnp.broadcast_to(grip, (B, 2, 4)))
    targets = p[None] * jnp.array([0.8, 1.1, 1.0]) + 0.01 * jax.random.normal(jax.random.PRNGKey(1), (B, N, 3))
    keys = jax.random.split(jax.random.PRNGKey(2), B)
    sharded = ShardedController(ctrl)
    r4 = jax.device_get(sharded.solve_batch(states, targets, keys))
    r1 = jax.device_get(ctrl.solve_batch(states, targets, keys))
    # the same per-device share on one device: 2 scenes a call (and the padded last pair)
    per = sharded.n_devices and -(-B // sharded.n_devices)
    pieces = [
        jax.device_get(ctrl.solve_batch(*jax.tree_util.tree_map(lambda x: x[s : s + per], (states, targets, keys))))
        for s in range(0, B, per)
    ]
    r1s = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *pieces)
    return {
        "shape": list(np.shape(r4.actions)),
        "n_devices": sharded.n_devices,
        "traces": sharded.traces,
        "vs_full_batch": {f: _maxdiff(getattr(r1, f), getattr(r4, f)) for f in r1._fields},
        "vs_same_share": {f: _maxdiff(getattr(r1s, f), getattr(r4, f)) for f in r1._fields},
        "rel_cost_vs_full_batch": float(np.max(np.abs(r1.cost - r4.cost) / np.abs(r1.cost))),
    }


def main(argv) -> None:
    out, parts = argv[0], argv[1:] or ["generate", "train", "plan"]
    result = {"devices": len(jax.devices()), "timings": {}}
    for part in parts:
        t0 = time.perf_counter()
        result[part] = globals()[f"check_{part}"]()
        result["timings"][part] = time.perf_counter() - t0
        with open(out, "w") as f:
            json.dump(result, f, indent=1)
    print(json.dumps(result["timings"]))


if __name__ == "__main__":
    main(sys.argv[1:])
