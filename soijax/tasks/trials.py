"""The paper's manipulation tasks as pure descriptions: start state, target, success test.

A :class:`Task` says what a trial asks of a controller; :func:`draw_trial` draws one,
reproducibly from a seed, in the C MuJoCo scene of an object preset. Starts and targets are
states the simulator reached by feasible scripted actions (:func:`move_actions`) from rest,
so every target is reachable; the controller finds its own way. ``servo:A-B`` (the paper's
LO→SO, SO→RO, LO→RO) starts in category ``A`` (:mod:`soijax.tasks.shapes`) and targets
category ``B`` at another pose; ``preserve:A`` (``any`` cycles the categories) targets the
start shape carried by a rigid motion of both grippers, to be reached without deforming.

A draw jitters the category's separation and mirrored yaw from
:func:`~soijax.tasks.shapes.find_grippers`, starts at rest moved by a random rigid offset,
and puts the target a further random rigid motion away (lengths the same for every object,
as the 5 cm threshold is). A draw that starts within ``min_initial`` of its target, or
whose start or target is not of its category, is redrawn from the same stream. The physics
is the preset's by default (``physics="fixed"``, the paper's tables); ``"train"`` simulates
the start and target in physics drawn from ranges around the preset
(:class:`~soijax.scene.PhysicsRanges`, by default :data:`~soijax.sim.objects.FABRIC_RANGES`)
and ``"held_out"`` from just outside them (an unseen object), on a stream of the trial's key
of its own; the category poses are then found on that loop, and an object on which the task
has no such shapes is replaced by the next one drawn. The :class:`Trial` records the loop it
used, which the plant that runs it must be built with.

A trial reports the hybrid distance (:func:`soijax.costs.hybrid_metric`, m) to the target
before the first and after the last step; success is a final distance under ``threshold``.
Preserving trials also report the shape error of every step, the distance to the start
loop carried to the current gripper frame (:func:`carry`): moving is no error, deforming
is. Its episode mean is the preserving table's "mean HD error".
"""

from __future__ import annotations

import dataclasses
import functools
import math
import zlib
from typing import NamedTuple, Optional, Tuple

import numpy as np

from soijax import constraints as cons
from soijax.costs import hybrid_metric
from soijax.scene import LoopParams, PhysicsRanges
from soijax.tasks import shapes

KINDS = ("servo", "preserve")
SERVO_CASES = ("LO-SO", "SO-RO", "LO-RO", "SO-LO", "RO-LO", "RO-SO")
PHYSICS = ("fixed", "train", "held_out")  # where a trial's physics comes from
PHYSICS_TRIES = 5  # objects a trial draws in turn until one has its task's shapes
_PHYSICS_WORD = zlib.crc32(b"trial physics")


@dataclasses.dataclass(frozen=True)
class Task:
    """A manipulation task (see the module docstring for every field's role).

    Attributes:
      name: ``"servo:A-B"`` or ``"preserve:A"`` (``A`` may be ``any`` for preserving).
      steps: control steps a trial runs (10 per second of simulated time).
      threshold: success threshold on the final hybrid distance, m.
      min_initial: every trial starts at least this far from its target, m.
      separation_jitter, yaw_jitter: jitter of the separation (relative) and yaw (rad).
      start_offset, start_turn: the start pose's rigid offset from rest (m; rad).
      target_shift, target_turn: servoing: the target pose's offset from the start (m; rad).
      carry_shift, carry_turn: preserving: the rigid motion from start to target (m; rad).
      settle_actions: zero actions after each scripted motion.
    """

    name: str
    steps: int = 20
    threshold: float = 0.05
    min_initial: float = 0.06
    separation_jitter: float = 0.06
    yaw_jitter: float = 0.1
    start_offset: float = 0.02
    start_turn: float = 0.2
    target_shift: Tuple[float, float] = (0.04, 0.08)
    target_turn: float = 0.25
    carry_shift: Tuple[float, float] = (0.06, 0.10)
    carry_turn: Tuple[float, float] = (0.15, 0.4)
    settle_actions: int = 3

    def __post_init__(self):
        kind, start, target = parse(self.name)  # raises on a bad name
        if self.steps < 1:
            raise ValueError(f"Task.steps must be >= 1, got {self.steps}")
        if not self.threshold > 0:
            raise ValueError(f"Task.threshold must be positive, got {self.threshold}")
        if self.min_initial < 0:
            raise ValueError(f"Task.min_initial must be >= 0, got {self.min_initial}")
        for field in ("target_shift", "carry_shift", "carry_turn"):
            lo, hi = getattr(self, field)
            if not 0 <= lo <= hi:
                raise ValueError(f"Task.{field} must be a range 0 <= low <= high, got {(lo, hi)}")
        if self.settle_actions < 0:
            raise ValueError(f"Task.settle_actions must be >= 0, got {self.settle_actions}")

    @property
    def kind(self) -> str:
        return parse(self.name)[0]

    def categories(self, index: int) -> Tuple[str, str]:
        """(start, target) categories of trial ``index``."""
        _, start, target = parse(self.name)
        if start == "any":
            start = target = shapes.CATEGORIES[index % len(shapes.CATEGORIES)]
        return start, target


