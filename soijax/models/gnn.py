"""SOI neural dynamics: a particle-graph network ``y_{t+1} = f(y_{t-h:t}, a_t)``.

The network follows the paper (and DPI-Net, which it builds on): particle and edge
encoders (3-layer MLPs), a propagation module applied for several message-passing
steps so that forces travel further than one edge per prediction, and a 3-layer
motion predictor. Everything is translation invariant (no absolute positions enter
the features) and permutation equivariant (no particle index does), because the
particles of two frames have no correspondence.

At the ``jit`` boundary the model is one pure function, :func:`step`:
``(params, state, action) -> state``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from soijax import graph as graph_lib
from soijax.models.registry import register


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Architecture and graph settings (the paper's values by default).

    Attributes:
      hidden: width of every MLP layer and of the propagation module (300).
      propagation_steps: message-passing steps per prediction.
      history: number of past states ``h`` the model sees (current one included). 1 (best
        measured, benchmarks/RESULTS.md): frames are taken once an action has settled, so
        past frames add little; data recorded mid-motion may want more.
      radius: graph connection distance ``d``, m (0.04).
      max_neighbors: edge slots per particle in the fixed-capacity graph.
      handle_radius: radius ``r`` of the open ball that makes a handle particle, m.
      action_scale: normalisation of ``(dx, dy, dz, drz)`` in the features.
      motion_scale: the predictor's output unit, m.
      compute_dtype: ``"float32"`` or ``"bfloat16"``: the dtype of the layers' matrix
        products and activations (summed in float32; the rest stays float32): a speed
        setting for accelerators, not the architecture (a model runs in either).
      gather: how an edge reads its sender's features: ``"index"`` (gradient a scatter-add)
        or ``"onehot"`` (gradient a dense product with the one-hot senders: no scatter,
        which a GPU serialises); the same function to float rounding, a speed setting.
    """

    hidden: int = 300
    propagation_steps: int = 3
    history: int = 1
    radius: float = 0.04
    max_neighbors: int = 12
    handle_radius: float = 0.03
    action_scale: tuple = (0.02, 0.02, 0.02, 0.1)
    motion_scale: float = 0.01
    compute_dtype: str = "float32"
    gather: str = "index"

    def __post_init__(self):
        if self.gather not in ("index", "onehot"):
            raise ValueError(f"ModelConfig.gather must be 'index' or 'onehot', got {self.gather!r}")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"ModelConfig.compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")
        for name in ("hidden", "propagation_steps", "history", "max_neighbors"):
            if getattr(self, name) < 1:
                raise ValueError(f"ModelConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("radius", "handle_radius", "motion_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ModelConfig.{name} must be positive, got {getattr(self, name)}")
        if len(self.action_scale) != 4 or not all(s > 0 for s in self.action_scale):
            raise ValueError(
                f"ModelConfig.action_scale must be 4 positive numbers (dx, dy, dz, dyaw), got {self.action_scale}"
            )


def _matmul(x: jax.Array, w: jax.Array, dtype) -> jax.Array:
    """``x @ w`` in ``dtype``, summed in float32."""
    return jnp.dot(x.astype(dtype), w.astype(dtype), preferred_element_type=jnp.float32).astype(dtype)


@jax.custom_vjp
def _gather_onehot(x: jax.Array, idx: jax.Array) -> jax.Array:
    return x[idx]


def _gather_onehot_fwd(x, idx):
    return x[idx], (idx, x.shape[0])


def _gather_onehot_bwd(res, ct):
    idx, n = res
    onehot = jax.nn.one_hot(idx.reshape(-1), n, dtype=ct.dtype)  # (n·k, n)
    flat = ct.reshape(onehot.shape[0], -1)
    return (onehot.T @ flat).reshape((n,) + ct.shape[idx.ndim :]), None


_gather_onehot.defvjp(_gather_onehot_fwd, _gather_onehot_bwd)


def gather(x: jax.Array, idx: jax.Array, mode: str = "index") -> jax.Array:
    """``x[idx]``: rows (n, ...) of ``x`` at integer ``idx`` (n, k) -> (n, k, ...).

    ``mode="onehot"`` differentiates it as ``onehotᵀ @ cotangent`` (a matrix product)
    instead of a scatter-add; the values are the same.
    """
    return _gather_onehot(x, idx) if mode == "onehot" else x[idx]


class DynState(NamedTuple):
    """What the model needs to predict the next frame.

    Attributes:
      particles: (h, n, 3) the last ``h`` particle sets, oldest first.
      grippers: (2, 4) gripper poses ``(x, y, z, yaw)`` at the newest frame.
    """

    particles: jax.Array
    grippers: jax.Array

    @property
    def current(self) -> jax.Array:
        return self.particles[-1]


def initial_state(particles: jax.Array, grippers: jax.Array, history: int) -> DynState:
    """A state whose history repeats ``particles`` (n, 3): the scene at rest."""
    return DynState(jnp.broadcast_to(particles, (history,) + particles.shape), grippers)


def apply_action(grippers: jax.Array, action: jax.Array) -> jax.Array:
    """Gripper poses (2, 4) after the bimanual action (8,): poses add."""
    return grippers + action.reshape(2, 4)


class Dense(nn.Module):
    """``nn.Dense`` (same parameter names, shapes and initialisers) with a product dtype."""

    features: int
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return _matmul(x, kernel, self.dtype) + bias.astype(self.dtype)


class MLP(nn.Module):
    features: Sequence[int]
    activate_last: bool = False
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x):
        for i, f in enumerate(self.features):
            x = Dense(f, self.dtype, name=f"Dense_{i}")(x)
            if i < len(self.features) - 1 or self.activate_last:
                x = nn.relu(x)
        return x


