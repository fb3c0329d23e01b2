"""Objects as parameters: named presets of the loop scene (``"bag"``, ``"collar"``, ``"hem"``).

Every object is the same MJCF scene (:func:`soijax.sim.scene.build_mjcf`: a closed
chain of capsules on ball-joint springs, held at two opposite handle links by two
mocap grippers) with its own :class:`~soijax.sim.scene.LoopParams`, and with
gripper-distance bounds scaled to its length. :func:`preset` returns an
:class:`ObjectPreset`; :data:`PRESETS` holds them all.

The presets
-----------
Numbers in brackets are measured in C MuJoCo (:class:`soijax.sim.host.HostLoop`) at
the settled rest pose: ``sag`` is how far the lowest point of the loop hangs below
the grippers, divided by the rest radius; ``G`` is the gravity-bending number of
:func:`gravity_bending_number` (weight per length × radius³ / bending rigidity: above
1 gravity wins over bending, below 1 the loop holds its shape).

``bag`` — the opening rim of a fabric tote bag: the library defaults, unchanged
  (``LoopParams()``, ``SimParams()``, ``Bounds()``), so ``--object bag`` reproduces
  the datasets and the shipped demo model. 16 links, radius 0.15 m: a 0.94 m rim
  (tote openings are ~0.8–1.0 m round). 0.08 kg: the hemmed rim band (~3 cm of
  doubled canvas, ~15–20 g) plus the share of the bag wall that hangs from it,
  lumped into the rim. Bending 0.02 N·m/rad per joint (rigidity k·l ≈ 1.2e-3 N·m²),
  damping 0.004 N·m·s/rad. [sag 0.65, G 2.4]

``collar`` — the ribbed neckband of a T-shirt: small, light, floppy. 24 links
  (the most this module allows, see below), radius 0.0764 m: a 0.48 m collar (adult
  neck openings are ~0.45–0.5 m). 0.02 kg: a 2 cm rib band (~5 g) plus the neckline
  seam and the few cm of jersey next to it. Bending 0.003 N·m/rad per joint over
  2 cm links (rigidity ≈ 6e-5 N·m², 20× below the bag; being also 4× lighter and
  half the size, it is relative to its weight only a quarter floppier than the bag),
  damping 0.0015 (relaxation time ``damping / stiffness`` 0.5 s, the bag's 0.2 s
  order of magnitude; in the action after a full-size step the loop still moves 1 %
  of its radius, the bag 2 %). [sag 0.72, G 3.0]

  *Why not floppier.* The bending stiffness is the lowest that still lets the
  collar open into a short oval when the grippers close in: at 0.002 N·m/rad
  (G 4.5, sag 0.78) the loop at ``d_lb`` is an oval of aspect 1.40, hardly past
  round (1.25); at 0.003 it is 1.67. Softer still, the two halves droop into a cup.

  *Stretch.* A rib knit stretches by 30–50 %, and the chain here is inextensible
  (rigid links, ball joints). Of the two ways to fake it — a soft closing /
  segment constraint, or more links with very low stiffness — this preset takes
  the second: the collar's compliance is in bending (the highest gravity
  number of the three, 50 % more links, so more shape freedom per unit length), and
  its length stays fixed. A soft ``connect`` would put all of the stretch into the two closing
  points as a gap that grows with load (the constraint acts as a spring of
  ``solref`` time constant), which is not how a knit stretches (uniformly); it
  would also break the invariant the data and every test hold the scene to
  (closing gap < 1 mm). The gripper bounds stay below the taut length.

``hem`` — the folded, stitched bottom hem of a T-shirt: larger, heavier, stiff.
  16 links, radius 0.16 m: a 1.0 m hem (a shirt ~50 cm wide laid flat). 0.12 kg:
  the hem band (2.5 cm, three layers of ~150 g/m² jersey, ~11 g) plus the part of
  the shirt body that hangs from it while it is held, lumped in. Bending 0.12
  N·m/rad per joint (rigidity ≈ 7.5e-3 N·m², 6× the bag: the fold and the stitching
  make a hem the stiffest line of a shirt), damping 0.02 (relaxation time 0.17 s, as
  the bag's; 1 % of the radius in the action after a full step). [sag 0.33, G 0.64]

All three use the default :class:`~soijax.sim.scene.SimParams` (2 ms steps, 0.1 s
actions, closing and weld ``solref`` 4 ms): the lighter and the stiffer links are both
stable at that step with the implicit integrator. The closing gap stays < 1 mm over
random feasible actions (measured <= 0.2 mm for bag and collar, 0.5 mm for the stiff
hem, ``tests/test_objects.py``); it only opens past 1 mm in the corner of the bounds
where the grippers sit at ``d_ub`` *and* are turned by a radian or more (at 1.5 rad
of mirrored yaw: bag 5.4 mm, hem 5.7 mm; the hem 1.6 mm already at 1 rad), a
property of the rigid-link scene, not of the presets.

Every preset can be brought from rest into each shape category of
:mod:`soijax.tasks.shapes` (long oval, round, short oval) by
:func:`soijax.tasks.shapes.find_grippers`.

Bounds
------
The bag keeps ``Bounds()`` (``eps`` 0.03 m, ``d_lb`` 0.12 m, ``d_ub`` 0.36 m,
``rot_radius`` 0.1 m). The others are the bag's scaled by the ratio of half-perimeters
(:func:`scaled_bounds`): the gripper distance can reach a fixed fraction of the taut
distance (``d_ub`` = 0.77 of half the loop), the step bound is the same fraction of
the loop's size, and ``rot_radius`` scales too, so the largest yaw per step stays
``eps / rot_radius`` = 0.3 rad. Collar: ``eps`` 0.0153, ``d_lb`` 0.0613, ``d_ub``
0.184, ``rot_radius`` 0.0511; hem: 0.032, 0.128, 0.384, 0.1067.

Limits
------
``n_links`` is a multiple of 4 (the tree splits into four chains) and at most 24:
MJX's compile time grows with the depth of the kinematic tree (``n_links / 4``).

No hanging fabric under the bag rim: the scene is contact-free (contacts are
disabled, nothing would stop a fabric body from passing through the rim or the
grippers) and MJX has no flex, so a fabric sheet would be a grid of capsules on
ball joints — several times the bodies and a deeper tree, hence a much longer MJX
compile and a slower step — for an effect on the rim that is, quasi-statically,
mostly extra weight. That weight is lumped into the rim's mass instead.
"""