def parse(name: str) -> Tuple[str, str, str]:
    """``(kind, start, target)`` of a task name; ValueError lists the valid names."""
    kind, _, case = str(name).partition(":")
    if kind == "servo" and case in SERVO_CASES:
        a, b = case.split("-")
        return kind, a, b
    if kind == "preserve" and (case in shapes.CATEGORIES or case == "any"):
        return kind, case, case
    raise ValueError(f"unknown task {name!r}; choose one of: {', '.join(task_names())}")


def task_names() -> Tuple[str, ...]:
    """Every task name :class:`Task` accepts."""
    return tuple(f"servo:{c}" for c in SERVO_CASES) + tuple(f"preserve:{c}" for c in shapes.CATEGORIES + ("any",))


# the paper's cases: (object, task) of its servoing and preserving tables; the collar's
# servoing case is ours (the paper names none): a collar picked up at two points
# collapses into a short oval, and dressing needs it opened round (SO -> RO)
SERVO_TABLE = (
    ("bag", "servo:LO-SO"),
    ("bag", "servo:SO-RO"),
    ("bag", "servo:LO-RO"),
    ("hem", "servo:LO-RO"),
    ("collar", "servo:SO-RO"),
)
PRESERVE_BAG_TABLE = (("bag", "preserve:LO"), ("bag", "preserve:RO"), ("bag", "preserve:SO"))
PRESERVE_OBJECT_TABLE = (("collar", "preserve:any"), ("hem", "preserve:any"))


class Trial(NamedTuple):
    """One drawn trial: what a controller is given and what it is judged against.

    Attributes:
      task, object: the task's name and the object preset's.
      index: the trial's number within its run; ``seed``: the run's seed.
      key: the trial's integer seed (shooting, perception noise) from (seed, object, task,
        index) only, so a trial is the same in any batch.
      start_category, target_category: what the task asked for.
      start_state: (S,) the physics state to start from (``Plant.set_state``).
      start_particles: (n, 3), start_grippers: (2, 4) at the start.
      target_particles: (n, 3), target_grippers: (2, 4) of the target state.
      initial_distance: hybrid distance start → target, m.
      draws: how many draws it took (1 unless one was rejected).
      physics: the loop the start and target were simulated with, None for the preset's.
    """

    task: str
    object: str
    index: int
    seed: int
    key: int
    start_category: str
    target_category: str
    start_state: np.ndarray
    start_particles: np.ndarray
    start_grippers: np.ndarray
    target_particles: np.ndarray
    target_grippers: np.ndarray
    initial_distance: float
    draws: int
    physics: Optional[LoopParams] = None


# ----------------------------------------------------------------------------- gripper frames


