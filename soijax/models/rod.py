"""The discrete elastic rod's geometry, strains and energy (Bergou et al., 2008), for :mod:`.fem`.

``m`` ring nodes joined by ``m`` edges (edge j from node j to node j+1, node i joining
edges i-1 and i), each edge carrying a unit material vector normal to it. An isotropic rod
resists three strains:

- **stretch** of each edge, ``l - l̄`` (rigidity ``EA``, energy ``EA/(2 l̄) (l - l̄)²``);
- **bending** at each node, the material curvature ``κ = (κb·m₂, -κb·m₁)``: the discrete
  curvature binormal ``κb = 2 t₀×t₁ / (1 + t₀·t₁)`` of the two edges meeting there, in
  their averaged material frames (rigidity ``EI``, energy ``EI/(2 ℓ̄) |κ - κ̄|²``, ``ℓ̄`` the
  node's Voronoi length);
- **twist** at each node, the signed angle about the tangent between one edge's material
  frame parallel-transported onto the next edge and that edge's own (rigidity ``GJ``,
  energy ``GJ/(2 ℓ̄) (τ - τ̄)²``).

A node's four strains depend on a stencil of 11 degrees of freedom (3 nodes, 2 frame
turns); their Jacobian has a closed form (:func:`stencil_jacobian`), which the solver's
Newton steps and implicit derivatives use instead of automatic differentiation.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

STENCIL = 11  # degrees of freedom a node's 4 strains depend on: 3 nodes x 3, 2 frame turns
TINY = 1e-12  # floor of a squared length or a pivot: keeps a degenerate stencil finite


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


# ----------------------------------------------------------------------------- geometry
#
# Node arrays are (m, 3). Inside a stencil, vectors are component-first, (3, ...): the
# ring's m stencils are then a handful of elementwise operations on (m,) arrays per
# component, which a CPU vectorises.


def unit(v):
    """Unit vectors along the last axis of ``v`` (..., 3)."""
    return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True) + TINY)


def dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b):
    return jnp.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def transport(t0: jax.Array, t1: jax.Array, u: jax.Array) -> jax.Array:
    """Parallel transport of ``u`` (3, ...), normal to unit ``t0``, onto unit ``t1``: the
    rotation about ``t0 × t1`` that takes ``t0`` to ``t1`` (identity when they coincide)."""
    k = cross(t0, t1)
    c = dot(t0, t1)
    return c * u + cross(k, u) + k * (dot(k, u) / (1.0 + c))


def signed_angle(u: jax.Array, v: jax.Array, axis: jax.Array) -> jax.Array:
    """Angle from ``u`` to ``v`` (3, ...), both normal to unit ``axis``, about ``axis``, in (-π, π]."""
    return jnp.arctan2(dot(cross(u, v), axis), dot(u, v))


def rotate_z(yaw: jax.Array, v: jax.Array) -> jax.Array:
    """``v`` (..., 3) rotated by ``yaw`` (...,) about the world z axis."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1], v[..., 2]], axis=-1)


def tangents(nodes: jax.Array) -> jax.Array:
    """(m, 3) unit tangents of the closed polygon's edges."""
    return unit(jnp.roll(nodes, -1, axis=0) - nodes)


def carry_frames(t_from: jax.Array, t_to: jax.Array, frames: jax.Array, angle=None) -> jax.Array:
    """(m, 3) material vectors ``frames`` (normal to ``t_from``, (m, 3)) turned by ``angle`` (m,)
    about their tangent, then parallel-transported onto ``t_to``."""
    if angle is not None:
        frames = jnp.cos(angle)[:, None] * frames + jnp.sin(angle)[:, None] * jnp.cross(t_from, frames)
    return unit(transport(t_from.T, t_to.T, frames.T).T)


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
    t0, t1 = e0 / jnp.sqrt(dot(e0, e0)), e1 / jnp.sqrt(dot(e1, e1))
    kb = 2.0 * cross(t0, t1) / (1.0 + dot(t0, t1))
    k1 = 0.5 * dot(kb, cross(t0, d0) + cross(t1, d1))
    k2 = -0.5 * dot(kb, d0 + d1)
    tw = signed_angle(transport(t0, t1, d0), d1, t1)
    return jnp.stack([jnp.sqrt(dot(e1, e1)), k1, k2, tw])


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
    l0, l1 = jnp.sqrt(dot(e0, e0)), jnp.sqrt(dot(e1, e1))
    t0, t1 = e0 / l0, e1 / l1
    chi = 1.0 + dot(t0, t1)
    kb = 2.0 * cross(t0, t1) / chi
    m20, m21 = cross(t0, d0), cross(t1, d1)
    k1 = 0.5 * dot(kb, m20 + m21)
    k2 = -0.5 * dot(kb, d0 + d1)
    tl, dm1, dm2 = (t0 + t1) / chi, (d0 + d1) / chi, (m20 + m21) / chi
    zero = jnp.zeros_like(t0)
    de0 = [zero, (-k1 * tl + cross(t1, dm2)) / l0, (-k2 * tl - cross(t1, dm1)) / l0, kb / (2 * l0)]
    de1 = [t1, (-k1 * tl - cross(t0, dm2)) / l1, (-k2 * tl + cross(t0, dm1)) / l1, kb / (2 * l1)]
    pos = jnp.stack([jnp.concatenate([-a, a - b, b], axis=0) for a, b in zip(de0, de1)])  # (4, 9, m)
    zs = jnp.zeros_like(l0)
    turn = jnp.stack(
        [
            jnp.stack([zs, zs]),
            jnp.stack([-0.5 * dot(kb, d0), -0.5 * dot(kb, d1)]),
            jnp.stack([-0.5 * dot(kb, m20), -0.5 * dot(kb, m21)]),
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


def scaled_energy(scale, weight, rest, r0, nodes, frames):
    """:func:`total_energy` of strain scales ``scale`` (m, 4) and ``weight`` (the solver's form)."""
    return _elastic(scale, rest, r0, nodes, frames) + (weight / nodes.shape[0]) * jnp.sum(nodes[:, 2])


def total_energy(k: Rigidities, r0, rest, nodes, frames) -> jax.Array:
    """Elastic energy against the pre-stressed rest state plus the weight's potential."""
    return scaled_energy(strain_scales(k, rest), k.weight, rest, r0, nodes, frames)


__all__ = [
    "STENCIL",
    "Rigidities",
    "Stencils",
    "carry_frames",
    "cross",
    "dot",
    "elastic_energy",
    "rigidities",
    "rotate_z",
    "scaled_energy",
    "signed_angle",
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
    "unit",
]