from __future__ import annotations

import dataclasses
from typing import Dict

import numpy as np

from soijax.constraints import Bounds
from soijax.sim.scene import LoopParams, SimParams

MAX_LINKS = 24  # MJX compile time grows with the tree depth (n_links / 4)
GRAVITY = 9.81


def loop_length(loop: LoopParams) -> float:
    """Perimeter of the loop's rest polygon, m (the loop is inextensible)."""
    n = loop.n_links
    return float(2 * n * loop.radius * np.sin(np.pi / n))


def gravity_bending_number(loop: LoopParams) -> float:
    """``w·R³ / EI``: weight per length ``w`` × radius³ over the chain's bending rigidity.

    The chain's rigidity is the joint stiffness times the link length (``EI = k·l``).
    Above 1 the loop sags under its own weight, below 1 bending holds its shape.
    """
    length = loop_length(loop)
    w = loop.mass * GRAVITY / length
    ei = loop.bend_stiffness * length / loop.n_links
    return float(w * loop.radius**3 / ei)


_BAG_LOOP = LoopParams()
_BAG_BOUNDS = Bounds()


def scaled_bounds(loop: LoopParams, reference: Bounds = _BAG_BOUNDS, reference_loop: LoopParams = _BAG_LOOP) -> Bounds:
    """``reference`` scaled by the ratio of loop lengths (geometrically similar constraints).

    The bag's own bounds come back unchanged. Values are rounded to 0.1 mm.
    """
    s = loop_length(loop) / loop_length(reference_loop)
    if s == 1.0:
        return reference
    r = lambda x: round(x * s, 4)  # noqa: E731
    b = reference
    return Bounds(eps=r(b.eps), d_lb=r(b.d_lb), d_ub=r(b.d_ub), rot_radius=r(b.rot_radius))


@dataclasses.dataclass(frozen=True)
class ObjectPreset:
    """One object: its scene parameters, its gripper constraints and what it stands for.

    Attributes:
      name: the preset's name (a key of :data:`PRESETS`).
      loop: physical parameters of the loop.
      sim: integration settings.
      bounds: step / gripper-distance constraints for this object's size.
      description: what the object is, in one line.
    """

    name: str
    loop: LoopParams
    sim: SimParams
    bounds: Bounds
    description: str

    def __post_init__(self):
        n = self.loop.n_links
        if n > MAX_LINKS or n % 4:
            raise ValueError(f"{self.name}: n_links must be a multiple of 4 and at most {MAX_LINKS}, got {n}")
        taut = loop_length(self.loop) / 2
        if self.bounds.d_ub >= taut:
            raise ValueError(f"{self.name}: d_ub {self.bounds.d_ub} is beyond the taut distance {taut:.4f}")

    @property
    def length(self) -> float:
        """Loop length (rest polygon perimeter), m."""
        return loop_length(self.loop)

    def plant(self, backend: str = "mujoco"):
        """A stateful scene of this object (:func:`soijax.sim.plant.make_plant`), at rest."""
        from soijax.sim.plant import make_plant

        return make_plant(backend, self.loop, self.sim)


def _make(name: str, loop: LoopParams, description: str, sim: SimParams = SimParams()) -> ObjectPreset:
    return ObjectPreset(name=name, loop=loop, sim=sim, bounds=scaled_bounds(loop), description=description)


PRESETS: Dict[str, ObjectPreset] = {
    p.name: p
    for p in (
        _make("bag", LoopParams(), "opening rim of a fabric tote bag, 0.94 m (the library defaults)"),
        _make(
            "collar",
            LoopParams(
                n_links=24, radius=0.0764, capsule_radius=0.005, mass=0.02, bend_stiffness=0.003, damping=0.0015
            ),
            "T-shirt collar (rib neckband), 0.48 m: light, floppy, many links",
        ),
        _make(
            "hem",
            LoopParams(n_links=16, radius=0.16, capsule_radius=0.008, mass=0.12, bend_stiffness=0.12, damping=0.02),
            "T-shirt bottom hem, 1.0 m: folded and stitched, heavier and stiff",
        ),
    )
}


def preset(name: str) -> ObjectPreset:
    """The preset called ``name`` (see the module docstring); ValueError lists the choices."""
    key = str(name).strip().lower()
    if key not in PRESETS:
        raise ValueError(f"unknown object {name!r}; choose one of: {', '.join(PRESETS)}")
    return PRESETS[key]