def gripper_frame(grippers) -> Tuple[np.ndarray, float]:
    """(midpoint (3,), heading rad) of gripper poses (2, 4): the heading is the direction of
    the axis from gripper 1 to gripper 0 in the horizontal plane."""
    g = np.asarray(grippers, np.float64)
    r = g[0, :3] - g[1, :3]
    return 0.5 * (g[0, :3] + g[1, :3]), float(math.atan2(r[1], r[0]))


def _rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def carry(points, grippers_from, grippers_to) -> np.ndarray:
    """``points`` (n, 3) moved by the rigid motion taking the gripper frame of ``grippers_from``
    to that of ``grippers_to`` (midpoint translation, yaw about the vertical by the change
    of heading): where the start loop would be had it moved with the grippers, unchanged."""
    m0, h0 = gripper_frame(grippers_from)
    m1, h1 = gripper_frame(grippers_to)
    return (np.asarray(points, np.float64) - m0) @ _rz(h1 - h0).T + m1


def shape_error(points, grippers, start_points, start_grippers) -> float:
    """Hybrid distance, m, between ``points`` and the start loop carried to ``grippers``' frame."""
    return hybrid_metric(points, carry(start_points, start_grippers, grippers))


def pose_at(
    grippers, separation: float, mirrored_yaw: float, rest_grippers, shift=(0.0, 0.0, 0.0), turn: float = 0.0
) -> np.ndarray:
    """(2, 4) gripper poses: the midpoint of ``grippers`` moved by ``shift``, the axis turned
    by ``turn`` from ``grippers``' heading, the two ``separation`` apart, and yaws of
    ``rest_grippers`` plus ``(+mirrored_yaw, −mirrored_yaw)`` plus the total turn from rest."""
    g = np.asarray(grippers, np.float64)
    rest = np.asarray(rest_grippers, np.float64)
    m, heading = gripper_frame(g)
    _, rest_heading = gripper_frame(rest)
    m = m + np.asarray(shift, np.float64)
    h = heading + turn
    u = np.array([math.cos(h), math.sin(h), 0.0])
    z = np.array([0.0, 0.0, 0.5 * (g[0, 2] - g[1, 2])])  # keep any height difference
    out = np.empty((2, 4))
    out[0, :3], out[1, :3] = m + 0.5 * separation * u + z, m - 0.5 * separation * u - z
    total_turn = h - rest_heading
    out[0, 3] = rest[0, 3] + mirrored_yaw + total_turn
    out[1, 3] = rest[1, 3] - mirrored_yaw + total_turn
    return out


def move_actions(g_from, g_to, bounds: cons.Bounds, settle_actions: int = 3) -> np.ndarray:
    """(T, 8) feasible equal steps from gripper poses ``g_from`` to ``g_to`` (2, 4), then zeros.

    The waypoints interpolate the midpoint, the separation, the horizontal heading of the
    axis, the axis' height difference and each yaw linearly, so the gripper distance moves
    monotonically between its two ends (inside the bounds if both ends are) and a pure
    rotation stays a rotation (a straight chord would shorten the distance on the way).
    """
    a, b = np.asarray(g_from, np.float64), np.asarray(g_to, np.float64)
    (ma, ha), (mb, hb) = gripper_frame(a), gripper_frame(b)
    ra, rb = a[0, :3] - a[1, :3], b[0, :3] - b[1, :3]
    sa, sb = np.linalg.norm(ra[:2]), np.linalg.norm(rb[:2])
    za, zb = ra[2], rb[2]
    dh = (hb - ha + math.pi) % (2 * math.pi) - math.pi

    def waypoint(s: float) -> np.ndarray:
        m = ma + s * (mb - ma)
        h = ha + s * dh
        half = 0.5 * np.array(
            [(sa + s * (sb - sa)) * math.cos(h), (sa + s * (sb - sa)) * math.sin(h), za + s * (zb - za)]
        )
        w = np.empty((2, 4))
        w[0, :3], w[1, :3] = m + half, m - half
        w[:, 3] = a[:, 3] + s * (b[:, 3] - a[:, 3])
        return w

    limit = bounds.eps * (1 - 1e-3)
    steps = max(1, math.ceil(np.linalg.norm((b - a).reshape(-1) * bounds.weights) / limit))
    while True:
        ways = np.stack([waypoint(k / steps) for k in range(steps + 1)])
        moves = (ways[1:] - ways[:-1]).reshape(steps, 8)
        if np.all(np.linalg.norm(moves * bounds.weights, axis=1) <= limit) or steps > 1000:
            break
        steps += 1
    return np.concatenate([moves, np.zeros((settle_actions, 8))], axis=0)


