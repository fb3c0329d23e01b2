"""Finite-element baseline: the loop as a closed discrete elastic rod, solved quasi-statically.

The paper's finite-element baseline (after Zhang et al., 2017) predicts the object's
response to the grippers by minimising elastic energy over elements built from the
observed shape. For a loop those are a *discrete elastic rod*'s (:mod:`.rod`): a thin band
whose length hardly changes and whose shape is set by bending, and which a gripper's weld
can twist; a mass-spring net (:mod:`.msm`) sees only distances. Degrees of freedom: node
positions (m, 3) and each edge's material-frame turn about its tangent (m,); between steps
each frame follows its edge by parallel transport, so none is rebuilt and none jumps.

Rest state: the observed ring nodes (:func:`~soijax.models.ring.ring_nodes`), frames from
the loop's best-fit plane. The observed loop hangs in equilibrium under its weight, so the
rest strains are *pre-stressed* ("sag-free"): with scaled strains ``e(q)`` and gravity's
gradient ``g`` the energy is ``½|e(q) - r₀|² + g·q``, ``r₀ = J (JᵀJ)⁻¹ g`` the least-energy
pre-strain that balances the weight; the weight then shapes the response (pulling the
grippers apart lifts the loop, closing them lets it drop).

Step: the grippers move by the action; the held nodes (each gripper's handle node and
``clamp_neighbors`` neighbours a side) move rigidly with it; the free nodes start from a
blend of the two grippers' rigid motions (a common rigid motion is exact), then
``newton_steps`` Gauss-Newton iterations (plus the geometric stiffness of edges in
tension, Jacobi-scaled, Cholesky, step length the best of 1, ½, ¼ by energy) minimise the
total energy over the free degrees of freedom; a fixed count, so it jits and vmaps.
``load_steps > 1`` applies the motion in increments. The datasets' frames are taken once
an action has settled, so a quasi-static state from a frame is complete.

Derivatives (the planner's in the actions, the fit's in the parameters) are implicit
(:func:`equilibrium`): one solve with the energy's Hessian (central differences of the
closed-form stencil gradients) at the equilibrium, and the pre-stress's own closed form.
Nothing in a step is differentiated automatically: XLA compiles the second-order graphs of
a rod's strains far more slowly than this.

Parameters (log-space): ``log_stretch`` (``EA``, N), ``log_bend`` (``EI``, N·m²),
``log_twist`` (``GJ``, N·m²), ``log_weight`` (``m·g``, N, spread over the nodes), initially
the preset's (:meth:`FEMConfig.from_loop`). An equilibrium depends only on their ratios,
which the fit moves. Points: :func:`~soijax.models.ring.ring_particles` of the nodes.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from soijax.models import training
from soijax.models.gnn import DynState
from soijax.models.registry import register
from soijax.models.ring import handle_nodes, plane_frame, ring_nodes, ring_particles
from soijax.models.rod import (
    STENCIL,
    TINY,
    Rigidities,
    Stencils,
    carry_frames,
    cross,
    dot,
    rigidities,
    rotate_z,
    scaled_energy,
    stencil_index,
    stencil_jacobian,
    stencils,
    strain_difference,
    strain_scales,
    strains,
    tangents,
    transport,
    unit,
)
from soijax.models.training import FITTING, TrainConfig, TrainResult

GRAVITY = 9.81


def _rigidities(loop) -> dict:
    """``EA, EI, GJ, m·g`` of a :class:`~soijax.scene.LoopParams` (see :meth:`FEMConfig.from_loop`)."""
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


class RodState(NamedTuple):
    """The rod between two steps, and what it was built from (m nodes, m edges, as in :mod:`.rod`).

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
    scale = jnp.where(free > 0, 1.0 / jnp.sqrt(jnp.maximum(d, TINY)), 1.0)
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
    """(m, 4) ``r₀ = J (JᵀJ)⁻¹ g``: the least-energy pre-strain holding the observed rod under its weight."""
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
    free mask, differentiated in closed form (``dy = -H⁻¹ dH y + H⁻¹ dg``), not through the factorisation."""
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
    """(m, 11) stencil gradients of the elastic energy, scaled residual strains (m, 4), Jacobian (m, 4, 11)."""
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
    """``config.newton_steps`` Newton iterations from ``(x0, d0)`` on the free degrees of freedom (held
    ones keep their values), each linearised about the current frames, where the closed-form Jacobian is exact."""
    m = x0.shape[0]
    grav = _gravity(weight, m, free, x0.dtype)
    steps = jnp.asarray(STEP_LENGTHS, x0.dtype)
    energy = lambda x, d: scaled_energy(scale, weight, rest, r0, x, d)  # noqa: E731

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
    length = jnp.mean(jnp.sqrt(dot(st.xn - st.xc, st.xn - st.xc)))
    steps = jnp.concatenate([jnp.full(9, h * length), jnp.full(2, h)]).astype(dtype)
    eye = jnp.eye(STENCIL, dtype=dtype)

    def perturbed_gradient(direction):
        dx = (direction[:9] * steps[:9]).reshape(3, 3)
        xp, xc, xn = st.xp + dx[0][:, None], st.xc + dx[1][:, None], st.xn + dx[2][:, None]
        turn = direction[9:] * steps[9:]
        unit = lambda v: v / jnp.sqrt(dot(v, v))  # noqa: E731
        t0, t1 = unit(st.xc - st.xp), unit(st.xn - st.xc)
        u0, u1 = unit(xc - xp), unit(xn - xc)
        d0 = transport(t0, u0, jnp.cos(turn[0]) * st.d0 + jnp.sin(turn[0]) * cross(t0, st.d0))
        d1 = transport(t1, u1, jnp.cos(turn[1]) * st.d1 + jnp.sin(turn[1]) * cross(t1, st.d1))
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

    Differentiated implicitly at the equilibrium (one Hessian, one factorisation); held frames
    enter through their turn about the held edge's tangent, and the initial guess gets no
    gradient: a quasi-static equilibrium does not depend on the path.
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
    """Predicted nodes and frames (m, 3) for the grippers moving from ``g0`` to ``g1`` (2, 4): free ones
    follow the ``node_blend`` of the grippers' rigid motions, held ones are placed exactly."""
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
    """(4m,) gradient of the total energy in ``state``'s free degrees of freedom: zero at an equilibrium."""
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
    frames = unit(jnp.cross(jnp.broadcast_to(plane[:, 2], t.shape), t))  # the in-plane normal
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


@register
@dataclasses.dataclass(frozen=True)
class ElasticRod:
    """The loop as a quasi-static discrete elastic rod (module docstring) as a
    :class:`~soijax.models.base.PlanningModel`; ``n_particles``: points the cost compares."""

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
FIT = dataclasses.replace(FITTING, epochs=15, batch_size=32, learning_rate=5e-2, windows_per_epoch=1024, eval_windows=0)


def fit_dataset(
    path_to_dataset, out_path, config: Optional[FEMConfig] = None, fit: TrainConfig = FIT, progress: bool = True
) -> TrainResult:
    """Fit :class:`ElasticRod` on a dataset (:func:`~soijax.models.training.train_dataset`), recording the
    fitted rigidities; ``config`` None: :meth:`FEMConfig.from_loop` of the dataset's loop."""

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

    return training.train_dataset(make_model, path_to_dataset, out_path, fit, progress, extra_of)


__all__ = [
    "FEMConfig",
    "FIT",
    "ElasticRod",
    "RodState",
    "build_state",
    "equilibrium",
    "equilibrium_residual",
    "fit_dataset",
    "predict",
    "prestress",
    "solve",
]
