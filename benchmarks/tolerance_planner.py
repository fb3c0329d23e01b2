"""How far apart two float32 paths of ``plan`` land on the gripper problem of
``tests/test_planner.py``: the rounding bounds behind its path-against-path tolerances.

* ``test_plan_is_deterministic_and_jit_matches_eager``: the jitted plan against the same
  plan op by op (eager), over ``--seeds`` draws of PRNG key and target (draw 0 is the
  test's own case): ``shooting_cost`` and ``cost`` (relative), actions (absolute, and
  ``|Δa·w| / ε``), and the float32 floor without any change of path: the jitted plan
  again with its target scaled by ``1 + 1e-7·N(0, 1)`` (about one ulp).
* ``test_returned_cost_is_cost_of_returned_actions``: the returned cost against
  ``trajectory_cost`` of the returned actions (jitted apart), against a Python loop of
  float32 calls, and the poses against float64 numpy, on the four adversarial targets.
* ``test_warm_start_at_the_optimum``: the round trip ``feasible_actions(unsquash(a*))``
  against the float64 ``a*`` of the linear problems of seeds 0.. (seed 0 is the test's).

Run under XLA's default threading and under one thread, e.g.::

    .venv/bin/python benchmarks/tolerance_planner.py --json /tmp/tolp_default.json
    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 .venv/bin/python benchmarks/tolerance_planner.py --json /tmp/tolp_one.json
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from soijax.planning import problems as t  # the test's problems
from soijax.planning.mpc import feasible_actions, plan, trajectory_cost, unsquash


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--perturbations", type=int, default=4)
    ap.add_argument("--json", default="")
    args = ap.parse_args()

    w, eps = np.asarray(t.BOUNDS.weights, np.float64), t.BOUNDS.eps
    g0 = jnp.asarray(t.GRIPPERS)
    warm = jnp.zeros((t.GRIP_T, 8))
    jitted = jax.jit(
        lambda g, target, key, warm: plan(
            t.grip_dynamics, t.grip_cost, g, g, target, key, t.GRIP_CONFIG, t.BOUNDS, warm
        )
    )

    def rel(a, b):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-30)))

    def act(a, b):
        d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
        return float(d.max()), float((d * w).max() / eps)

    rows = []
    rng = np.random.default_rng(0)
    for seed in range(args.seeds):
        if seed == 0:
            target, key = t.ADVERSARIAL["far_apart"][0], jax.random.PRNGKey(3)
        else:
            d = rng.choice([rng.uniform(0.5, 1.5), rng.uniform(-0.1, 0.08)])
            target = t.target_at_distance(
                d,
                direction=rng.normal(size=3),
                centre=rng.normal(size=3) * 0.05 + [0, 0, 0.5],
                yaw=rng.uniform(-1, 1, size=2),
            )
            key = jax.random.PRNGKey(100 + seed)
        target = jnp.asarray(target)
        r1 = jitted(g0, target, key, warm)
        r3 = plan(t.grip_dynamics, t.grip_cost, g0, g0, target, key, t.GRIP_CONFIG, t.BOUNDS, warm)
        a_abs, a_eps = act(r3.actions, r1.actions)
        floor = 0.0
        for _ in range(args.perturbations):
            noisy = target * (1 + 1e-7 * jnp.asarray(rng.normal(size=target.shape), jnp.float32))
            floor = max(floor, act(jitted(g0, noisy, key, warm).actions, r1.actions)[1])
        row = dict(
            seed=seed,
            shooting_cost_rel=rel(r3.shooting_cost, r1.shooting_cost),
            cost_rel=rel(r3.cost, r1.cost),
            actions_abs=a_abs,
            actions_eps=a_eps,
            floor_actions_eps=floor,
            actions_bitwise=np.asarray(r3.actions).tobytes() == np.asarray(r1.actions).tobytes(),
        )
        rows.append(row)
        print(json.dumps(row), flush=True)

    # the returned cost against the cost of the returned actions, three ways
    cost_rows = {}
    tc = jax.jit(lambda target, actions: trajectory_cost(t.grip_dynamics, t.grip_cost, g0, target, actions))
    for name, (target, _) in t.ADVERSARIAL.items():
        res = jitted(g0, jnp.asarray(target), jax.random.PRNGKey(1), warm)
        j = tc(jnp.asarray(target), res.actions)
        g, c = g0, 0.0
        for a in res.actions:
            g = t.grip_dynamics(g, a)
            c += float(t.grip_cost(g, jnp.asarray(target)))
        g64, c64, poses = t.GRIPPERS.astype(np.float64), 0.0, []
        for a in np.asarray(res.actions, np.float64):
            g64 = g64 + a.reshape(2, 4)
            poses.append(g64)
            c64 += np.sum(np.array([1.0, 1.0, 1.0, 0.01]) * (g64 - target) ** 2)
        cost_rows[name] = dict(
            vs_trajectory_cost=rel(res.cost, j),
            vs_loop=rel(res.cost, c),
            vs_f64=rel(res.cost, c64),
            grippers_abs=float(np.abs(np.asarray(res.grippers, np.float64) - np.stack(poses)).max()),
        )
        print(name, json.dumps(cost_rows[name]), flush=True)

    # the warm start's round trip on the linear problems
    trip = []
    for seed in range(args.seeds):
        lq = t.LQ(seed)
        if not np.all(np.linalg.norm(lq.a_star * w, axis=1) < 0.5 * eps):  # the test's premise
            continue
        back = feasible_actions(
            t.BOUNDS, jnp.asarray(lq.grippers), unsquash(t.BOUNDS, jnp.asarray(lq.a_star, jnp.float32))
        )
        trip.append(float(np.abs(np.asarray(back[0], np.float64) - lq.a_star).max()))
    print("round trip abs", trip, flush=True)

    summary = {
        k: max(r[k] for r in rows)
        for k in ("shooting_cost_rel", "cost_rel", "actions_abs", "actions_eps", "floor_actions_eps")
    }
    summary.update(
        actions_bitwise_seeds=sum(r["actions_bitwise"] for r in rows),
        seeds=len(rows),
        cost_max={k: max(v[k] for v in cost_rows.values()) for k in next(iter(cost_rows.values()))},
        round_trip_abs_max=max(trip),
        round_trip_abs_test=trip[0],
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        affinity=len(os.sched_getaffinity(0)),
        jax=jax.__version__,
    )
    print("SUMMARY", json.dumps(summary, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(summary=summary, rows=rows, cost_rows=cost_rows, round_trip=trip), f, indent=1)


if __name__ == "__main__":
    main()
