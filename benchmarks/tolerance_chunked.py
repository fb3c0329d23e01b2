"""How far apart chunked and whole solves land: the rounding bound behind
``tests/test_closed_loop.py::test_chunked_solves_match_one_vmap``.

The test compares ``Controller.solve_batch`` with ``shooting_batch`` (``lax.map`` over
sample chunks) and ``scene_batch`` (``lax.map`` over scene chunks, with a remainder)
against one ``vmap``. The two programs fuse differently, so float32 rounding differs in
the last bits, and the L-BFGS refinement amplifies that. This script measures, over
``--seeds`` draws of PRNG keys and target offsets (seed 0 is the test's own case):

* the max relative difference of ``shooting_cost``, ``cost`` and ``refined_costs``;
* the max absolute difference of the actions, and the same in the units of the step
  bound (``|Δa·w| / ε``, w the action-norm weights, so yaw counts as arc length);
* whether the shooting's elite sample indices (top ``refine`` of the sample costs)
  are the same (the sample costs are recomputed with the planner's own objective,
  once per ``vmap`` and once per ``lax.map`` chunking, as ``plan`` computes them);
* the float32 noise floor independent of chunking: the whole path again with its
  targets (then, separately, the GNN's weights) scaled by ``1 + 1e-7·N(0, 1)``
  (about one ulp), and how far its actions move.

Run it under XLA's default threading and under one thread, e.g.::

    .venv/bin/python benchmarks/tolerance_chunked.py --json /tmp/tol_default.json
    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 .venv/bin/python benchmarks/tolerance_chunked.py --json /tmp/tol_one.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from soijax import costs
from soijax import sim as sim_lib
from soijax.control import Controller
from soijax.models import gnn as model_lib
from soijax.planning import mpc
from soijax.planning.problems import CLOSED_LOOP as t  # the test's loop: n_particles, model, planner, cost, bounds

B = 3
TEST_OFFSETS = np.array([[0.02, 0, 0], [0, 0.02, 0], [-0.01, 0, 0.01]], np.float32)
SHOOTING_BATCH, SCENE_BATCH = 6, 2


def rest_pose(cache: str):
    if cache and os.path.exists(cache):
        z = np.load(cache)
        return z["particles"], z["grippers"]
    plant = sim_lib.MjxLoop()
    p, g = np.asarray(plant.particles(t.n_particles)), np.asarray(plant.gripper_pose())
    if cache:
        np.savez(cache, particles=p, grippers=g)
    return p, g


def elite_fn(controller: Controller, shooting_batch, scene_batch):
    """(B, refine) elite indices and (B, S) sample costs, computed as ``plan`` computes them."""
    model, planner, bounds, cost = controller.model, controller.planner, controller.bounds, controller.cost

    def one(params, obs, grippers, target, key):
        state, tp = model.state(obs), model.target_points(target)
        dyn = lambda s, a: model.step(params, s, a)  # noqa: E731
        stage = lambda s, y: costs.hybrid(model.points(s), y, cost)  # noqa: E731
        unroll = mpc.resolve_unroll(planner.unroll_horizon)

        def objective(u):
            return mpc.trajectory_cost(
                dyn, stage, state, tp, mpc.feasible_actions(bounds, grippers, u)[0], planner.terminal_only, unroll
            )

        u = mpc._sample_u(key, bounds, planner, grippers.dtype)
        u = u.at[0].set(mpc.unsquash(bounds, jnp.zeros((planner.horizon, 8), grippers.dtype)))  # the warm start
        if shooting_batch is None:
            c = jax.vmap(objective)(u)
        else:
            c = jax.lax.map(objective, u, batch_size=shooting_batch)
        c = jnp.where(jnp.isfinite(c), c, jnp.inf)
        return jax.lax.top_k(-c, planner.refine)[1], c

    if scene_batch is None:
        f = jax.vmap(one, in_axes=(None, 0, 0, 0, 0))
    else:

        def f(params, *scenes):
            return jax.lax.map(lambda s: one(params, *s), scenes, batch_size=scene_batch)

    return jax.jit(f)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=24)
    ap.add_argument("--first-seed", type=int, default=0, help="0 is the test's own case")
    ap.add_argument("--perturbations", type=int, default=2, help="ulp-noise draws of the targets per seed")
    ap.add_argument("--rest-cache", default="/tmp/soijax_tolerance_rest.npz")
    ap.add_argument("--json", default="")
    args = ap.parse_args()

    p_np, g_np = rest_pose(args.rest_cache)
    params = model_lib.init_params(t.model, jax.random.PRNGKey(0), t.n_particles)
    p = jnp.asarray(p_np, jnp.float32)
    state = model_lib.initial_state(p, jnp.asarray(g_np, jnp.float32), t.model.history)
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), state)
    whole_c = Controller(t.model, params, t.planner, t.bounds, t.cost)
    chunk_c = Controller(
        t.model,
        params,
        dataclasses.replace(t.planner, shooting_batch=SHOOTING_BATCH),
        t.bounds,
        t.cost,
        scene_batch=SCENE_BATCH,
    )
    el_whole = elite_fn(whole_c, None, None)
    el_chunk = elite_fn(whole_c, SHOOTING_BATCH, SCENE_BATCH)
    w = np.asarray(t.bounds.weights, np.float64)
    eps = t.bounds.eps

    def rel(a, b):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-30)))

    def act(a, b):
        d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
        return float(d.max()), float((d * w).max() / eps)

    rows = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        if seed == 0:
            offsets, keys = TEST_OFFSETS, jax.random.split(jax.random.PRNGKey(5), B)
        else:
            rng = np.random.default_rng(seed)
            offsets = rng.uniform(-0.02, 0.02, (B, 3)).astype(np.float32)
            keys = jax.random.split(jax.random.PRNGKey(1000 + seed), B)
        targets = p[None] + jnp.asarray(offsets)[:, None]
        whole = whole_c.solve_batch(states, targets, keys)
        whole2 = whole_c.solve_batch(states, targets, keys)
        chunked = chunk_c.solve_batch(states, targets, keys)
        rerun_bitwise = all(np.asarray(x).tobytes() == np.asarray(y).tobytes() for x, y in zip(whole, whole2))
        ew, cw = el_whole(params, states, states.grippers, targets, keys)
        ec, cc = el_chunk(params, states, states.grippers, targets, keys)
        srt = np.sort(np.asarray(cw, np.float64), axis=1)
        k = t.planner.refine
        # how close the ranking came to a flip: the smallest relative gap among the top refine+1 sample costs
        gap = float(np.min(np.diff(srt[:, : k + 1], axis=1) / srt[:, 1 : k + 1]))
        # and the refined candidates: the smallest relative gap between two of them (the test
        # matches them elementwise, which tells the elites apart only while this exceeds twice its rtol)
        rc = np.sort(np.asarray(whole.refined_costs, np.float64), axis=1)
        refined_gap = float(np.min(np.diff(rc, axis=1) / rc[:, 1:]))
        a_abs, a_eps = act(chunked.actions, whole.actions)
        row = dict(
            seed=seed,
            shooting_cost_rel=rel(chunked.shooting_cost, whole.shooting_cost),
            cost_rel=rel(chunked.cost, whole.cost),
            refined_costs_rel=rel(chunked.refined_costs, whole.refined_costs),
            actions_abs=a_abs,
            actions_eps=a_eps,
            elites_equal=bool(np.array_equal(np.asarray(ew), np.asarray(ec))),
            sample_costs_rel=rel(cc, cw),
            sample_costs_bitwise=np.asarray(cc).tobytes() == np.asarray(cw).tobytes(),
            elite_gap_rel=gap,
            refined_gap_rel=refined_gap,
            whole_rerun_bitwise=rerun_bitwise,
            actions_bitwise=np.asarray(chunked.actions).tobytes() == np.asarray(whole.actions).tobytes(),
        )
        rng = np.random.default_rng(10_000 + seed)
        floor_abs, floor_eps, floor_cost = 0.0, 0.0, 0.0
        for _ in range(args.perturbations):
            noisy = targets * (1 + 1e-7 * jnp.asarray(rng.normal(size=targets.shape), jnp.float32))
            pert = whole_c.solve_batch(states, noisy, keys)
            fa, fe = act(pert.actions, whole.actions)
            floor_abs, floor_eps = max(floor_abs, fa), max(floor_eps, fe)
            floor_cost = max(floor_cost, rel(pert.cost, whole.cost))
        # the same for ulp noise in the GNN's weights (rounding inside the network, as another XLA might round)
        pfloor_eps, pfloor_all, pswitch = 0.0, [], False
        for _ in range(args.perturbations):
            whole_c.params = jax.tree.map(
                lambda x: x * (1 + 1e-7 * jnp.asarray(rng.normal(size=x.shape), x.dtype)), params
            )
            pert = whole_c.solve_batch(states, targets, keys)
            pfloor_all.append(act(pert.actions, whole.actions)[1])
            # a jump rather than a drift: another refined candidate won
            pswitch = pswitch or bool(
                np.any(np.argmin(np.asarray(pert.refined_costs), -1) != np.argmin(np.asarray(whole.refined_costs), -1))
            )
            pfloor_eps = max(pfloor_eps, pfloor_all[-1])
        whole_c.params = params
        row.update(
            floor_actions_abs=floor_abs,
            floor_actions_eps=floor_eps,
            floor_cost_rel=floor_cost,
            floor_params_actions_eps=pfloor_eps,
            floor_params_actions_eps_each=pfloor_all,
            floor_params_candidate_switch=pswitch,
        )
        rows.append(row)
        print(json.dumps(row), flush=True)

    keys_max = [
        "shooting_cost_rel",
        "cost_rel",
        "refined_costs_rel",
        "actions_abs",
        "actions_eps",
        "sample_costs_rel",
        "floor_actions_abs",
        "floor_actions_eps",
        "floor_cost_rel",
        "floor_params_actions_eps",
    ]
    summary = {k: max(r[k] for r in rows) for k in keys_max}
    summary.update(
        elites_equal_all=all(r["elites_equal"] for r in rows),
        min_elite_gap_rel=min(r["elite_gap_rel"] for r in rows),
        min_refined_gap_rel=min(r["refined_gap_rel"] for r in rows),
        whole_rerun_bitwise_all=all(r["whole_rerun_bitwise"] for r in rows),
        actions_bitwise_seeds=sum(r["actions_bitwise"] for r in rows),
        seeds=len(rows),
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        affinity=len(os.sched_getaffinity(0)),
        jax=jax.__version__,
    )
    print("SUMMARY", json.dumps(summary, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(summary=summary, rows=rows), f, indent=1)


if __name__ == "__main__":
    main()