class BlockDense(nn.Module):
    """A Dense layer on a concatenation ``[x_0, …, x_{m-1}]``, applied block by block.

    ``W·[x_0; …; x_{m-1}] + b = Σ_i W_i x_i + b``: the parameters are those of one
    ``nn.Dense`` of ``sum(block_sizes)`` inputs (same names, shapes and initialiser),
    but each block can be multiplied where it is cheapest. The propagation module uses
    this to multiply particle states once per particle instead of once per edge, and
    the constant edge encoding once per prediction instead of once per message step.
    """

    features: int
    block_sizes: Sequence[int]
    dtype: str = "float32"

    def setup(self):
        self.kernel = self.param("kernel", nn.initializers.lecun_normal(), (sum(self.block_sizes), self.features))
        self.bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))

    def block_kernel(self, i: int) -> jax.Array:
        """``W_i`` (block_sizes[i], features)."""
        start = sum(self.block_sizes[:i])
        return self.kernel[start : start + self.block_sizes[i]]

    def block(self, i: int, x: jax.Array) -> jax.Array:
        """``x (..., block_sizes[i]) @ W_i`` (no bias)."""
        return _matmul(x, self.block_kernel(i), self.dtype)

    def blocks(self, x: jax.Array, *indices: int) -> jax.Array:
        """``x @ [W_i | W_j | …]`` (no bias): one matrix product for several blocks of the same input.

        Returns ``(..., features · len(indices))``; on a GPU one wide product is one kernel launch
        where separate products would be several.
        """
        return _matmul(x, jnp.concatenate([self.block_kernel(i) for i in indices], axis=1), self.dtype)

    def stacked(self, xs: Sequence[jax.Array], first: int) -> jax.Array:
        """``Σ_j x_j @ W_{first+j}`` (no bias) as one product on the concatenated inputs."""
        stop = first + len(xs)
        start = sum(self.block_sizes[:first])
        return _matmul(jnp.concatenate(xs, axis=-1), self.kernel[start : sum(self.block_sizes[:stop])], self.dtype)

    def __call__(self, *xs: jax.Array) -> jax.Array:
        return sum(self.block(i, x) for i, x in enumerate(xs)) + self.bias.astype(self.dtype)


class ParticleGNN(nn.Module):
    """Encoders, propagation with message passing, motion predictor. Outputs (n, 3) motion.

    A message along slot ``k`` of particle ``i`` is
    ``relu(W_e z_ik + W_r h_i + W_s h_{s(i,k)} + b)`` (DPI-Net's relation propagator on
    ``[z_edge, h_receiver, h_sender]``). It is evaluated as written but factored:
    ``W_e z + b`` once per prediction (the edge encoding does not change between
    message-passing steps), ``W_r h`` and ``W_s h`` once per particle and then
    gathered, which takes the propagation from ``3·n·k·w²`` to ``2·n·w²``
    multiply-adds per step (k = 12 slots) without changing the function.
    """

    config: ModelConfig

    @nn.compact
    def __call__(self, node_feat, edge_feat, senders, mask):
        w, dt = self.config.hidden, self.config.compute_dtype
        z_node = MLP((w, w, w), activate_last=True, dtype=dt, name="particle_encoder")(node_feat)
        z_edge = MLP((w, w, w), activate_last=True, dtype=dt, name="edge_encoder")(edge_feat)
        relation = BlockDense(w, (w, w, w), dt, name="relation_propagator")  # [z_edge, h_recv, h_send]
        particle = BlockDense(w, (w, w, w), dt, name="particle_propagator")  # [z_node, agg, h]
        h = z_node
        maskf = mask[..., None].astype(h.dtype)
        edge_term = relation.block(0, z_edge) + relation.bias.astype(dt)  # (n, k, w)
        node_term = particle.block(0, z_node) + particle.bias.astype(dt)  # (n, w)
        for _ in range(self.config.propagation_steps):
            # receivers are the rows; senders[i, k] sends along slot k of particle i
            # one product for W_r h and W_s h, one for W_1 agg + W_2 h: fewer, wider kernels
            recv, send = jnp.split(relation.blocks(h, 1, 2), 2, axis=-1)
            effect = nn.relu(edge_term + recv[:, None, :] + gather(send, senders, self.config.gather)) * maskf
            agg = jnp.sum(effect, axis=1, dtype=jnp.float32).astype(dt)  # 12 slots: sum in f32
            h = nn.relu(node_term + particle.stacked((agg, h), 1)) + h
        return MLP((w, w, 3), dtype=dt, name="motion_predictor")(h).astype(jnp.float32)


