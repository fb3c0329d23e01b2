"""Finite-element baseline: the loop as a closed discrete elastic rod, solved quasi-statically.

The paper's finite-element baseline (after Zhang et al., 2017) models the deformable
object as elements built from the observed shape and predicts its response to the
grippers' motion by minimising elastic energy. For a loop, the natural elements are
those of a *discrete elastic rod* (Bergou et al., 2008): ``m`` ring nodes joined by
``m`` edges, each edge carrying a material frame, with three strains that an isotropic
rod resists:

- **stretch** of each edge, ``l - l̄`` (rigidity ``EA``, energy ``EA/(2 l̄) (l - l̄)²``);
- **bending** at each node, the material curvature ``κ = (κb·m₂, -κb·m₁)``: the discrete
  curvature binormal ``κb = 2 t₀×t₁ / (1 + t₀·t₁)`` of the two edges meeting there,
  expressed in their averaged material frames (rigidity ``EI``, energy
  ``EI/(2 ℓ̄) |κ - κ̄|²``, ``ℓ̄`` the node's Voronoi length);
- **twist** at each node, the signed angle about the edge's tangent between one edge's
  material frame parallel-transported onto the next edge and that edge's own (rigidity
  ``GJ``, energy ``GJ/(2 ℓ̄) (τ - τ̄)²``).

Why a rod and not beam elements or a mass-spring net: the loop is a thin band whose
length hardly changes and whose shape is set by bending; a rod element measures bending
as curvature in the material frame, so a curved rest shape (every observed loop is
curved) bent out of its plane costs energy, while a mass-spring net (the other
physics baseline, :mod:`soijax.models.msm`) only sees distances and has no notion of
twist. The clamp is where twist enters: each gripper holds its handle by a weld, which
imposes the handle edges' position, tangent *and* material frame; turning a gripper
(its yaw) while the loop hangs out of the horizontal twists the free spans. Co-rotational
beam elements would carry the same physics with a rotation per node; a rod's material
frame needs one scalar per edge (its turn about the tangent), because the frame's other
two degrees of freedom follow the tangent (parallel transport).

Degrees of freedom: node positions (m, 3) and, per edge, the turn of its material frame
about its tangent (m,): 4m, 128 for the default 32 nodes. The state carries each edge's
material vector; in a step each frame turns by its solved angle and follows its edge by
parallel transport (the "time-parallel" reference frame of Bergou et al., 2010), so no
frame is ever rebuilt from scratch and none jumps.

Rest state: the observed configuration. Rest lengths, curvatures and twists are those of
the ring nodes :func:`~soijax.models.ring.ring_nodes` recovers from the observed
particles, with material frames whose first vector is the in-plane normal of the loop's
best-fit plane (``normal × tangent``). But the observed loop hangs under its weight, in
equilibrium; with gravity and a rest state equal to what was observed it would sag further
at a zero action. The rest strains are therefore *pre-stressed* so that the observed
configuration is an equilibrium under gravity ("sag-free" initialisation): with scaled
strains ``e(q)`` (``E_el = ½|e|²``, ``e = 0`` at the observation) and gravity's constant
gradient ``g``, the energy is ``½|e(q) - r₀|² + g·q`` with ``r₀ = J (JᵀJ)⁻¹ g`` (``J = ∂e/∂q``
at the observation, free degrees of freedom): of all pre-strains that balance the weight,
the one of least elastic energy. The weight then matters in the response, not only in
the rest shape: moving the grippers apart lifts the loop against it, closing them lets it
drop, as the tension it carries (its geometric stiffness) dictates.

Step (quasi-static). The grippers move by the action (poses add, translation and yaw
about each gripper's position). The held nodes (the node nearest each gripper,
:func:`~soijax.models.ring.handle_nodes`, and ``clamp_neighbors`` ring neighbours on
each side; with 32 nodes on the bag's rim that is the 6 cm handle link the simulator
welds to the gripper) move rigidly with their gripper, their offsets and material frames
fixed in its frame. The free nodes start from a predictor: each follows a blend of the
two grippers' rigid motions, weighted by its ring distance to the two clamps (a common
rigid motion of both grippers is therefore predicted exactly, and the loop moves rigidly
with no solver error). Then ``newton_steps`` Newton iterations minimise the total energy
over the free degrees of freedom. Each linearises about the current configuration, whose
frames are then the reference, so the strains' Jacobian has a closed form
(:func:`stencil_jacobian`, exact there) and the gradient ``Jᵀr`` is exact; the Newton
matrix is the Gauss-Newton ``JᵀJ`` plus the geometric stiffness of the edges in tension
(``T/l (I - ttᵀ)``, positive semi-definite, the term that makes a hanging cable stiff
sideways), Jacobi-scaled and factored by Cholesky; the step length is the best of
``1, ½, ¼`` by energy, or none (the energy never rises). The count is fixed
(``lax.fori_loop``), so a step is jit/vmap friendly. ``load_steps > 1`` applies the
gripper motion in increments (continuation) for large steps. The frames of the datasets
are taken after each action has settled, so a quasi-static model has no velocities to
guess and its state from a frame is complete.

Derivatives (the planner's w.r.t. actions, the fit's w.r.t. parameters) are implicit
(:func:`equilibrium`): at an equilibrium the gradient of the energy vanishes, so the
implicit function theorem gives the response of the solution to the held nodes and
frames, the rigidities and the weight through one solve with the energy's Hessian
(central differences of the closed-form stencil gradients, all stencils at once), and
the pre-stress has its own closed-form derivative. Nothing inside a step is
differentiated automatically: on a CPU, XLA takes minutes to compile the second-order
graphs that automatic differentiation of a rod's strains produces, and seconds for this;
the backward pass costs about one Newton iteration. The derivative is the exact
equilibrium's; the fixed iteration count's result matches it up to its residual
(measured in ``tests/test_fem.py`` against finite differences).

Parameters (``params``, log-space): ``log_stretch`` (``EA``, N), ``log_bend`` (``EI``,
N·m²), ``log_twist`` (``GJ``, N·m²) and ``log_weight`` (the loop's weight ``m·g``, N,
spread evenly over the nodes). Initial values come from the object's preset
(:meth:`FEMConfig.from_loop`): ``EI`` = joint stiffness × link length (the simulator's
chain), ``GJ = EI`` (its ball joints are equally stiff about every axis), ``EA =
4 EI / r²`` (a solid rod of the capsule radius ``r``: the band is nearly inextensible),
``m·g`` the preset's weight. A quasi-static equilibrium only depends on their ratios
(scaling all four leaves it unchanged), so one direction of the four is free; the fit
moves the ratios.

Points: :func:`~soijax.models.ring.ring_particles` of the nodes (the dataset's
particle count, evenly spaced along the ring), compared with the observed particles.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from soijax.models import fitting
from soijax.models.fitting import FitConfig, FitResult
from soijax.models.gnn import DynState
from soijax.models.ring import handle_nodes, plane_frame, ring_nodes, ring_particles

GRAVITY = 9.81
STENCIL = 11  # degrees of freedom a node's 4 strains depend on: 3 nodes x 3, 2 frame turns
_TINY = 1e-12


def _rigidities(loop) -> dict:
    """``EA, EI, GJ, m·g`` of a :class:`~soijax.sim.scene.LoopParams` (see :meth:`FEMConfig.from_loop`)."""
    link = 2 * loop.radius * math.sin(math.pi / loop.n_links)
    ei = loop.bend_stiffness * link
    return {
        "stretch_rigidity": 4 * ei / loop.capsule_radius**2,
        "bend_rigidity": ei,
        "twist_rigidity": ei,
        "weight": loop.mass * GRAVITY,
    }


@dataclasses.dataclass(frozen=True)
class FEMConfig:
    """Discrete elastic rod settings (the bag's preset rigidities by default).

    Attributes:
      nodes: ring nodes ``m`` (edges: as many; degrees of freedom ``4m``).
      clamp_neighbors: ring neighbours held on each side of a gripper's handle node.
      newton_steps: Newton iterations per load step.
      load_steps: increments the gripper motion of one action is applied in.
      stretch_rigidity: initial ``EA``, N.
      bend_rigidity: initial ``EI``, N·m².
      twist_rigidity: initial ``GJ``, N·m².
      weight: initial weight of the loop ``m·g``, N.
      levenberg: diagonal damping of the (Jacobi-scaled) Newton matrix.
    """

    nodes: int = 32
    clamp_neighbors: int = 1
    newton_steps: int = 4
    load_steps: int = 1
    stretch_rigidity: float = 130.06
    bend_rigidity: float = 1.17054e-3
    twist_rigidity: float = 1.17054e-3
    weight: float = 0.7848
    levenberg: float = 0.0

    def __post_init__(self):
        if self.nodes < 8:
            raise ValueError(f"FEMConfig.nodes must be >= 8, got {self.nodes}")
        if self.clamp_neighbors < 0 or 2 * (2 * self.clamp_neighbors + 1) > self.nodes // 2:
            raise ValueError(
                f"FEMConfig.clamp_neighbors must be >= 0 and leave free nodes between the clamps, "
                f"got {self.clamp_neighbors} for {self.nodes} nodes"
            )
        for name in ("newton_steps", "load_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"FEMConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("stretch_rigidity", "bend_rigidity", "twist_rigidity", "weight"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"FEMConfig.{name} must be a positive number, got {v}")
        if not self.levenberg >= 0:
            raise ValueError(f"FEMConfig.levenberg must be >= 0, got {self.levenberg}")

    @classmethod
    def from_loop(cls, loop, **overrides) -> "FEMConfig":
        """The initial rigidities of a preset's loop: ``EI`` = joint stiffness × link length,
        ``GJ = EI``, ``EA = 4 EI / r²`` (solid rod of the capsule radius), ``m·g``."""
        return cls(**dict(_rigidities(loop), **overrides))


class Rigidities(NamedTuple):
    """``EA`` (N), ``EI``, ``GJ`` (N·m²) and the weight ``m·g`` (N) from the parameters."""

    stretch: jax.Array
    bend: jax.Array
    twist: jax.Array
    weight: jax.Array


def rigidities(params: dict) -> Rigidities:
    return Rigidities(
        jnp.exp(params["log_stretch"]),
        jnp.exp(params["log_bend"]),
        jnp.exp(params["log_twist"]),
        jnp.exp(params["log_weight"]),
    )


class RodState(NamedTuple):
    """The rod between two steps, and what it was built from (m nodes, m edges; edge j runs
    from node j to node j+1, node i joins edges i-1 and i).

    Attributes:
      nodes: (m, 3) node positions.
      frames: (m, 3) each edge's material vector (unit, normal to the edge).
      grippers: (2, 4) gripper poses.
      rest_strain: (m, 4) raw strains of the observed rod: length of edge i, material curvature
        (2) and twist at node i.
      rest_jac: (m, 4, 11) their Jacobian (:func:`stencil_jacobian`) at the observation: what
        the pre-stress is solved with.
      node_owner: (m, 2) 1 where a node is held by gripper k.
      edge_owner: (m, 2) 1 where an edge is held by gripper k (both its nodes are).
      offsets: (m, 3) held nodes' positions in their gripper's frame (0 elsewhere).
      clamp_frames: (m, 3) held edges' material vectors in their gripper's frame (0 elsewhere).
      node_blend: (m,) weight of gripper 0's motion in the predictor of each node.
      edge_blend: (m,) the same for each edge.
    """

    nodes: jax.Array
    frames: jax.Array
    grippers: jax.Array
    rest_strain: jax.Array
    rest_jac: jax.Array
    node_owner: jax.Array
    edge_owner: jax.Array
    offsets: jax.Array
    clamp_frames: jax.Array
    node_blend: jax.Array
    edge_blend: jax.Array


# ----------------------------------------------------------------------------- geometry
#
# Node arrays are (m, 3). Inside a stencil, vectors are component-first, (3, ...): the
# ring's m stencils are then a handful of elementwise operations on (m,) arrays per
# component, which a CPU vectorises.


def _unit(v):
    """Unit vectors along the last axis of ``v`` (..., 3)."""
    return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True) + _TINY)


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return jnp.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def transport(t0: jax.Array, t1: jax.Array, u: jax.Array) -> jax.Array:
    """Parallel transport of ``u`` (3, ...), normal to unit ``t0``, onto unit ``t1``: the
    rotation about ``t0 × t1`` that takes ``t0`` to ``t1`` (identity when they coincide)."""
    k = _cross(t0, t1)
    c = _dot(t0, t1)
    return c * u + _cross(k, u) + k * (_dot(k, u) / (1.0 + c))


def signed_angle(u: jax.Array, v: jax.Array, axis: jax.Array) -> jax.Array:
    """Angle from ``u`` to ``v`` (3, ...), both normal to unit ``axis``, about ``axis``, in (-π, π]."""
    return jnp.arctan2(_dot(_cross(u, v), axis), _dot(u, v))


def rotate_z(yaw: jax.Array, v: jax.Array) -> jax.Array:
    """``v`` (..., 3) rotated by ``yaw`` (...,) about the world z axis."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1], v[..., 2]], axis=-1)


def tangents(nodes: jax.Array) -> jax.Array:
    """(m, 3) unit tangents of the closed polygon's edges."""
    return _unit(jnp.roll(nodes, -1, axis=0) - nodes)


def carry_frames(t_from: jax.Array, t_to: jax.Array, frames: jax.Array, angle=None) -> jax.Array:
    """(m, 3) material vectors ``frames`` (normal to ``t_from``, (m, 3)) turned by ``angle`` (m,)
    about their tangent, then parallel-transported onto ``t_to``."""
    if angle is not None:
        frames = jnp.cos(angle)[:, None] * frames + jnp.sin(angle)[:, None] * jnp.cross(t_from, frames)
    return _unit(transport(t_from.T, t_to.T, frames.T).T)


class Stencils(NamedTuple):
    """What the strains at node i depend on, for every node, component-first.

    Attributes:
      xp, xc, xn: (3, m) nodes i-1, i, i+1.
      d0, d1: (3, m) material vectors (unit, normal to the edge) of edges i-1 and i.
    """

    xp: jax.Array
    xc: jax.Array
    xn: jax.Array
    d0: jax.Array
    d1: jax.Array


def stencils(nodes, frames) -> Stencils:
    """The ring's :class:`Stencils` from nodes (m, 3) and edge material vectors (m, 3)."""
    prev = lambda v: jnp.roll(v, 1, axis=0)  # noqa: E731
    return Stencils(prev(nodes).T, nodes.T, jnp.roll(nodes, -1, axis=0).T, prev(frames).T, frames.T)


def stencil_strains(xp, xc, xn, d0, d1) -> jax.Array:
    """Raw strains (4, ...) at a node (arguments as in :class:`Stencils`): ``[l_i, κ₁, κ₂, τ]``,
    the length of edge i, the material curvature and the twist."""
    e0, e1 = xc - xp, xn - xc
    t0, t1 = e0 / jnp.sqrt(_dot(e0, e0)), e1 / jnp.sqrt(_dot(e1, e1))
    kb = 2.0 * _cross(t0, t1) / (1.0 + _dot(t0, t1))
    k1 = 0.5 * _dot(kb, _cross(t0, d0) + _cross(t1, d1))
    k2 = -0.5 * _dot(kb, d0 + d1)
    tw = signed_angle(transport(t0, t1, d0), d1, t1)
    return jnp.stack([jnp.sqrt(_dot(e1, e1)), k1, k2, tw])


def strains(st: Stencils) -> jax.Array:
    """(m, 4) raw strains of every node."""
    return stencil_strains(*st).T


def stencil_jacobian(st: Stencils) -> jax.Array:
    """(m, 4, 11) Jacobian of every node's raw strains w.r.t. its stencil's degrees of freedom:
    nodes i-1, i, i+1 (3 each), then the turn of edge i-1's and edge i's material frame about
    its tangent; a moving edge carries its frame by parallel transport.

    Closed form (the discrete elastic rod's, derived for these strains and checked against
    automatic differentiation): with ``χ = 1 + t₀·t₁``, ``t̃ = (t₀ + t₁)/χ``,
    ``d̃ = (d₀ + d₁)/χ``, ``d̃₂ = (t₀×d₀ + t₁×d₁)/χ``: ``∂κ₁/∂e₀ = (-κ₁t̃ + t₁×d̃₂)/l₀``,
    ``∂κ₁/∂e₁ = (-κ₁t̃ - t₀×d̃₂)/l₁``, ``∂κ₂/∂e₀ = (-κ₂t̃ - t₁×d̃)/l₀``, ``∂κ₂/∂e₁ =
    (-κ₂t̃ + t₀×d̃)/l₁``, ``∂τ/∂eⱼ = κb/(2lⱼ)``, ``∂l/∂e₁ = t₁``. Automatic differentiation
    of the strains costs XLA minutes to compile on a CPU; this costs seconds.
    """
    xp, xc, xn, d0, d1 = st
    e0, e1 = xc - xp, xn - xc
    l0, l1 = jnp.sqrt(_dot(e0, e0)), jnp.sqrt(_dot(e1, e1))
    t0, t1 = e0 / l0, e1 / l1
    chi = 1.0 + _dot(t0, t1)
    kb = 2.0 * _cross(t0, t1) / chi
    m20, m21 = _cross(t0, d0), _cross(t1, d1)
    k1 = 0.5 * _dot(kb, m20 + m21)
    k2 = -0.5 * _dot(kb, d0 + d1)
    tl, dm1, dm2 = (t0 + t1) / chi, (d0 + d1) / chi, (m20 + m21) / chi
    zero = jnp.zeros_like(t0)
    de0 = [zero, (-k1 * tl + _cross(t1, dm2)) / l0, (-k2 * tl - _cross(t1, dm1)) / l0, kb / (2 * l0)]
    de1 = [t1, (-k1 * tl - _cross(t0, dm2)) / l1, (-k2 * tl + _cross(t0, dm1)) / l1, kb / (2 * l1)]
    pos = jnp.stack([jnp.concatenate([-a, a - b, b], axis=0) for a, b in zip(de0, de1)])  # (4, 9, m)
    zs = jnp.zeros_like(l0)
    turn = jnp.stack(
        [
            jnp.stack([zs, zs]),
            jnp.stack([-0.5 * _dot(kb, d0), -0.5 * _dot(kb, d1)]),
            jnp.stack([-0.5 * _dot(kb, m20), -0.5 * _dot(kb, m21)]),
            jnp.stack([zs - 1.0, zs + 1.0]),
        ]
    )
    return jnp.transpose(jnp.concatenate([pos, turn], axis=1), (2, 0, 1))


def stencil_index(m: int) -> np.ndarray:
    """(m, 11) positions in the flat degrees of freedom ``[x (3m), θ (m)]`` of each node's stencil."""
    i = np.arange(m)
    nodes = np.stack([(i - 1) % m, i, (i + 1) % m], axis=1)
    xyz = (3 * nodes[:, :, None] + np.arange(3)).reshape(m, 9)
    return np.concatenate([xyz, 3 * m + np.stack([(i - 1) % m, i], axis=1)], axis=1)


def strain_difference(raw: jax.Array, rest: jax.Array) -> jax.Array:
    """(..., 4) raw strains minus rest ones, twist wrapped into (-π, π]."""
    d = raw - rest
    tw = jnp.arctan2(jnp.sin(d[..., 3]), jnp.cos(d[..., 3]))
    return jnp.concatenate([d[..., :3], tw[..., None]], axis=-1)


def strain_scales(k: Rigidities, rest: jax.Array) -> jax.Array:
    """(m, 4) ``s`` with elastic energy ``½ Σ (s·Δstrain)²``: ``√(EA/l̄)``, ``√(EI/ℓ̄)`` (×2), ``√(GJ/ℓ̄)``."""
    l0 = rest[:, 0]
    voronoi = 0.5 * (l0 + jnp.roll(l0, 1))
    return jnp.stack(
        [jnp.sqrt(k.stretch / l0), jnp.sqrt(k.bend / voronoi), jnp.sqrt(k.bend / voronoi), jnp.sqrt(k.twist / voronoi)],
        axis=1,
    )


def elastic_energy(k: Rigidities, nodes, frames, rest: jax.Array, prestress=None) -> jax.Array:
    """``½ Σ |s·Δstrain - r₀|²`` of the rod (nodes (m, 3), edge material vectors (m, 3))
    against rest strains ``rest`` (m, 4) and scaled pre-strains ``prestress`` (m, 4)."""
    return _elastic(strain_scales(k, rest), rest, prestress, nodes, frames)


def _elastic(scale, rest, r0, nodes, frames):
    e = scale * strain_difference(strains(stencils(nodes, frames)), rest)
    if r0 is not None:
        e = e - r0
    return 0.5 * jnp.sum(e * e)


def _total(scale, weight, rest, r0, nodes, frames):
    return _elastic(scale, rest, r0, nodes, frames) + (weight / nodes.shape[0]) * jnp.sum(nodes[:, 2])


def total_energy(k: Rigidities, r0, rest, nodes, frames) -> jax.Array:
    """Elastic energy against the pre-stressed rest state plus the weight's potential."""
    return _total(strain_scales(k, rest), k.weight, rest, r0, nodes, frames)


# ----------------------------------------------------------------------------- the solver


def _free_mask(state: RodState) -> jax.Array:
    """(4m,) 1 on the free degrees of freedom (node coordinates, then edge turns)."""
    node_free = 1.0 - jnp.sum(state.node_owner, axis=1)
    edge_free = 1.0 - jnp.sum(state.edge_owner, axis=1)
    return jnp.concatenate([jnp.repeat(node_free, 3), edge_free])


def _gravity(weight, m: int, free: jax.Array, dtype) -> jax.Array:
    """(4m,) gradient of the weight's potential ``(m·g/m) Σ z`` on the free degrees of freedom."""
    return jnp.zeros(4 * m, dtype).at[2 : 3 * m : 3].set(weight / m) * free


def _assemble(blocks: jax.Array) -> jax.Array:
    """(4m, 4m) sum of the stencils' (m, 11, 11) blocks."""
    m = blocks.shape[0]
    idx = stencil_index(m)
    return jnp.zeros((4 * m, 4 * m), blocks.dtype).at[idx[:, :, None], idx[:, None, :]].add(blocks)


def _scatter(local: jax.Array) -> jax.Array:
    """(4m,) sum of the stencils' (m, 11) vectors."""
    m = local.shape[0]
    return jnp.zeros(4 * m, local.dtype).at[stencil_index(m)].add(local)


def _factor_spd(h, free, levenberg=0.0):
    """Jacobi-scaled Cholesky factor of ``h`` (4m, 4m) on the free degrees of freedom
    (identity elsewhere): ``(lower, scale)`` for :func:`_solve_factored`."""
    h = h * free[:, None] * free[None, :]
    d = jnp.diagonal(h)
    scale = jnp.where(free > 0, 1.0 / jnp.sqrt(jnp.maximum(d, _TINY)), 1.0)
    hs = h * scale[:, None] * scale[None, :]
    # a floor of one rounding unit keeps the factorisation of a (numerically) singular matrix finite
    hs = hs + jnp.diag((1.0 - free) + free * (levenberg + float(jnp.finfo(h.dtype).eps)))
    return jnp.linalg.cholesky(hs), scale


def _solve_factored(factor, free, rhs) -> jax.Array:
    lower, scale = factor
    return free * scale * jax.scipy.linalg.cho_solve((lower, True), free * scale * rhs)


def _solve_spd(h, free, rhs, levenberg=0.0) -> jax.Array:
    """``H⁻¹ rhs`` on the free degrees of freedom (0 elsewhere): Jacobi-scaled Cholesky."""
    return _solve_factored(_factor_spd(h, free, levenberg), free, rhs)


def prestress(k: Rigidities, state: RodState) -> jax.Array:
    """(m, 4) ``r₀ = J (JᵀJ)⁻¹ g``: the least-energy scaled pre-strain that holds the observed
    rod in equilibrium under its weight (free degrees of freedom only)."""
    return _prestress(strain_scales(k, state.rest_strain), k.weight, state.rest_jac, _free_mask(state))


def _prestress_solve(scale, weight, rest_jac, free):
    m = rest_jac.shape[0]
    jac = scale[:, :, None] * rest_jac
    h = _assemble(jnp.einsum("mki,mkj->mij", jac, jac))
    g = _gravity(weight, m, free, h.dtype)
    factor = _factor_spd(h, free)
    y = _solve_factored(factor, free, g)
    # one step of iterative refinement: the rod's stretch and global bending stiffnesses are
    # ~10⁶ apart, which costs float32 digits in one solve
    y = y + _solve_factored(factor, free, g - free * (h @ y))
    y_local = y[stencil_index(m)]
    return jnp.einsum("mki,mi->mk", jac, y_local), (jac, factor, y_local)


@jax.custom_vjp
def _prestress(scale, weight, rest_jac, free):
    """:func:`prestress` from the strain scales (m, 4), the weight, the rest Jacobian and the
    free mask, differentiated in closed form (``dy = -H⁻¹ dH y + H⁻¹ dg``): automatic
    differentiation of the factorisation costs ~20x the solve on a CPU."""
    return _prestress_solve(scale, weight, rest_jac, free)[0]


def _prestress_fwd(scale, weight, rest_jac, free):
    r0, (jac, factor, y_local) = _prestress_solve(scale, weight, rest_jac, free)
    return r0, (scale, rest_jac, free, jac, factor, y_local)


def _prestress_bwd(res, r0_bar):
    scale, rest_jac, free, jac, factor, y_local = res
    m = rest_jac.shape[0]
    mu = _solve_factored(factor, free, _scatter(jnp.einsum("mki,mk->mi", jac, r0_bar)) * free)
    mu_local = mu[stencil_index(m)]
    jac_bar = (
        r0_bar[:, :, None] * y_local[:, None, :]
        - jnp.einsum("mki,mi->mk", jac, y_local)[:, :, None] * mu_local[:, None, :]
        - jnp.einsum("mki,mi->mk", jac, mu_local)[:, :, None] * y_local[:, None, :]
    )
    scale_bar = jnp.sum(jac_bar * rest_jac, axis=2)
    weight_bar = jnp.sum(mu[2 : 3 * m : 3]) / m
    return scale_bar, weight_bar, jac_bar * scale[:, :, None], jnp.zeros_like(free)


_prestress.defvjp(_prestress_fwd, _prestress_bwd)


def _local_gradient(st: Stencils, scale, rest, r0):
    """(m, 11) gradient of each stencil's elastic energy w.r.t. its degrees of freedom, and
    the scaled residual strains (m, 4) and Jacobian (m, 4, 11)."""
    resid = scale * strain_difference(strains(st), rest) - r0
    jac = scale[:, :, None] * stencil_jacobian(st)
    return jnp.einsum("mki,mk->mi", jac, resid), resid, jac


def _newton_matrix(st: Stencils, jac, resid, scale) -> jax.Array:
    """Gauss-Newton ``JᵀJ`` plus the tension geometric stiffness of each stretched edge."""
    blocks = jnp.einsum("mki,mkj->mij", jac, jac)
    e = (st.xn - st.xc).T  # edge i of stencil i
    length = jnp.sqrt(jnp.sum(e * e, axis=1))
    t = e / length[:, None]
    tension = jnp.maximum(scale[:, 0] * resid[:, 0], 0.0)  # EA·strain; compression left out (not PSD)
    p = (jnp.eye(3, dtype=e.dtype) - t[:, :, None] * t[:, None, :]) * (tension / length)[:, None, None]
    geo = jnp.concatenate([jnp.concatenate([p, -p], 2), jnp.concatenate([-p, p], 2)], 1)
    return _assemble(blocks.at[:, 3:9, 3:9].add(geo))


STEP_LENGTHS = (1.0, 0.5, 0.25)


def _move(x, d, delta, s):
    """Nodes and frames after the step ``s·delta`` (4m,): nodes shift, frames turn, then follow their edges."""
    m = x.shape[0]
    x1 = x + s * delta[: 3 * m].reshape(m, 3)
    return x1, carry_frames(tangents(x), tangents(x1), d, s * delta[3 * m :])


def _newton(config: FEMConfig, scale, weight, r0, rest, free, x0, d0):
    """``config.newton_steps`` Newton iterations from ``(x0, d0)`` on the free degrees of
    freedom; held nodes and frames keep their values in ``x0``, ``d0``.

    Each iteration linearises about the current configuration, whose frames are the
    reference (so the closed-form Jacobian is exact there and the gradient ``Jᵀr`` exact),
    and the step's frames turn by the solved angles and follow their edges.
    """
    m = x0.shape[0]
    grav = _gravity(weight, m, free, x0.dtype)
    steps = jnp.asarray(STEP_LENGTHS, x0.dtype)
    energy = lambda x, d: _total(scale, weight, rest, r0, x, d)  # noqa: E731

    def body(_, carry):
        x, d, e_now = carry
        st = stencils(x, d)
        local, resid, jac = _local_gradient(st, scale, rest, r0)
        grad = _scatter(local) * free + grav
        delta = -_solve_spd(_newton_matrix(st, jac, resid, scale), free, grad, config.levenberg)
        energies = jax.vmap(lambda s: energy(*_move(x, d, delta, s)))(steps)
        energies = jnp.where(jnp.isfinite(energies), energies, jnp.inf)
        best = jnp.argmin(energies)
        s = jnp.where(energies[best] < e_now, steps[best], 0.0)  # the energy never rises
        x1, d1 = _move(x, d, delta, s)
        return x1, d1, jnp.minimum(energies[best], e_now)

    x, d, _ = jax.lax.fori_loop(0, config.newton_steps, body, (x0, d0, energy(x0, d0)))
    return x, d


def _energy_hessian(st: Stencils, scale, rest, r0) -> jax.Array:
    """(4m, 4m) Hessian of the elastic energy: central differences of the closed-form
    stencil gradients, each stencil's 11 degrees of freedom perturbed at once across the ring
    (frames carried by the perturbed edges)."""
    dtype = st.xc.dtype
    h = float(np.finfo(dtype).eps) ** (1 / 3)  # central differences: truncation and rounding balanced
    length = jnp.mean(jnp.sqrt(_dot(st.xn - st.xc, st.xn - st.xc)))
    steps = jnp.concatenate([jnp.full(9, h * length), jnp.full(2, h)]).astype(dtype)
    eye = jnp.eye(STENCIL, dtype=dtype)

    def perturbed_gradient(direction):
        dx = (direction[:9] * steps[:9]).reshape(3, 3)
        xp, xc, xn = st.xp + dx[0][:, None], st.xc + dx[1][:, None], st.xn + dx[2][:, None]
        turn = direction[9:] * steps[9:]
        unit = lambda v: v / jnp.sqrt(_dot(v, v))  # noqa: E731
        t0, t1 = unit(st.xc - st.xp), unit(st.xn - st.xc)
        u0, u1 = unit(xc - xp), unit(xn - xc)
        d0 = transport(t0, u0, jnp.cos(turn[0]) * st.d0 + jnp.sin(turn[0]) * _cross(t0, st.d0))
        d1 = transport(t1, u1, jnp.cos(turn[1]) * st.d1 + jnp.sin(turn[1]) * _cross(t1, st.d1))
        return _local_gradient(Stencils(xp, xc, xn, d0, d1), scale, rest, r0)[0]

    columns = jax.vmap(lambda e: (perturbed_gradient(e) - perturbed_gradient(-e)) / (2 * jnp.sum(e * steps)))(eye)
    blocks = jnp.transpose(columns, (1, 2, 0))  # (m, 11 gradient entries, 11 directions)
    return _assemble(0.5 * (blocks + jnp.swapaxes(blocks, 1, 2)))


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def equilibrium(config: FEMConfig, scale, weight, r0, rest, free, x0, d0):
    """Nodes (m, 3) and edge material vectors (m, 3) of the rod's equilibrium near
    ``(x0, d0)``; the held degrees of freedom (``free == 0``) keep their values there.

    Args:
      scale: (m, 4) strain scales (:func:`strain_scales`); weight: () the loop's weight, N;
      r0: (m, 4) scaled pre-strains; rest: (m, 4) rest strains; free: (4m,) free mask;
      x0, d0: (m, 3) initial guess with the held nodes and frames in place.

    Differentiated implicitly (implicit function theorem at the equilibrium): the
    derivative is the exact equilibrium's, which the fixed iteration count reaches up to
    its residual; the backward pass costs one Hessian (central differences of the
    closed-form stencil gradients) and one factorisation, and no automatic
    differentiation of the solver. The held frames enter through their turn about the
    held edge's tangent (their other motion follows the held nodes), and the initial guess
    of the free degrees of freedom gets no gradient: a quasi-static equilibrium does not
    depend on the path.
    """
    return _newton(config, scale, weight, r0, rest, free, x0, d0)


def _equilibrium_fwd(config, scale, weight, r0, rest, free, x0, d0):
    x, d = _newton(config, scale, weight, r0, rest, free, x0, d0)
    return (x, d), (scale, weight, r0, rest, free, x, d)


def _equilibrium_bwd(config, res, cotangent):
    scale, weight, r0, rest, free, x, d = res
    x_bar, d_bar = cotangent
    m = x.shape[0]
    held_edge = 1.0 - free[3 * m :]
    t = tangents(x)
    length = jnp.sqrt(jnp.sum((jnp.roll(x, -1, axis=0) - x) ** 2, axis=1))
    # the output frames of free edges: a turn about the tangent and parallel transport
    # with the edge (the held ones are the input's)
    free_d_bar = d_bar * (1.0 - held_edge)[:, None]
    turn_bar = jnp.sum(jnp.cross(t, d) * free_d_bar, axis=1)
    e_bar = -jnp.sum(t * free_d_bar, axis=1, keepdims=True) * d / length[:, None]
    xz_bar = x_bar + jnp.roll(e_bar, 1, axis=0) - e_bar
    z_bar = jnp.concatenate([xz_bar.reshape(-1), turn_bar])
    st = stencils(x, d)
    h = _energy_hessian(st, scale, rest, r0)
    lam = _solve_spd(h, free, z_bar)
    _, resid, jac = _local_gradient(st, scale, rest, r0)
    fallback = _solve_spd(_newton_matrix(st, jac, resid, scale), free, z_bar)
    lam = jnp.where(jnp.all(jnp.isfinite(lam)), lam, fallback)  # off a stable equilibrium
    held_bar = (z_bar - h @ lam) * (1.0 - free)
    x0_bar = held_bar[: 3 * m].reshape(m, 3)
    d0_bar = held_edge[:, None] * (d_bar + held_bar[3 * m :, None] * jnp.cross(t, d))
    u = jnp.einsum("mki,mi->mk", jac / scale[:, :, None], lam[stencil_index(m)])
    delta = strain_difference(strains(st), rest)
    scale_bar = -u * (2 * scale * delta - r0)
    r0_bar = u * scale
    rest_bar = u * scale * scale
    weight_bar = -jnp.sum(lam[2 : 3 * m : 3]) / m
    return scale_bar, weight_bar, r0_bar, rest_bar, jnp.zeros_like(free), x0_bar, d0_bar


equilibrium.defvjp(_equilibrium_fwd, _equilibrium_bwd)


def _clamp_targets(state: RodState, grippers: jax.Array):
    """Held nodes' positions (m, 3) and held edges' material vectors (m, 3) at ``grippers`` (2, 4)."""
    pos = sum(
        state.node_owner[:, k : k + 1] * (grippers[k, :3] + rotate_z(grippers[k, 3], state.offsets)) for k in range(2)
    )
    ref = sum(state.edge_owner[:, k : k + 1] * rotate_z(grippers[k, 3], state.clamp_frames) for k in range(2))
    return pos, ref


def predict(state: RodState, nodes, frames, g0, g1):
    """Predicted nodes and frames (m, 3) for the grippers moving from ``g0`` to ``g1`` (2, 4).

    Each free node follows the blend of the two grippers' rigid motions (translation plus
    yaw about the gripper's position) weighted by ``node_blend``, each free frame turns
    with its edge's blended yaw and follows the predicted edge; held nodes and frames are
    placed exactly.
    """
    dyaw = g1[:, 3] - g0[:, 3]
    moved = [g1[k, :3] + rotate_z(dyaw[k], nodes - g0[k, :3]) for k in range(2)]
    w = state.node_blend[:, None]
    pred = w * moved[0] + (1 - w) * moved[1]
    held_pos, held_frames = _clamp_targets(state, g1)
    held = jnp.sum(state.node_owner, axis=1, keepdims=True)
    pred = held * held_pos + (1 - held) * pred
    yaw = state.edge_blend * dyaw[0] + (1 - state.edge_blend) * dyaw[1]
    turned = carry_frames(rotate_z(yaw, tangents(nodes)), tangents(pred), rotate_z(yaw, frames))
    held_e = jnp.sum(state.edge_owner, axis=1, keepdims=True)
    return pred, held_e * held_frames + (1 - held_e) * turned


def solve(config: FEMConfig, params: dict, state: RodState, action: jax.Array) -> RodState:
    """One quasi-static step: the grippers move by ``action`` (8,), the rod settles."""
    k = rigidities(params)
    r0 = prestress(k, state)
    scale = strain_scales(k, state.rest_strain)
    free = _free_mask(state)
    g_start = state.grippers
    g_end = g_start + action.reshape(2, 4)
    nodes, frames = state.nodes, state.frames
    g_prev = g_start
    for s in range(1, config.load_steps + 1):
        g_next = g_start + (s / config.load_steps) * (g_end - g_start)
        pred, guess = predict(state, nodes, frames, g_prev, g_next)
        nodes, frames = equilibrium(config, scale, k.weight, r0, state.rest_strain, free, pred, guess)
        g_prev = g_next
    return state._replace(nodes=nodes, frames=frames, grippers=g_end)


def equilibrium_residual(params: dict, state: RodState) -> jax.Array:
    """(4m,) gradient of the total energy w.r.t. the free degrees of freedom of ``state``
    (node coordinates, N, and edge turns, N·m): zero at an equilibrium."""
    k = rigidities(params)
    scale = strain_scales(k, state.rest_strain)
    local, _, _ = _local_gradient(stencils(state.nodes, state.frames), scale, state.rest_strain, prestress(k, state))
    free = _free_mask(state)
    return (_scatter(local) + _gravity(k.weight, state.nodes.shape[0], free, local.dtype)) * free


# ----------------------------------------------------------------------------- state from an observation


def _ring_distance(i: jax.Array, j: jax.Array, m: int) -> jax.Array:
    d = jnp.abs(i - j) % m
    return jnp.minimum(d, m - d)


def build_state(config: FEMConfig, obs: DynState) -> RodState:
    """The rod at rest in the observed configuration ``obs`` (current particles, grippers)."""
    m, c = config.nodes, config.clamp_neighbors
    grippers = obs.grippers
    nodes = ring_nodes(obs.current, m)
    dtype = nodes.dtype
    handles = handle_nodes(nodes, grippers)
    j = jnp.arange(m)
    dist = jnp.stack([_ring_distance(j, handles[k], m) for k in range(2)], axis=1)  # (m, 2)
    nearest = jnp.argmin(dist, axis=1)
    node_owner = ((dist <= c) & (jnp.arange(2)[None, :] == nearest[:, None])).astype(dtype)
    edge_owner = node_owner * jnp.roll(node_owner, -1, axis=0)
    # blend weights: distance past each clamp, so the clamps themselves get exactly 1 or 0
    da, db = [jnp.maximum(dist[:, k] - c, 0).astype(dtype) for k in range(2)]
    node_blend = jnp.where(da + db > 0, db / jnp.maximum(da + db, 1e-9), 0.5)
    node_blend = jnp.where(node_owner[:, 0] > 0, 1.0, jnp.where(node_owner[:, 1] > 0, 0.0, node_blend))
    edge_blend = 0.5 * (node_blend + jnp.roll(node_blend, -1))

    t = tangents(nodes)
    _, plane = plane_frame(nodes)
    frames = _unit(jnp.cross(jnp.broadcast_to(plane[:, 2], t.shape), t))  # the in-plane normal
    st = stencils(nodes, frames)
    offsets = sum(node_owner[:, k : k + 1] * rotate_z(-grippers[k, 3], nodes - grippers[k, :3]) for k in range(2))
    clamp_frames = sum(edge_owner[:, k : k + 1] * rotate_z(-grippers[k, 3], frames) for k in range(2))
    return RodState(
        nodes,
        frames,
        grippers,
        strains(st),
        stencil_jacobian(st),
        node_owner,
        edge_owner,
        offsets,
        clamp_frames,
        node_blend,
        edge_blend,
    )


@dataclasses.dataclass(frozen=True)
class ElasticRod:
    """The loop as a quasi-static discrete elastic rod (see the module docstring): a
    :class:`~soijax.models.base.PlanningModel`.

    Attributes:
      config: the rod's settings and initial rigidities.
      n_particles: points the cost compares (the dataset's particle count).
    """

    config: FEMConfig = FEMConfig()
    n_particles: int = 64
    kind = "fem"

    def __post_init__(self):
        if int(self.n_particles) < 1:
            raise ValueError(f"ElasticRod.n_particles must be >= 1, got {self.n_particles}")

    @property
    def history(self) -> int:
        return 1

    def init_params(self, key: jax.Array) -> dict:
        """The configuration's rigidities and weight, in log-space (``key`` is unused: nothing is random)."""
        c = self.config
        return {
            name: jnp.asarray(math.log(v), jnp.float32)
            for name, v in (
                ("log_stretch", c.stretch_rigidity),
                ("log_bend", c.bend_rigidity),
                ("log_twist", c.twist_rigidity),
                ("log_weight", c.weight),
            )
        }

    def state(self, obs: DynState) -> RodState:
        return build_state(self.config, obs)

    def step(self, params, state: RodState, action: jax.Array) -> RodState:
        return solve(self.config, params, state, action)

    def points(self, state: RodState) -> jax.Array:
        return ring_particles(state.nodes, self.n_particles)

    def target_points(self, target: jax.Array) -> jax.Array:
        return target

    def grippers(self, state: RodState) -> jax.Array:
        return state.grippers


# the shipped models' fit (fit_dataset): four parameters, a flat loss near the ring
# resampling floor, so a thousand windows an epoch settle them within a few epochs; every
# validation and test window is scored
FIT = FitConfig(epochs=15, batch_size=32, learning_rate=5e-2, windows_per_epoch=1024, eval_windows=0)


def fit_dataset(
    path_to_dataset, out_path, config: Optional[FEMConfig] = None, fit: FitConfig = FIT, progress: bool = True
) -> FitResult:
    """Fit :class:`ElasticRod` on a dataset's training split and write the model file.

    ``config`` None: :meth:`FEMConfig.from_loop` of the dataset's loop (its preset's
    rigidities). The model file ``out_path`` records the dataset's scene, the fit's cost,
    and in ``extra`` the fit and rod configurations, the initial, best validation and test
    losses (m), the best epoch, the wall time, the dataset's path and fingerprint and the
    fitted rigidities; the full history goes beside it (``.history.json``).
    """

    def make_model(ds, n):
        return ElasticRod(FEMConfig.from_loop(ds.scene.loop) if config is None else config, n)

    def extra_of(model, result, data):
        k = rigidities(result.params)
        return {
            "rigidities": {
                "stretch": float(k.stretch),
                "bend": float(k.bend),
                "twist": float(k.twist),
                "weight": float(k.weight),
            }
        }

    return fitting.fit_and_save(make_model, path_to_dataset, out_path, fit, progress, extra_of)


__all__ = [
    "FEMConfig",
    "FIT",
    "ElasticRod",
    "Rigidities",
    "RodState",
    "Stencils",
    "build_state",
    "carry_frames",
    "elastic_energy",
    "equilibrium",
    "equilibrium_residual",
    "fit_dataset",
    "predict",
    "prestress",
    "rigidities",
    "rotate_z",
    "signed_angle",
    "solve",
    "stencil_index",
    "stencil_jacobian",
    "stencil_strains",
    "stencils",
    "strain_difference",
    "strain_scales",
    "strains",
    "tangents",
    "total_energy",
    "transport",
]