# ----------------------------------------------------------------------------- drawing


def trial_key(seed: int, obj: str, task: str, index: int) -> int:
    """The trial's integer seed: (seed, object, task, index) hashed, independent of batches."""
    words = [int(seed) & 0xFFFFFFFF, zlib.crc32(obj.encode()), zlib.crc32(task.encode()), int(index)]
    return int(np.random.SeedSequence(words).generate_state(1)[0])


@functools.lru_cache(maxsize=8)
def _scene(obj: str):
    """(preset, C MuJoCo plant, rest gripper poses) of an object, built once per process."""
    from soijax.sim.host import HostLoop
    from soijax.sim.objects import preset

    p = preset(obj)
    plant = HostLoop(p.loop, p.sim)
    return p, plant, plant.gripper_pose()


def _drive(plant, bounds, actions) -> None:
    g = plant.gripper_pose()
    if not cons.is_feasible(bounds, g, actions):
        raise RuntimeError(
            "a scripted trial motion broke the constraints (a bug: move_actions is feasible by construction)"
        )
    for act in actions:
        plant.step(act)


def _category_pose(rng, obj, category: str, bounds: cons.Bounds, task: Task):
    plan = shapes.find_grippers(obj, category)
    lo, hi = bounds.d_lb * 1.003, bounds.d_ub * 0.997
    d = float(np.clip(plan.separation * (1 + rng.uniform(-1, 1) * task.separation_jitter), lo, hi))
    y = plan.yaw + rng.uniform(-1, 1) * task.yaw_jitter
    return d, y


def _direction(rng) -> np.ndarray:
    phi = rng.uniform(0, 2 * math.pi)
    return np.array([math.cos(phi), math.sin(phi), 0.0])


def trial_loops(obj: str, key: int, physics: str, ranges: Optional[PhysicsRanges] = None) -> tuple:
    """The loops a trial with key ``key`` tries in turn (:data:`PHYSICS`): ``(None,)`` for
    ``"fixed"``, else :data:`PHYSICS_TRIES` draws from ``ranges`` (None:
    :data:`~soijax.sim.objects.FABRIC_RANGES`) around the preset's, on the key's own stream."""
    from soijax.sim.objects import FABRIC_RANGES, preset

    if physics not in PHYSICS:
        raise ValueError(f"a trial's physics must be one of {PHYSICS}, got {physics!r}")
    if physics == "fixed":
        return (None,)
    rng = np.random.default_rng(np.random.SeedSequence((int(key), _PHYSICS_WORD)))
    r, loop = ranges or FABRIC_RANGES, preset(obj).loop
    return tuple(r.draw(loop, rng, held_out=physics == "held_out") for _ in range(PHYSICS_TRIES))


def draw_trial(
    task: Task,
    obj: str,
    index: int,
    seed: int = 0,
    n_particles: int = 64,
    max_draws: int = 50,
    physics: str = "fixed",
    ranges: Optional[PhysicsRanges] = None,
) -> Trial:
    """Trial ``index`` of ``task`` on object preset ``obj`` (see the module docstring).

    Its loop is the first of :func:`trial_loops` ``(obj, key, physics, ranges)`` whose category
    shapes exist (:func:`soijax.tasks.shapes.find_grippers` on that loop) and meet the task
    within ``max_draws`` draws: an object drawn for which the task has no such shapes is
    replaced by the next one drawn.
    """
    key = trial_key(seed, obj, task.name, index)
    failure = None
    for loop in trial_loops(obj, key, physics, ranges):
        try:
            found = _draw(task, obj, loop, key, index, n_particles, max_draws)
        except ValueError as e:  # no shape of a category on this object, or no draw met the task
            failure = e
            continue
        return Trial(task.name, obj, int(index), int(seed), key, *task.categories(index), *found, loop)
    if physics == "fixed":
        raise failure
    raise ValueError(f"{obj} {task.name}: none of the {PHYSICS_TRIES} {physics} objects drawn suits it ({failure})")


