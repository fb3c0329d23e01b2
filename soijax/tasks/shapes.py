"""Shape categories of a held loop: long oval, round, short oval (``"LO"``, ``"RO"``, ``"SO"``).

:func:`descriptor` measures a loop's particles (n, 3): the normal its opening faces, and
the extents ``major`` >= ``minor`` of the points projected on the plane normal to it, along
their in-plane principal axes. For ordered particles the normal is the vector area ``½ Σ pᵢ
× pᵢ₊₁``, which a loop sagging into a cup or saddle keeps pointing through its opening,
where the best-fit plane's normal can flip sideways; unordered points use the PCA normal.

Round or oval is the shape's; long or short is relative to the grippers: ``"RO"`` when
``major / minor < ROUND_ASPECT``, else ``"LO"`` when the major axis is within 45° of the
gripper axis (stretched between the grippers), ``"SO"`` otherwise (squeezed along them).
Without a gripper axis the chord from particle 0 to ``n // 2`` stands in: it joins the two
handle links. :func:`elongation` ranks shapes: extent along the gripper axis over across.

:func:`find_grippers` simulates (C MuJoCo) a small grid of symmetric targets from rest,
separations in the bounds and mirrored yaws ``(+θ, −θ)``, and of the candidates of the
category with a margin, facing up and closed, returns the one nearest the category's
:data:`NOMINAL_ELONGATION` (log ratio, plus :data:`TILT_WEIGHT` per radian of tilt): the
most typical shape of the category, not the most extreme. Its picks are in
``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING, Callable, NamedTuple, Optional, Sequence, Union

import numpy as np

from soijax.constraints import Bounds, is_feasible

if TYPE_CHECKING:
    from soijax.sim.objects import ObjectPreset

CATEGORIES = ("LO", "RO", "SO")
ROUND_ASPECT = 1.25  # aspect below which a loop is round
ALIGN_COS = math.cos(math.radians(45.0))  # major axis within 45° of the gripper axis: long
NOMINAL_ELONGATION = {"LO": 2.0, "RO": 1.0, "SO": 0.5}
CLASS_MARGIN = 1.1  # find_grippers: aspect >= 1.1·ROUND_ASPECT for ovals, <= ROUND_ASPECT/1.1 for round


class ShapeDescriptor(NamedTuple):
    """What :func:`descriptor` measures (see the module docstring).

    Attributes:
      aspect: ``major / minor`` (>= 1).
      major, minor: extents of the loop along its in-plane principal axes, m.
      normal: (3,) unit normal of the loop's plane, ``normal[2] >= 0``.
      major_axis: (3,) unit in-plane direction of ``major``.
      centre: (3,) centroid of the points.
    """

    aspect: float
    major: float
    minor: float
    normal: np.ndarray
    major_axis: np.ndarray
    centre: np.ndarray

    @property
    def tilt_deg(self) -> float:
        """Angle of ``normal`` from the vertical, degrees."""
        return float(np.degrees(np.arccos(np.clip(self.normal[2], -1.0, 1.0))))


def _points(points) -> np.ndarray:
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 4:
        raise ValueError(f"expected points of shape (n >= 4, 3), got {p.shape}")
    return p


def _normal(c: np.ndarray, ordered: bool) -> np.ndarray:
    n = None
    if ordered:
        va = 0.5 * np.cross(c, np.roll(c, -1, axis=0)).sum(axis=0)
        if np.linalg.norm(va) > 1e-12 * max(1.0, float(np.sum(c * c))):
            n = va
    if n is None:  # unordered, or a loop folded flat: least-variance axis
        n = np.linalg.svd(c, full_matrices=False)[2][2]
    n = n / np.linalg.norm(n)
    return -n if n[2] < 0 else n


def descriptor(points, ordered: bool = True) -> ShapeDescriptor:
    """Aspect, extents and plane of a loop's points ``(n, 3)`` (see the module docstring)."""
    p = _points(points)
    centre = p.mean(axis=0)
    c = p - centre
    normal = _normal(c, ordered)
    q = c - np.outer(c @ normal, normal)
    e1 = np.linalg.svd(q, full_matrices=False)[2][0]
    e1 = e1 - (e1 @ normal) * normal
    e1 = e1 / np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    ext1, ext2 = float(np.ptp(q @ e1)), float(np.ptp(q @ e2))
    if ext2 > ext1:  # extents, not variances, decide which axis is major
        ext1, ext2, e1 = ext2, ext1, e2
    return ShapeDescriptor(
        aspect=ext1 / max(ext2, 1e-12), major=ext1, minor=ext2, normal=normal, major_axis=e1, centre=centre
    )


def gripper_axis(grippers) -> np.ndarray:
    """Unit vector from gripper 1 to gripper 0, from poses ``(2, 4)`` (or positions ``(2, 3)``)."""
    g = np.asarray(grippers, np.float64)
    v = g[0, :3] - g[1, :3]
    return v / np.linalg.norm(v)


