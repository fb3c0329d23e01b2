"""Two processes on one machine, as two hosts would run: data-parallel training and sharded planning.

    python tests/multihost_check.py OUT_DIR            # starts 2 processes × 2 forced CPU devices

Each process runs ``soijax.distributed.initialize`` from ``SOIJAX_*`` variables (the
same as a two-host run, with ``localhost`` as the coordinator), trains a tiny model
over the 4 global devices and solves a batch of scenes sharded over them, and process
0 writes ``OUT_DIR/multihost.json`` with the single-process reference computed
beforehand by the launcher on 1 device. Run by tests/test_distributed.py only when
``SOIJAX_TEST_MULTIHOST=1`` (it takes a minute or two on two cores).
"""

import json
import os
import socket
import subprocess
import sys


def _problem():
    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np
    from multidevice_check import synthetic_episodes  # the same data as the single-host checks

    from soijax.control import Controller
    from soijax.models import gnn as M
    from soijax.models import training as T
    from soijax.planning import CostConfig, PlannerConfig

    particles, grippers, actions, ring = synthetic_episodes()
    N = particles.shape[2]
    mcfg = M.ModelConfig(hidden=16, propagation_steps=1, history=2)
    tcfg = T.TrainConfig(
        epochs=2,
        batch_size=6,
        learning_rate=1e-3,
        eval_batch=5,
        cost=dataclasses.replace(T.TrainConfig().cost, sinkhorn_iterations=5),
    )

    def ctrl(params):
        planner = PlannerConfig(samples=8, refine=2, lbfgs_steps=2, horizon=2, linesearch="none")
        return Controller(mcfg, params, planner, cost=CostConfig(sinkhorn_iterations=5))

    B = 6
    p = jnp.asarray(ring + np.array([0, 0, 0.5]), jnp.float32)
    grip = jnp.array([[0.1, 0.0, 0.5, 1.5708], [-0.1, 0.0, 0.5, -1.5708]])
    states = M.DynState(jnp.broadcast_to(p, (B, 2, N, 3)), jnp.broadcast_to(grip, (B, 2, 4)))
    targets = p[None] * jnp.array([0.8, 1.1, 1.0]) + 0.01 * jax.random.normal(jax.random.PRNGKey(1), (B, N, 3))
    keys = jax.random.split(jax.random.PRNGKey(2), B)
    return (particles, grippers, actions, mcfg, tcfg), ctrl, (states, targets, keys)


def worker(out_dir):
    from soijax import distributed as dist

    assert dist.initialize()
    import jax
    import numpy as np

    from soijax.control import ShardedController
    from soijax.models import GNN
    from soijax.models import training as T

    (particles, grippers, actions, mcfg, tcfg), ctrl, scenes = _problem()
    r = T.train(GNN(mcfg, particles.shape[2]), particles, grippers, actions, tcfg, progress=False)
    plan = dist.to_host(ShardedController(ctrl(r.params)).solve_batch(*scenes))
    if jax.process_index() == 0:
        with open(os.path.join(out_dir, "multihost.json"), "w") as f:
            json.dump(
                {
                    "processes": jax.process_count(),
                    "devices": len(jax.devices()),
                    "local_devices": len(jax.local_devices()),
                    "val": [h["val"] for h in r.history],
                    "actions": np.asarray(plan.actions).tolist(),
                    "params": [np.asarray(x).ravel()[:50].tolist() for x in jax.tree_util.tree_leaves(r.params)],
                },
                f,
            )


def reference():
    import dataclasses

    import jax
    import numpy as np

    from soijax.models import GNN
    from soijax.models import training as T

    (particles, grippers, actions, mcfg, tcfg), ctrl, scenes = _problem()
    r = T.train(
        GNN(mcfg, particles.shape[2]),
        particles,
        grippers,
        actions,
        dataclasses.replace(tcfg, devices=1),
        progress=False,
    )
    plan = jax.device_get(ctrl(r.params).solve_batch(*scenes))
    return {
        "val": [h["val"] for h in r.history],
        "actions": np.asarray(plan.actions).tolist(),
        "params": [np.asarray(x).ravel()[:50].tolist() for x in jax.tree_util.tree_leaves(r.params)],
    }


def main(out_dir):
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    env = dict(
        os.environ,
        XLA_FLAGS="--xla_force_host_platform_device_count=2",
        JAX_PLATFORMS="cpu",
        SOIJAX_COORDINATOR=f"localhost:{port}",
        SOIJAX_NUM_PROCESSES="2",
    )
    procs = [
        subprocess.Popen([sys.executable, __file__, "--worker", out_dir], env=dict(env, SOIJAX_PROCESS_ID=str(i)))
        for i in range(2)
    ]
    ref = reference()  # one process, one device, while the workers start
    codes = [p.wait(timeout=900) for p in procs]
    assert codes == [0, 0], codes
    got = json.load(open(os.path.join(out_dir, "multihost.json")))
    got["reference"] = ref
    with open(os.path.join(out_dir, "multihost.json"), "w") as f:
        json.dump(got, f)
    print(json.dumps({k: got[k] for k in ("processes", "devices", "local_devices", "val")}), ref["val"])


if __name__ == "__main__":
    if sys.argv[1] == "--worker":
        worker(sys.argv[2])
    else:
        main(sys.argv[1])
