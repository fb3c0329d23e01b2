"""Planning problems whose answers are known: what the planner's tests hold it to, and what its
tolerance benchmarks (``benchmarks/tolerance_*.py``) measure the float32 bounds of.

* :class:`LQ`: a linear system ``x_{t+1} = A x_t + B a_t`` (``x`` ∈ R^12, not the grippers:
  the planner takes the grippers separately, for the constraints) with the quadratic stage
  cost ``‖x_t − y_t‖²`` towards a target trajectory ``y``, whose unconstrained optimum is a
  linear least-squares problem solved in closed form, well inside the feasible set.
* The gripper problem: ``g_{t+1} = g_t + a_t`` (:func:`grip_dynamics`, :func:`grip_cost`) from
  :data:`GRIPPERS`, with :data:`ADVERSARIAL` targets beyond the distance bounds.
* :data:`CLOSED_LOOP`: the small randomly initialised GNN, planner and cost of the closed loop
  on the MJX scene.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from soijax.constraints import Bounds
from soijax.costs import CostConfig
from soijax.models.gnn import ModelConfig
from soijax.planning.mpc import PlannerConfig

BOUNDS = Bounds()
LQ_T = 3  # horizon of the linear problem
LQ_NX = 12  # state size of the linear problem (> 8: the optimum has a non-zero cost)
GRIP_T = 5  # horizon of the gripper problem: enough to reach either distance bound
GRIP_CONFIG = PlannerConfig(horizon=GRIP_T, samples=32, refine=3, lbfgs_steps=8)
GRIPPERS = np.array([[0.13, 0.0, 0.5, 0.1], [-0.13, 0.0, 0.5, -0.2]], np.float32)  # 0.26 apart


class LQ:
    """``x_{t+1} = A x_t + B a_t``, cost ``Σ_t ‖x_t − y_t‖²``, solved in closed form (``a_star``, ``j_star``)."""

    def __init__(self, seed=0):
        rng = np.random.default_rng(seed)
        T, NX = LQ_T, LQ_NX
        w = np.tile(BOUNDS.weights, 1)
        self.A = 0.9 * np.eye(NX) + 0.03 * rng.normal(size=(NX, NX))
        # orthonormal columns, scaled like the action norm: a well-conditioned problem
        self.B = np.linalg.qr(rng.normal(size=(NX, NX)))[0][:, :8] * w * 10
        self.x0 = 0.1 * rng.normal(size=NX)
        a_ref = rng.normal(size=(T, 8))
        a_ref *= 0.2 * BOUNDS.eps / np.linalg.norm(a_ref * w, axis=1, keepdims=True)
        xs, x = [], self.x0
        for t in range(T):
            x = self.A @ x + self.B @ a_ref[t]
            xs.append(x)
        # the reference trajectory plus noise that no action sequence can follow
        self.target = np.stack(xs) + 0.01 * rng.normal(size=(T, NX))
        # x_t = A^t x0 + Σ_{k<t} A^{t-1-k} B a_k: the cost is ‖M a − r‖²
        M = np.zeros((T * NX, T * 8))
        r = np.zeros(T * NX)
        for t in range(T):
            r[t * NX : (t + 1) * NX] = self.target[t] - np.linalg.matrix_power(self.A, t + 1) @ self.x0
            for k in range(t + 1):
                M[t * NX : (t + 1) * NX, k * 8 : (k + 1) * 8] = np.linalg.matrix_power(self.A, t - k) @ self.B
        a_star = np.linalg.lstsq(M, r, rcond=None)[0]
        self.a_star = a_star.reshape(T, 8)
        self.j_star = float(np.sum((M @ a_star - r) ** 2))
        self.grippers = GRIPPERS

        A_j, B_j = jnp.asarray(self.A, jnp.float32), jnp.asarray(self.B, jnp.float32)

        def dynamics(s, a):
            x, t = s
            return A_j @ x + B_j @ a, t + 1

        def stage_cost(s, target):
            x, t = s
            return jnp.sum((x - target[t - 1]) ** 2)

        self.dynamics, self.stage_cost = dynamics, stage_cost
        self.state = (jnp.asarray(self.x0, jnp.float32), jnp.int32(0))

    def cost_np(self, actions):
        """float64 cost of ``actions`` (T, 8) by a plain loop."""
        x, c = self.x0, 0.0
        for t, a in enumerate(np.asarray(actions, np.float64)):
            x = self.A @ x + self.B @ a
            c += np.sum((x - self.target[t]) ** 2)
        return c


_W = jnp.asarray([1.0, 1.0, 1.0, 0.01])


def grip_dynamics(g, a):
    return g + a.reshape(2, 4)


def grip_cost(g, target):
    return jnp.sum(_W * (g - target) ** 2)


def target_at_distance(d, direction=(1.0, 0.0, 0.0), centre=(0.0, 0.0, 0.5), yaw=(0.1, -0.2)):
    """(2, 4) gripper poses ``d`` apart along ``direction`` about ``centre`` (negative: crossed)."""
    u = np.asarray(direction, np.float64)
    u /= np.linalg.norm(u)
    c = np.asarray(centre)
    t = np.zeros((2, 4), np.float32)
    t[0, :3], t[1, :3] = c + 0.5 * d * u, c - 0.5 * d * u
    t[:, 3] = yaw
    return t


# name -> (target, the distance bound it presses against)
ADVERSARIAL = {
    "far_apart": (target_at_distance(1.0), "ub"),
    "far_apart_diagonal": (target_at_distance(0.9, direction=(1.0, 1.0, 0.3), centre=(0.02, -0.03, 0.52)), "ub"),
    "together": (target_at_distance(0.0), "lb"),
    "crossed": (target_at_distance(-0.3), "lb"),  # swap the grippers: they must pass each other
}


class ClosedLoop(NamedTuple):
    n_particles: int
    model: ModelConfig
    planner: PlannerConfig
    cost: CostConfig
    bounds: Bounds


CLOSED_LOOP = ClosedLoop(
    n_particles=32,
    model=ModelConfig(hidden=32, propagation_steps=1, history=2),
    planner=PlannerConfig(samples=16, refine=2, lbfgs_steps=2, horizon=3),
    cost=CostConfig(sinkhorn_iterations=10),
    bounds=BOUNDS,
)


__all__ = [
    "ADVERSARIAL",
    "BOUNDS",
    "CLOSED_LOOP",
    "GRIPPERS",
    "GRIP_CONFIG",
    "GRIP_T",
    "LQ",
    "LQ_NX",
    "LQ_T",
    "ClosedLoop",
    "grip_cost",
    "grip_dynamics",
    "target_at_distance",
]