def _default_axis(p: np.ndarray) -> np.ndarray:
    return p[0] - p[len(p) // 2]


def _in_plane(axis, normal) -> np.ndarray:
    a = np.asarray(axis, np.float64)
    a = a - (a @ normal) * normal
    norm = np.linalg.norm(a)
    if norm < 1e-6 * max(1.0, float(np.linalg.norm(axis))):
        raise ValueError("the gripper axis is normal to the loop's plane: long / short is undefined")
    return a / norm


def elongation(points, axis=None, ordered: bool = True) -> float:
    """Extent along the gripper ``axis`` (projected on the loop's plane) over the extent across it."""
    p = _points(points)
    d = descriptor(p, ordered)
    a = _in_plane(_default_axis(p) if axis is None else axis, d.normal)
    b = np.cross(d.normal, a)
    q = p - d.centre
    return float(np.ptp(q @ a) / max(np.ptp(q @ b), 1e-12))


def classify_descriptor(d: ShapeDescriptor, axis) -> str:
    """``"LO"``, ``"RO"`` or ``"SO"`` from a descriptor and the gripper axis (see the module docstring)."""
    if d.aspect < ROUND_ASPECT:
        return "RO"
    a = _in_plane(axis, d.normal)
    return "LO" if abs(float(a @ d.major_axis)) >= ALIGN_COS else "SO"


def classify(points, axis=None, ordered: bool = True) -> str:
    """Category of a loop's points ``(n, 3)``: ``"LO"``, ``"RO"`` or ``"SO"``.

    ``axis``: the gripper axis (3,) (:func:`gripper_axis`); ``None`` takes the chord
    from particle 0 to particle ``n // 2`` (the handles, under the particle order of
    :func:`soijax.sim.particles`).
    """
    p = _points(points)
    return classify_descriptor(descriptor(p, ordered), _default_axis(p) if axis is None else axis)


# ----------------------------------------------------------------------------- search


class GripperPlan(NamedTuple):
    """A scripted way from rest to a shape of one category.

    Attributes:
      category: ``"LO"``, ``"RO"`` or ``"SO"``.
      actions: (T, 8) feasible actions from the rest pose (the last ones are zero: settling).
      grippers: (2, 4) gripper poses after ``actions``.
      separation: gripper distance reached, m.
      yaw: mirrored yaw ``θ`` reached (gripper 0 turned by ``+θ``, gripper 1 by ``−θ``), rad.
      particles: (n, 3) the loop after ``actions``.
      descriptor: :func:`descriptor` of ``particles``.
      elongation: :func:`elongation` of ``particles`` about the gripper axis.
      residual: largest closing gap after ``actions``, m.
    """

    category: str
    actions: np.ndarray
    grippers: np.ndarray
    separation: float
    yaw: float
    particles: np.ndarray
    descriptor: ShapeDescriptor
    elongation: float
    residual: float


def target_actions(grippers, bounds: Bounds, separation: float, yaw: float, settle_actions: int = 3) -> np.ndarray:
    """(T, 8) equal feasible steps that move the grippers, symmetrically about their midpoint,
    to distance ``separation`` and mirrored yaw ``(+yaw, −yaw)``; then ``settle_actions`` zeros."""
    g = np.asarray(grippers, np.float64)
    r = g[0, :3] - g[1, :3]
    d0 = float(np.linalg.norm(r))
    u = r / d0
    total = np.zeros((2, 4))
    total[0, :3], total[1, :3] = 0.5 * (separation - d0) * u, -0.5 * (separation - d0) * u
    total[0, 3], total[1, 3] = yaw, -yaw
    norm = float(np.linalg.norm(total.reshape(-1) * bounds.weights))
    steps = max(1, math.ceil(norm / (bounds.eps * (1 - 1e-3))))
    moves = np.tile(total.reshape(-1) / steps, (steps, 1))
    return np.concatenate([moves, np.zeros((settle_actions, 8))], axis=0)


def _resolve(obj, bounds: Optional[Bounds]):
    """``(plant factory, bounds, cache key or None)`` for a preset name, a preset, or a factory."""
    from soijax.sim.objects import ObjectPreset, preset

    if isinstance(obj, str):
        obj = preset(obj)
    if isinstance(obj, ObjectPreset):
        from soijax.sim.host import HostLoop

        b = obj.bounds if bounds is None else bounds
        return (lambda: HostLoop(obj.loop, obj.sim)), b, (obj, b)
    if callable(obj):
        if bounds is None:
            raise ValueError("find_grippers with a plant factory needs bounds")
        return obj, bounds, None
    raise TypeError(f"expected a preset name, an ObjectPreset or a plant factory, got {type(obj).__name__}")


def _grid(bounds: Bounds, separations, yaws):
    if separations is None:  # strictly inside the distance bounds (the constraints tighten them)
        separations = np.linspace(bounds.d_lb * 1.002, bounds.d_ub * 0.998, 9)
    if yaws is None:
        yaws = (0.0, 0.25, 0.5, 0.75)
    return tuple(float(s) for s in separations), tuple(float(y) for y in yaws)


def _simulate(plant, bounds, separations, yaws, settle_actions, n_particles):
    plant.reset()
    g0 = plant.gripper_pose()
    out = []
    for s in separations:
        if not (bounds.d_lb <= s <= bounds.d_ub):
            raise ValueError(f"separation {s} outside [{bounds.d_lb}, {bounds.d_ub}]")
        for y in yaws:
            actions = target_actions(g0, bounds, s, y, settle_actions)
            if not is_feasible(bounds, g0, actions):  # by construction; re-checked on the host
                continue
            plant.reset()
            residual = 0.0
            for a in actions:
                plant.step(a)
                residual = max(residual, float(np.max(plant.closing_residual())))
            p = plant.particles(n_particles)
            g = plant.gripper_pose()
            d = descriptor(p)
            cat = classify_descriptor(d, gripper_axis(g))
            for arr in (actions, g, p):
                arr.setflags(write=False)
            out.append(GripperPlan(cat, actions, g, s, y, p, d, elongation(p, gripper_axis(g)), residual))
    plant.reset()
    return tuple(out)


@functools.lru_cache(maxsize=16)
def _survey_cached(key, separations, yaws, settle_actions, n_particles):
    from soijax.sim.host import HostLoop

    obj, bounds = key
    return _simulate(HostLoop(obj.loop, obj.sim), bounds, separations, yaws, settle_actions, n_particles)


def survey(
    obj: Union[str, "ObjectPreset", Callable],
    bounds: Optional[Bounds] = None,
    separations: Optional[Sequence[float]] = None,
    yaws: Optional[Sequence[float]] = None,
    settle_actions: int = 3,
    n_particles: int = 64,
) -> tuple:
    """Every candidate of :func:`find_grippers`'s grid, simulated: a tuple of :class:`GripperPlan`.

    ``obj``: a preset name, an :class:`~soijax.sim.objects.ObjectPreset` (both cached per
    process), or a zero-argument factory of a plant with ``reset / step / particles /
    gripper_pose / closing_residual`` (then ``bounds`` is required). Each plan's
    ``category`` is its shape's class, whatever it is.
    """
    factory, b, key = _resolve(obj, bounds)
    seps, yws = _grid(b, separations, yaws)
    if key is not None:
        return _survey_cached(key, seps, yws, int(settle_actions), int(n_particles))
    return _simulate(factory(), b, seps, yws, int(settle_actions), int(n_particles))


def _admissible(plan: GripperPlan, category: str, max_tilt_deg: float, max_residual: float) -> bool:
    a = plan.descriptor.aspect
    margin_ok = a <= ROUND_ASPECT / CLASS_MARGIN if category == "RO" else a >= ROUND_ASPECT * CLASS_MARGIN
    return (
        plan.category == category
        and margin_ok
        and plan.descriptor.tilt_deg <= max_tilt_deg
        and plan.residual <= max_residual
    )


def find_grippers(
    obj,
    category: str,
    bounds: Optional[Bounds] = None,
    separations: Optional[Sequence[float]] = None,
    yaws: Optional[Sequence[float]] = None,
    settle_actions: int = 3,
    n_particles: int = 64,
    max_tilt_deg: float = 30.0,
    max_residual: float = 5e-4,
) -> GripperPlan:
    """A feasible scripted action sequence from rest whose final shape is of ``category``.

    ``obj`` and ``bounds`` as :func:`survey`; ``separations``, ``yaws``: the grid (default 9
    distances spanning the bounds, yaw 0 to 0.75 rad); ``settle_actions`` zeros end each
    motion; the opening's normal must lie within ``max_tilt_deg`` of vertical and the
    closing gap stay under ``max_residual`` (m). ValueError when no candidate qualifies
    (it lists the elongations reached).
    """
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; choose one of: {', '.join(CATEGORIES)}")
    plans = survey(obj, bounds, separations, yaws, settle_actions, n_particles)
    ok = [p for p in plans if _admissible(p, category, max_tilt_deg, max_residual)]
    if not ok:
        seen = ", ".join(f"{p.category}@{p.elongation:.2f}" for p in plans)
        raise ValueError(f"no {category} shape on the search grid (category@elongation reached: {seen})")
    target = math.log(NOMINAL_ELONGATION[category])
    return min(ok, key=lambda p: (_score(p, target), p.actions.shape[0]))


TILT_WEIGHT = 0.5  # per radian of tilt: 10° costs as much as a 9 % miss of the nominal elongation


def _score(plan: GripperPlan, log_target: float) -> float:
    return abs(math.log(plan.elongation) - log_target) + TILT_WEIGHT * math.radians(plan.descriptor.tilt_deg)
