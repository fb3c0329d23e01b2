"""Keypoint graph dynamics baseline, after G-DOOM (Ma, Hsu & Lee, ICRA 2022).

G-DOOM describes a deformable object by a few keypoints found in images, infers a graph
over them, learns graph dynamics on the keypoints and plans with MPC on a keypoint cost.
:class:`KeypointGraph` is that model for our loops, planned by the same solver on the same
hybrid cost as the GNN.

Keypoints: we observe particles, not images, so they are
:func:`~soijax.models.ring.ring_nodes` of the particles: ``K`` points at evenly spaced
angles about the loop's centroid in its best-fit plane, indexed consistently between
frames and between a state and its target. They are geometric, not learned (nothing has to
be learned from pixels), so a keypoint slides along the material as the loop deforms. The
network is permutation equivariant and its ring features invariant to a cyclic shift or
reversal, so only the ring's cyclic order matters.

Graph: the ``K`` keypoints and two grippers, complete and directed. An edge carries the
sender's position relative to the receiver (``length_scale``), its length, the end types
and, between keypoints, their ring separation; in place of G-DOOM's separately inferred
graph, each message is gated by a learned soft adjacency ``σ(w·z_ij + b)``
(``learned_adjacency``). Nodes carry their type, the action (``action_scale``), offsets and
distances to the grippers and, for ``history > 1``, past displacements; no absolute position
enters, so the model is translation invariant like the GNN.

Dynamics: an interaction network (2-layer MLP encoders, ``message_steps`` rounds of
``m_ij = relu(W [z_ij; h_i; h_j] + b)`` gated and averaged, residual node updates with
shared weights) whose decoder predicts each keypoint's displacement (``motion_scale``).

Objective: our keypoints are given, so instead of G-DOOM's contrastive latent objective the
dynamics are trained by direct keypoint prediction, with the GNN's trainer, loss, windows
and split (:func:`~soijax.models.training.train`) against ``ring_nodes`` of the next frame.
:func:`particle_error` resamples predicted keypoints into particles for an error comparable
with the GNN's, with the floor no keypoint model can beat. Measurements: benchmarks/RESULTS.md.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from soijax import costs
from soijax.models import training
from soijax.models.gnn import DynState, apply_action
from soijax.models.registry import register
from soijax.models.ring import ring_nodes, ring_particles
from soijax.models.training import FITTING, TrainConfig, TrainResult


@dataclasses.dataclass(frozen=True)
class GDOOMConfig:
    """Keypoint graph settings.

    Attributes:
      keypoints: ``K``, keypoints around the loop (>= 3). Default 16, from the floor of
        the particle comparison (:func:`particle_error`): a frame's own keypoints,
        resampled into particles, are 1.41 / 0.82 / 0.60 / 0.49 cm (exact hybrid
        distance) from its particles for K = 8 / 12 / 16 / 24 on the bag's dataset
        (200 frames; hem 1.24 / 0.74 / 0.58 / 0.47, collar 0.72 / 0.42 / 0.30 / 0.23).
        About 0.4 cm of it at any K is the phase of the resampled particles along the
        loop, so past 16 the floor falls slowly while the graph grows as ``(K + 2)²``;
        the one-step keypoint loss was the same at 12 and 16 (bag, 12 epochs).
      hidden: width of every MLP layer.
      message_steps: message-passing rounds per prediction.
      history: keypoint sets the state keeps (current one included).
      length_scale: unit of relative positions and distances in the features, m.
      action_scale: normalisation of each arm's ``(dx, dy, dz, dyaw)`` in the features.
      motion_scale: the decoder's output unit, m.
      learned_adjacency: gate each message by a learned function of its edge (a soft,
        state-dependent adjacency); False: every edge of the complete graph counts fully.
    """

    keypoints: int = 16
    hidden: int = 64
    message_steps: int = 2
    history: int = 1
    length_scale: float = 0.1
    action_scale: tuple = (0.02, 0.02, 0.02, 0.1)
    motion_scale: float = 0.01
    learned_adjacency: bool = True

    def __post_init__(self):
        if self.keypoints < 3:
            raise ValueError(f"GDOOMConfig.keypoints must be >= 3, got {self.keypoints}")
        for name in ("hidden", "message_steps", "history"):
            if getattr(self, name) < 1:
                raise ValueError(f"GDOOMConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("length_scale", "motion_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GDOOMConfig.{name} must be positive, got {getattr(self, name)}")
        scale = tuple(self.action_scale)
        if len(scale) != 4 or not all(s > 0 for s in scale):
            raise ValueError(f"GDOOMConfig.action_scale must be 4 positive numbers, got {self.action_scale}")
        object.__setattr__(self, "action_scale", tuple(float(s) for s in scale))  # JSON gives a list


class KeypointState(NamedTuple):
    """The keypoint model's state.

    Attributes:
      keypoints: (h, K, 3) the last ``h`` keypoint sets, oldest first.
      grippers: (2, 4) gripper poses ``(x, y, z, yaw)``.
    """

    keypoints: jax.Array
    grippers: jax.Array

    @property
    def current(self) -> jax.Array:
        return self.keypoints[-1]


NODE_TYPES = 3  # keypoint, gripper 0, gripper 1


def graph_features(config: GDOOMConfig, state: KeypointState, action: jax.Array):
    """Node features (K+2, F_n), edge features (K+2, K+2, F_e) and the edge mask (K+2, K+2).

    Edge ``[i, j]`` is the message from sender ``j`` to receiver ``i``; the mask drops
    the self-edges.
    """
    k = config.keypoints
    x = state.current
    grip = state.grippers[:, :3].astype(x.dtype)
    pos = jnp.concatenate([x, grip], axis=0)  # (N, 3)
    n = k + 2
    types = jnp.concatenate(
        [jnp.tile(jnp.eye(NODE_TYPES, dtype=x.dtype)[:1], (k, 1)), jnp.eye(NODE_TYPES, dtype=x.dtype)[1:]], axis=0
    )  # (N, 3)
    a = action.astype(x.dtype) / jnp.tile(jnp.asarray(config.action_scale, x.dtype), 2)
    own = jnp.concatenate([jnp.zeros((k, 4), x.dtype), a.reshape(2, 4)], axis=0)
    inv = 1.0 / config.length_scale
    off = (pos[:, None, :] - grip[None]) * inv  # (N, 2, 3)
    off_d = jnp.sqrt(jnp.sum(off * off, axis=-1) + 1e-12)  # (N, 2)
    hist = state.keypoints
    vel = jnp.moveaxis((hist[1:] - hist[:-1]) / config.motion_scale, 0, 1).reshape(k, -1)  # (K, 3(h-1))
    vel = jnp.concatenate([vel, jnp.zeros((2, vel.shape[1]), x.dtype)], axis=0)
    node = jnp.concatenate([types, jnp.broadcast_to(a, (n, 8)), own, off.reshape(n, 6), off_d, vel], axis=-1)

    rel = (pos[None, :, :] - pos[:, None, :]) * inv  # sender j relative to receiver i
    dist = jnp.sqrt(jnp.sum(rel * rel, axis=-1, keepdims=True) + 1e-12)
    idx = jnp.arange(n)
    sep = idx[None, :] - idx[:, None]
    both = ((idx < k)[:, None] & (idx < k)[None, :]).astype(x.dtype)
    ring_cos = jnp.cos(2 * jnp.pi * sep / k).astype(x.dtype) * both
    neighbour = ((jnp.abs(sep) % k == 1) | (jnp.abs(sep) % k == k - 1)).astype(x.dtype) * both
    send_t = jnp.broadcast_to(types[None, :, :], (n, n, NODE_TYPES))
    recv_t = jnp.broadcast_to(types[:, None, :], (n, n, NODE_TYPES))
    edge = jnp.concatenate([rel, dist, send_t, recv_t, ring_cos[..., None], neighbour[..., None]], axis=-1)
    mask = 1.0 - jnp.eye(n, dtype=x.dtype)
    return node, edge * mask[..., None], mask


class MLP(nn.Module):
    """Dense layers with ReLU between them, computed in the inputs' and parameters' dtype
    (float64 under x64, which the gradient checks use)."""

    features: Sequence[int]
    activate_last: bool = False

    @nn.compact
    def __call__(self, x):
        for i, f in enumerate(self.features):
            x = nn.Dense(f, name=f"Dense_{i}")(x)
            if i < len(self.features) - 1 or self.activate_last:
                x = nn.relu(x)
        return x


class InteractionNetwork(nn.Module):
    """Encoders, gated message passing and a displacement decoder; outputs (K, 3) in ``motion_scale``.

    A message is ``relu(W_e z_ij + W_r h_i + W_s h_j + b)``, one layer on the
    concatenation ``[z_edge, h_receiver, h_sender]`` evaluated block by block: ``W_e z + b``
    once per prediction (the edges do not change between rounds), ``W_r h`` and ``W_s h``
    once per node, so a round costs ``N²·w`` additions, not ``N²·3w·w`` multiply-adds
    (N = K + 2 nodes, every pair an edge).
    """

    config: GDOOMConfig

    @nn.compact
    def __call__(self, node, edge, mask):
        c = self.config
        w, n = c.hidden, node.shape[0]
        z_node = MLP((w, w), activate_last=True, name="node_encoder")(node)
        z_edge = MLP((w, w), activate_last=True, name="edge_encoder")(edge)
        gate = mask[..., None]
        if c.learned_adjacency:
            gate = gate * nn.sigmoid(nn.Dense(1, name="adjacency")(z_edge))
        kernel = self.param("relation_kernel", nn.initializers.lecun_normal(), (3 * w, w))  # [z_edge, h_recv, h_send]
        bias = self.param("relation_bias", nn.initializers.zeros_init(), (w,))
        update = MLP((w, w), name="update")
        edge_term = z_edge @ kernel[:w] + bias
        h = z_node
        for _ in range(c.message_steps):
            recv, send = h @ kernel[w : 2 * w], h @ kernel[2 * w :]
            msg = nn.relu(edge_term + recv[:, None, :] + send[None, :, :]) * gate
            agg = jnp.sum(msg, axis=1) / (n - 1)  # a mean, so the scale does not grow with K
            h = h + update(jnp.concatenate([h, agg], axis=-1))
        return MLP((w, 3), name="decoder")(h[: c.keypoints])


def _dummy_state(config: GDOOMConfig) -> KeypointState:
    t = 2 * jnp.pi * jnp.arange(config.keypoints) / config.keypoints
    ring = 0.15 * jnp.stack([jnp.cos(t), jnp.sin(t), jnp.zeros_like(t)], axis=1)
    grip = jnp.asarray([[0.15, 0.0, 0.0, 0.0], [-0.15, 0.0, 0.0, 0.0]])
    return KeypointState(jnp.broadcast_to(ring, (config.history,) + ring.shape), grip)


@register
@dataclasses.dataclass(frozen=True)
class KeypointGraph:
    """Keypoint graph dynamics (module docstring) as a :class:`~soijax.models.base.PlanningModel`.

    Attributes:
      config: the :class:`GDOOMConfig`.
      n_particles: particles :meth:`particles` resamples the keypoints into (the
        dataset's particle count); the planner's cost does not use it.
    """

    config: GDOOMConfig = GDOOMConfig()
    n_particles: int = 64
    kind = "gdoom"

    def __post_init__(self):
        if self.n_particles < 3:
            raise ValueError(f"KeypointGraph.n_particles must be >= 3, got {self.n_particles}")

    @property
    def history(self) -> int:
        return self.config.history

    def init_params(self, key: jax.Array):
        node, edge, mask = graph_features(self.config, _dummy_state(self.config), jnp.zeros(8))
        return InteractionNetwork(self.config).init(key, node, edge, mask)["params"]

    def state(self, obs: DynState) -> KeypointState:
        """Keypoints of each observed particle set (h, n, 3) -> (h, K, 3), and the gripper poses."""
        kp = jax.vmap(lambda p: ring_nodes(p, self.config.keypoints))(obs.particles)
        return KeypointState(kp, obs.grippers.astype(kp.dtype))

    def motion(self, params, state: KeypointState, action: jax.Array) -> jax.Array:
        """(K, 3) predicted keypoint displacements, m."""
        node, edge, mask = graph_features(self.config, state, action)
        return InteractionNetwork(self.config).apply({"params": params}, node, edge, mask) * self.config.motion_scale

    def step(self, params, state: KeypointState, action: jax.Array) -> KeypointState:
        nxt = state.current + self.motion(params, state, action).astype(state.keypoints.dtype)
        kp = jnp.concatenate([state.keypoints[1:], nxt[None]], axis=0)
        return KeypointState(kp, apply_action(state.grippers, action.astype(state.grippers.dtype)))

    def points(self, state: KeypointState) -> jax.Array:
        """(K, 3) the current keypoints: what the cost compares."""
        return state.current

    def target_points(self, target: jax.Array) -> jax.Array:
        """(K, 3) keypoints of a target's particles (n, 3)."""
        return ring_nodes(target, self.config.keypoints)

    def grippers(self, state: KeypointState) -> jax.Array:
        return state.grippers

    def particles(self, state: KeypointState) -> jax.Array:
        """(n_particles, 3) the current keypoints resampled into particles along the ring."""
        return ring_particles(state.current, self.n_particles)


def particle_error(
    model: KeypointGraph,
    params,
    particles: np.ndarray,
    grippers: np.ndarray,
    actions: np.ndarray,
    fit: TrainConfig = FITTING,
    which: str = "test",
    max_windows: int = 0,
    batch: int = 256,
) -> dict:
    """One-step particle error of ``model`` on a split's windows, comparable with the GNN's.

    The predicted keypoints are resampled into particles (:meth:`KeypointGraph.particles`)
    and compared with the true next particles. Returns means over the windows, m:
    ``hybrid`` (the training cost ``fit.cost``, the GNN's loss), ``metric``
    (:func:`soijax.costs.hybrid_metric`, exact EMD), the floors of both (the true next
    frame's keypoints resampled the same way) and ``windows``. ``which``: ``"val"`` or
    ``"test"``; ``max_windows``: a fixed random subset of them (0: all).
    """
    from soijax.data.splits import split_episodes, windows

    if which not in ("val", "test"):
        raise ValueError(f"which must be 'val' or 'test', got {which!r}")
    eps = split_episodes(particles.shape[0], fit.split, fit.seed)[1 if which == "val" else 2]
    w = windows(eps, particles.shape[1], 1)
    if max_windows and max_windows < len(w):
        w = w[np.sort(np.random.default_rng(fit.seed).choice(len(w), max_windows, replace=False))]
    h = model.history

    def one(x_hist, g, a, y):
        s = model.step(params, model.state(DynState(x_hist, g)), a)
        pred = model.particles(s)
        floor = ring_particles(ring_nodes(y, model.config.keypoints), model.n_particles)
        return pred, floor, costs.hybrid(pred, y, fit.cost), costs.hybrid(floor, y, fit.cost)

    run = jax.jit(jax.vmap(one))
    out = {"hybrid": [], "hybrid_floor": [], "metric": [], "metric_floor": []}
    for s in range(0, len(w), batch):
        e, t = w[s : s + batch, 0], w[s : s + batch, 1]
        # the history repeats the first frame before an episode starts, as the fitter's windows do
        hist = np.stack([particles[e, np.maximum(t + i - h + 1, 0)] for i in range(h)], axis=1)
        y = particles[e, t + 1]
        pred, floor, hy, hf = run(
            jnp.asarray(hist, jnp.float32),
            jnp.asarray(grippers[e, t], jnp.float32),
            jnp.asarray(actions[e, t], jnp.float32),
            jnp.asarray(y, jnp.float32),
        )
        pred, floor = np.asarray(pred), np.asarray(floor)
        out["hybrid"] += list(np.asarray(hy))
        out["hybrid_floor"] += list(np.asarray(hf))
        out["metric"] += [costs.hybrid_metric(p, q) for p, q in zip(pred, y)]
        out["metric_floor"] += [costs.hybrid_metric(p, q) for p, q in zip(floor, y)]
    res = {k: float(np.mean(v)) for k, v in out.items()}
    res["windows"] = int(len(w))
    return res


# the shipped models' fit: a learned network wants a smaller Adam step than the physical
# baselines' log-parameters (the choice is measured in benchmarks/RESULTS.md)
FIT = dataclasses.replace(
    FITTING, epochs=40, batch_size=32, learning_rate=3e-3, windows_per_epoch=4096, eval_windows=1024
)


def fit_dataset(
    path_to_dataset, out_path, config: GDOOMConfig = GDOOMConfig(), fit: TrainConfig = FIT, progress: bool = True
) -> TrainResult:
    """Train :class:`KeypointGraph` on a dataset and write its model file
    (:func:`~soijax.models.training.train_dataset`), recording the test :func:`particle_error`."""
    return training.train_dataset(
        lambda ds, n: KeypointGraph(config, n),
        path_to_dataset,
        out_path,
        fit,
        progress,
        extra_of=lambda model, result, data: {
            "test_particles": particle_error(model, result.params, *data, fit, "test")
        },
    )


__all__ = [
    "FIT",
    "GDOOMConfig",
    "InteractionNetwork",
    "KeypointGraph",
    "KeypointState",
    "fit_dataset",
    "graph_features",
    "particle_error",
]
