"""Mass-spring baseline: a differentiable mass-spring model of the loop, after Makiyeh et al. (2022).

As in Makiyeh et al., the model is built from the object observed: its nodes are the
observed points, its springs' rest lengths the distances seen, so its rest shape is the
shape it starts from.

State. :func:`~soijax.models.ring.ring_nodes` orders the observed particles into ``m``
ring nodes; springs join ring neighbours (structural, span 1) and nodes two apart
(bending, span 2; ``MSMConfig.spans`` may add longer ones sharing the bending stiffness),
rest lengths measured on the observation. Velocities start at zero (the dataset's frames
are settled). Each gripper holds its handle node (:func:`~soijax.models.ring.handle_nodes`)
and the nodes within ``handle_reach`` mean spring lengths of it rigidly, as the simulator
welds a handle link: that stretch lets the gripper's yaw turn the loop, and a reach in node
spacings holds the same share of the ring on every object.

Step. The grippers move by the action (poses add), interpolated over the first
``move_fraction`` of the ``substeps`` as the simulator interpolates its mocap targets; held
nodes follow rigidly (translation and yaw). Free nodes feel Hookean springs
``f = k (|d| - s·L0) d/|d|``, gravity ``-γ_g·g·e_z`` and viscous damping, per unit mass.
The remaining substeps settle with a damping of their own, so the fit decides how far one
control period relaxes; velocities are zeroed at the end (``keep_velocity=False``) so a
stepped state and one built from the frame it predicts have the same form.

Integrator: symplectic Euler with implicit damping, ``v ← (v + h·a(x)) / (1 + h·c)``,
``x ← x + h·v``: bounded energy, exact momentum, one force evaluation a substep (cheap under
the planner's ``vmap``), stable for any damping. It is stable while ``h² Σ_s k_s < 1``
(Gershgorin on the springs' Jacobian blocks), which the parametrisation enforces: each
family's ``k = 1 / (1/k_θ + 1/k_max)``, ``k_max = stability / (S·h²)`` for ``S`` families.
A quasi-static step depends only on the ratio of gravity to stiffness, so the fitted
gravity scale absorbs what the bound takes from a stiff rim.

Parameters (log-space): ``log_stiffness`` and ``log_bending`` (``k_θ``, 1/s²),
``log_damping`` and ``log_settle_damping`` (1/s), ``log_gravity`` (the scale ``γ_g``) and
``log_rest_scale`` (``s``); initially a stiff rim, gravity and rest lengths as observed.
Points: :func:`~soijax.models.ring.ring_particles` of the nodes. What the shipped fits
found is in benchmarks/RESULTS.md ("Baselines' fits").
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from soijax.models import training
from soijax.models.gnn import DynState, apply_action
from soijax.models.registry import register
from soijax.models.ring import handle_nodes, ring_nodes, ring_particles
from soijax.models.training import FITTING, TrainConfig, TrainResult


@dataclasses.dataclass(frozen=True)
class MSMConfig:
    """Mass-spring model settings.

    Attributes:
      nodes: ring nodes ``m``.
      spans: node spans of the spring families: the first is structural, the others
        bending (sharing one stiffness). Default ``(1, 2)``: neighbours and nodes two apart.
      substeps: integration substeps per control step.
      move_fraction: fraction of the substeps over which the grippers move; the rest settle.
      period: time one control step spans, s (the simulator's action period).
      handle_reach: nodes within this many mean structural spring lengths (of the
        observed ring) of a gripper follow it; the nearest node always does.
      gravity: gravitational acceleration, m/s² (0 turns gravity off).
      stability: bound on ``h²·Σ k`` over the spring families (see the module docstring); < 1.
      keep_velocity: keep the nodes' velocities at the end of a step (default: zero them).
      init_stiffness, init_bending: initial ``k_θ`` of the structural and bending springs, 1/s².
      init_damping, init_settle_damping: initial damping of the move and settle phases, 1/s.
    """

    nodes: int = 24
    spans: tuple = (1, 2)
    substeps: int = 32
    move_fraction: float = 0.5
    period: float = 0.1
    handle_reach: float = 1.05
    gravity: float = 9.81
    stability: float = 0.9
    keep_velocity: bool = False
    init_stiffness: float = 2e4
    init_bending: float = 2e3
    init_damping: float = 10.0
    init_settle_damping: float = 40.0

    def __post_init__(self):
        if self.nodes < 5:
            raise ValueError(f"MSMConfig.nodes must be >= 5, got {self.nodes}")
        if self.substeps < 1:
            raise ValueError(f"MSMConfig.substeps must be >= 1, got {self.substeps}")
        spans = tuple(self.spans)
        valid = all(1 <= s and 2 * s < self.nodes for s in spans) and len(set(spans)) == len(spans)
        if not spans or spans[0] != 1 or not valid:
            raise ValueError(
                f"MSMConfig.spans must start with 1 and hold distinct spans in [1, nodes/2), got {self.spans}"
            )
        if not 0 < self.move_fraction <= 1:
            raise ValueError(f"MSMConfig.move_fraction must lie in (0, 1], got {self.move_fraction}")
        if not self.period > 0:
            raise ValueError(f"MSMConfig.period must be positive, got {self.period}")
        if self.handle_reach < 0:
            raise ValueError(f"MSMConfig.handle_reach must be >= 0, got {self.handle_reach}")
        if self.gravity < 0:
            raise ValueError(f"MSMConfig.gravity must be >= 0, got {self.gravity}")
        if not 0 < self.stability < 1:
            raise ValueError(f"MSMConfig.stability must lie in (0, 1), got {self.stability}")
        for name in ("init_stiffness", "init_bending", "init_damping", "init_settle_damping"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MSMConfig.{name} must be positive, got {getattr(self, name)}")

    @property
    def dt(self) -> float:
        """The substep ``h``, s."""
        return self.period / self.substeps

    @property
    def move_substeps(self) -> int:
        return max(1, min(self.substeps, round(self.move_fraction * self.substeps)))


class MSMState(NamedTuple):
    """A mass-spring state (one scene).

    Attributes:
      nodes: (m, 3) node positions, m.
      velocities: (m, 3) node velocities, m/s.
      rest: (S, m) rest length of the spring from node ``i`` to node ``i + spans[s]``, m.
      held: (m,) bool, the node follows a gripper.
      owner: (m,) int, the gripper a held node follows (meaningless for free nodes).
      offsets: (m, 3) a held node's position in its gripper's frame (yaw only), m.
      grippers: (2, 4) gripper poses ``(x, y, z, yaw)``.
    """

    nodes: jax.Array
    velocities: jax.Array
    rest: jax.Array
    held: jax.Array
    owner: jax.Array
    offsets: jax.Array
    grippers: jax.Array


class Coefficients(NamedTuple):
    """The physical coefficients one step uses, per unit node mass.

    Attributes:
      stiffness: (S,) spring constant of each span family, 1/s² (already bounded).
      damping: () move-phase damping, 1/s.
      settle_damping: () settle-phase damping, 1/s.
      gravity: (3,) gravitational acceleration, m/s².
      rest_scale: () factor on every rest length.
    """

    stiffness: jax.Array
    damping: jax.Array
    settle_damping: jax.Array
    gravity: jax.Array
    rest_scale: jax.Array


def _lengths(d: jax.Array) -> jax.Array:
    # the same expression for rest lengths and current lengths, so that a state at its
    # rest shape feels exactly zero spring force; the epsilon keeps the gradient finite
    return jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-12)


def spring_lengths(x: jax.Array, spans: tuple) -> jax.Array:
    """(S, m) length of the spring from node ``i`` to node ``i + s`` of ring ``x`` (m, 3), per span ``s``."""
    return jnp.stack([_lengths(jnp.roll(x, -s, axis=0) - x) for s in spans])


def spring_accelerations(x: jax.Array, rest: jax.Array, stiffness: jax.Array, spans: tuple) -> jax.Array:
    """(m, 3) spring force per unit mass on each node of ring ``x`` (m, 3).

    ``rest`` (S, m), ``stiffness`` (S,): the spring from ``i`` to ``i + s`` pulls ``i``
    by ``k (|d| - L0) d/|d|`` and ``i + s`` by the opposite (so momentum is conserved).
    """
    acc = jnp.zeros_like(x)
    for j, s in enumerate(spans):  # a few span families, unrolled at trace time
        d = jnp.roll(x, -s, axis=0) - x
        length = _lengths(d)
        f = (stiffness[j] * (length - rest[j]) / length)[:, None] * d
        acc = acc + f - jnp.roll(f, s, axis=0)
    return acc


def spring_energy(x: jax.Array, rest: jax.Array, stiffness: jax.Array, spans: tuple) -> jax.Array:
    """() elastic energy per unit mass, ``Σ ½ k (|d| - L0)²``, whose negative gradient is
    :func:`spring_accelerations`."""
    return 0.5 * jnp.sum(stiffness[:, None] * (spring_lengths(x, spans) - rest) ** 2)


def substep(x, v, rest, held, target, stiffness, damping, gravity, h, spans):
    """One semi-implicit Euler substep with implicit damping; held nodes are put at ``target``.

    x, v, target: (m, 3); rest: (S, m); held: (m,) bool; stiffness: (S,); damping: ();
    gravity: (3,); h: the substep, s. Returns (x, v) after the substep.
    """
    x = jnp.where(held[:, None], target, x)
    a = spring_accelerations(x, rest, stiffness, spans) + gravity
    v = (v + h * a) / (1 + h * damping)
    v = jnp.where(held[:, None], 0.0, v)
    return x + h * v, v


def integrate(x, v, rest, held, targets_at, coef: Coefficients, h: float, n: int, n_move: int, spans: tuple):
    """``n`` substeps from ``(x, v)`` (m, 3): move-phase damping for the first ``n_move``,
    settle damping after; held nodes at ``targets_at(i)`` (m, 3) in substep ``i``."""
    rest = rest * coef.rest_scale

    def body(i, xv):
        damping = jnp.where(i < n_move, coef.damping, coef.settle_damping)
        return substep(*xv, rest, held, targets_at(i), coef.stiffness, damping, coef.gravity, h, spans)

    return jax.lax.fori_loop(0, n, body, (x, v))


def _rotate_z(p: jax.Array, yaw: jax.Array) -> jax.Array:
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1], p[..., 2]], axis=-1)


def held_positions(grippers: jax.Array, owner: jax.Array, offsets: jax.Array) -> jax.Array:
    """(m, 3) where each node would be if it moved rigidly with its gripper (grippers (2, 4))."""
    g = grippers[owner]
    return g[:, :3] + _rotate_z(offsets, g[:, 3])


def coefficients(config: MSMConfig, params) -> Coefficients:
    """The bounded physical coefficients of ``params`` (see the module docstring)."""
    k_max = config.stability / (len(config.spans) * config.dt**2)
    k = jnp.exp(jnp.stack([params["log_stiffness"]] + [params["log_bending"]] * (len(config.spans) - 1)))
    g = config.gravity * jnp.exp(params["log_gravity"])
    zero = jnp.zeros_like(g)
    return Coefficients(
        stiffness=k * k_max / (k + k_max),
        damping=jnp.exp(params["log_damping"]),
        settle_damping=jnp.exp(params["log_settle_damping"]),
        gravity=jnp.stack([zero, zero, -g]),
        rest_scale=jnp.exp(params["log_rest_scale"]),
    )


@register
@dataclasses.dataclass(frozen=True)
class MassSpring:
    """The mass-spring model (module docstring) as a :class:`~soijax.models.base.PlanningModel`.

    Attributes:
      config: the :class:`MSMConfig`.
      n_particles: particles :meth:`points` returns (the dataset's particle count).
    """

    config: MSMConfig = MSMConfig()
    n_particles: int = 64
    kind = "msm"

    @property
    def history(self) -> int:
        return 1

    def init_params(self, key: jax.Array) -> dict:
        """Plausible physical values (module docstring); ``key`` is unused (nothing is random)."""
        c = self.config
        p = {
            "log_stiffness": c.init_stiffness,
            "log_bending": c.init_bending,
            "log_damping": c.init_damping,
            "log_settle_damping": c.init_settle_damping,
            "log_gravity": 1.0,
            "log_rest_scale": 1.0,
        }
        return {k: jnp.asarray(math.log(v), jnp.float32) for k, v in p.items()}

    def state(self, obs: DynState) -> MSMState:
        """The model's state from an observation: ring nodes at rest, rest lengths as observed."""
        c = self.config
        x = ring_nodes(obs.current, c.nodes)
        grippers = obs.grippers.astype(x.dtype)
        handles = handle_nodes(x, grippers)
        idx = jnp.arange(c.nodes)
        dist = jnp.linalg.norm(x[:, None, :] - grippers[None, :, :3], axis=-1)  # (m, 2)
        owner = jnp.where(idx == handles[1], 1, jnp.where(idx == handles[0], 0, jnp.argmin(dist, axis=1)))
        rest = spring_lengths(x, tuple(c.spans))
        held = (jnp.min(dist, axis=1) <= c.handle_reach * jnp.mean(rest[0])) | (idx == handles[0]) | (idx == handles[1])
        g = grippers[owner]
        offsets = _rotate_z(x - g[:, :3], -g[:, 3])
        return MSMState(x, jnp.zeros_like(x), rest, held, owner, offsets, grippers)

    def step(self, params, state: MSMState, action: jax.Array) -> MSMState:
        """One control step (module docstring); differentiable in ``params`` and ``action``."""
        c = self.config
        g0 = state.grippers
        g1 = apply_action(g0, action.astype(g0.dtype))
        n_move = c.move_substeps

        def targets_at(i):
            s = jnp.minimum(1.0, (i + 1) / n_move).astype(g0.dtype)
            return held_positions(g0 + s * (g1 - g0), state.owner, state.offsets)

        coef = jax.tree.map(lambda a: a.astype(g0.dtype), coefficients(c, params))
        x, v = integrate(
            state.nodes,
            state.velocities,
            state.rest,
            state.held,
            targets_at,
            coef,
            c.dt,
            c.substeps,
            n_move,
            tuple(c.spans),
        )
        if not c.keep_velocity:
            v = jnp.zeros_like(v)
        return state._replace(nodes=x, velocities=v, grippers=g1)

    def points(self, state: MSMState) -> jax.Array:
        return ring_particles(state.nodes, self.n_particles)

    def target_points(self, target: jax.Array) -> jax.Array:
        return target

    def grippers(self, state: MSMState) -> jax.Array:
        return state.grippers


# the shipped models' fit: converged on each object's dataset (see fit_dataset)
FIT = dataclasses.replace(FITTING, epochs=40, batch_size=32, learning_rate=0.1, windows_per_epoch=1024, eval_windows=0)


def fit_dataset(
    path_to_dataset, out_path, config: MSMConfig = MSMConfig(), fit: TrainConfig = FIT, progress: bool = True
) -> TrainResult:
    """Fit :class:`MassSpring` on a dataset and write its model file
    (:func:`~soijax.models.training.train_dataset`), recording the fitted coefficients."""
    return training.train_dataset(
        lambda ds, n: MassSpring(config, n),
        path_to_dataset,
        out_path,
        fit,
        progress,
        extra_of=lambda model, result, data: {"params": {k: float(v) for k, v in result.params.items()}},
    )


__all__ = [
    "Coefficients",
    "FIT",
    "MSMConfig",
    "MSMState",
    "MassSpring",
    "coefficients",
    "fit_dataset",
    "held_positions",
    "integrate",
    "spring_accelerations",
    "spring_energy",
    "spring_lengths",
    "substep",
]