def features(config: ModelConfig, state: DynState, action: jax.Array):
    """Node and edge features and the graph of ``state`` under ``action``.

    Returns ``(node_feat (n, F_n), edge_feat (n, k, F_e), graph)``.
    """
    p = state.current
    grip = state.grippers[:, :3]
    attrs = graph_lib.particle_attributes(p, grip, config.handle_radius)
    g = graph_lib.radius_graph(p, attrs, config.radius, config.max_neighbors)
    scale = jnp.tile(jnp.asarray(config.action_scale, p.dtype), 2)
    a = action / scale
    inv_len = 1.0 / config.radius
    hist = state.particles
    vel = (hist[1:] - hist[:-1]) / config.motion_scale  # (h-1, n, 3)
    vel = jnp.moveaxis(vel, 0, 1).reshape(p.shape[0], -1)
    offsets = (p[:, None, :] - grip[None]).reshape(p.shape[0], 6) * (inv_len / 4)
    own = attrs[:, 1:2] * a[:4] + attrs[:, 2:3] * a[4:]  # the action of a particle's own arm
    n = p.shape[0]
    node = jnp.concatenate([attrs, vel, offsets, jnp.broadcast_to(a, (n, 8)), own], axis=-1)
    rel = (gather(p, g.senders, config.gather) - p[:, None, :]) * inv_len
    dist = jnp.linalg.norm(rel + 1e-9, axis=-1, keepdims=True)
    edge = jnp.concatenate([rel, dist, g.edge_type], axis=-1) * g.mask[..., None]
    return node, edge, g


def init_params(config: ModelConfig, key: jax.Array, n_particles: int):
    """Parameters for ``n_particles`` particles (the shapes don't depend on n)."""
    p = jnp.zeros((config.history, n_particles, 3)).at[..., 0].set(jnp.linspace(0, 1, n_particles))
    state = DynState(p, jnp.zeros((2, 4)))
    node, edge, g = features(config, state, jnp.zeros(8))
    return ParticleGNN(config).init(key, node, edge, g.senders, g.mask)["params"]


def predict_motion(config: ModelConfig, params, state: DynState, action: jax.Array):
    """(n, 3) predicted displacement of each particle, and the graph it used."""
    with jax.named_scope("graph"):  # the scopes name the phases in a profile (benchmarks/trace_planner.py)
        node, edge, g = features(config, state, action)
    with jax.named_scope("gnn"):
        out = ParticleGNN(config).apply({"params": params}, node, edge, g.senders, g.mask)
    return out * config.motion_scale, g


def step(config: ModelConfig, params, state: DynState, action: jax.Array) -> DynState:
    """Predict the next state: ``(params, state, action) -> state``."""
    motion, _ = predict_motion(config, params, state, action)
    nxt = state.current + motion
    particles = jnp.concatenate([state.particles[1:], nxt[None]], axis=0)
    return DynState(particles, apply_action(state.grippers, action))


def rollout(config: ModelConfig, params, state: DynState, actions: jax.Array):
    """Predict ``T`` steps under ``actions`` (T, 8). Returns (final state, (T, n, 3) particles)."""

    def body(s, a):
        s = step(config, params, s, a)
        return s, s.current

    return jax.lax.scan(body, state, actions)


@register
@dataclasses.dataclass(frozen=True)
class GNN:
    """The network as a :class:`~soijax.models.base.PlanningModel`: its state is the observation, its points
    the particles."""

    config: ModelConfig = ModelConfig()
    n_particles: int = 128
    kind = "gnn"

    @property
    def history(self) -> int:
        return self.config.history

    def init_params(self, key: jax.Array):
        return init_params(self.config, key, self.n_particles)

    def state(self, obs: DynState) -> DynState:
        return obs

    def step(self, params, state: DynState, action: jax.Array) -> DynState:
        return step(self.config, params, state, action)

    def points(self, state: DynState) -> jax.Array:
        return state.current

    def target_points(self, target: jax.Array) -> jax.Array:
        return target

    def grippers(self, state: DynState) -> jax.Array:
        return state.grippers
