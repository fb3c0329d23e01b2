"""The arithmetic and the sequential chain of one MPC solve, counted (no timing).

Floating-point operations come from XLA's own cost analysis of the compiled pieces
(one GNN step, one stage cost, the objective over the horizon and its gradient),
multiplied by how often one solve evaluates them; the chain is the number of
dependent steps on the critical path. Together with a card's peak rate they give
the lower bounds that ``benchmarks/RESULTS.md`` compares the measured solve with.

    python benchmarks/count_planner.py                  # the paper's configuration
    python benchmarks/count_planner.py --planner.samples 4096
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
from _common import add_config_args, config_from_args, scene

from soijax import constraints as cons
from soijax.control.mpc import particle_cost
from soijax.models import DynState, ModelConfig, init_params, step
from soijax.planning import CostConfig, mpc

PEAKS = {  # dense tensor-core peaks, TFLOP/s (vendor figures: H100 SXM / H200)
    "tf32": 494.7,
    "bf16": 989.4,
    "fp32 (no tensor cores)": 66.9,
}


def flops(f, *args) -> float:
    c = jax.jit(f).lower(*args).compile().cost_analysis()
    c = c[0] if isinstance(c, (list, tuple)) else c
    return float(c.get("flops", 0.0))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_config_args(ap, variants=False)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    cfg, _, _ = config_from_args(args)
    mcfg = ModelConfig(hidden=cfg["hidden"])
    n, T = cfg["particles"], cfg["horizon"]
    params = init_params(mcfg, jax.random.PRNGKey(0), n)
    p, target, grippers = scene(n, jax.random.PRNGKey(1))
    state = DynState(jnp.broadcast_to(p, (mcfg.history,) + p.shape), grippers)
    dyn = lambda s, a: step(mcfg, params, s, a)  # noqa: E731
    cost = particle_cost(CostConfig(sinkhorn_iterations=cfg["sinkhorn"]))
    bounds = cons.Bounds()

    def objective(u):
        return mpc.trajectory_cost(dyn, cost, state, target, mpc.feasible_actions(bounds, grippers, u)[0], False, True)

    u = jnp.zeros((T, 8))
    f_step, f_cost = flops(dyn, state, jnp.zeros(8)), flops(cost, state, target)
    f_obj, f_vg = flops(objective, u), flops(jax.value_and_grad(objective), u)
    S, M, K = cfg["samples"], cfg["refine"], cfg["lbfgs_steps"]
    shooting, refine = S * f_obj, M * (K + 1) * f_vg
    total = shooting + refine + f_obj
    out = {
        "config": cfg,
        "gnn_step_flops": f_step,
        "stage_cost_flops": f_cost,
        "objective_flops": f_obj,
        "value_and_grad_flops": f_vg,
        "solve_flops": total,
        "shooting_flops": shooting,
        "refine_flops": refine,
        # the critical path with a fixed-step L-BFGS: one shooting rollout, then K+1 gradient evaluations
        "chain_gnn_passes": T + (K + 1) * 2 * T,
        "chain_sinkhorn_iterations": (K + 2) * cfg["sinkhorn"],
        "bound_ms": {k: total / (v * 1e12) * 1e3 for k, v in PEAKS.items()},
    }
    print(json.dumps(out, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