def _draw(task: Task, obj: str, loop: Optional[LoopParams], key: int, index: int, n_particles: int, max_draws: int):
    """``(start_state, start_particles, start_grippers, target_particles, target_grippers,
    initial_distance, draws)`` of a trial simulated in ``loop`` (None: the preset's)."""
    p, plant, rest = _scene(obj)
    bounds = p.bounds
    shaped = obj  # whose category poses (shapes.find_grippers): the object's as the trial simulates it
    if loop is not None:
        from soijax.sim.host import HostLoop

        plant = HostLoop(loop, p.sim)
        rest = plant.gripper_pose()
        shaped = dataclasses.replace(p, loop=loop)
    rng = np.random.default_rng(key)
    c0, c1 = task.categories(index)
    for draw in range(1, max_draws + 1):
        d0, y0 = _category_pose(rng, shaped, c0, bounds, task)
        shift = task.start_offset * rng.uniform(-1, 1, 3) * np.array([1.0, 1.0, 0.5])
        g_start = pose_at(rest, d0, y0, rest, shift, rng.uniform(-1, 1) * task.start_turn)
        plant.reset()
        _drive(plant, bounds, move_actions(rest, g_start, bounds, task.settle_actions))
        start_state, start_p, start_g = plant.state(), plant.particles(n_particles), plant.gripper_pose()
        if task.kind == "servo":
            d1, y1 = _category_pose(rng, shaped, c1, bounds, task)
            offset = rng.uniform(*task.target_shift) * _direction(rng)
            g_target = pose_at(g_start, d1, y1, rest, offset, rng.uniform(-1, 1) * task.target_turn)
            plant.reset()
            _drive(plant, bounds, move_actions(rest, g_target, bounds, task.settle_actions))
        else:
            offset = rng.uniform(*task.carry_shift) * _direction(rng)
            turn = rng.choice([-1.0, 1.0]) * rng.uniform(*task.carry_turn)
            m, _ = gripper_frame(start_g)
            g_target = np.empty((2, 4))
            g_target[:, :3] = (start_g[:, :3] - m) @ _rz(turn).T + m + offset
            g_target[:, 3] = start_g[:, 3] + turn
            _drive(plant, bounds, move_actions(start_g, g_target, bounds, task.settle_actions))
        target_p, target_g = plant.particles(n_particles), plant.gripper_pose()
        plant.reset()
        initial = hybrid_metric(start_p, target_p)
        ok_start = shapes.classify(start_p, shapes.gripper_axis(start_g)) == c0
        ok_target = shapes.classify(target_p, shapes.gripper_axis(target_g)) == c1
        if initial >= task.min_initial and ok_start and ok_target:
            break
    else:
        raise ValueError(
            f"{obj} {task.name}: no draw in {max_draws} met the task's conditions (start within "
            f"{100 * task.min_initial:.1f} cm of the target, or a shape not of its category); "
            f"lower Task.min_initial or widen the target offsets"
        )
    for arr in (start_state, start_p, start_g, target_p, target_g):
        arr.setflags(write=False)
    return start_state, start_p, start_g, target_p, target_g, float(initial), draw


__all__ = [
    "KINDS",
    "PHYSICS",
    "PHYSICS_TRIES",
    "PRESERVE_BAG_TABLE",
    "PRESERVE_OBJECT_TABLE",
    "SERVO_CASES",
    "SERVO_TABLE",
    "Task",
    "Trial",
    "carry",
    "draw_trial",
    "gripper_frame",
    "move_actions",
    "parse",
    "pose_at",
    "shape_error",
    "task_names",
    "trial_key",
    "trial_loops",
]
