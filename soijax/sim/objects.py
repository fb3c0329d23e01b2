"""Objects as parameters: named presets of the loop scene (``"bag"``, ``"collar"``, ``"hem"``).

Every object is the same MJCF scene (:mod:`soijax.sim.scene`) with its own
:class:`~soijax.scene.LoopParams` (each value's reason beside it in :data:`PRESETS`) and
gripper bounds scaled to its length (:func:`scaled_bounds`). :func:`preset` returns an
:class:`ObjectPreset`, :meth:`ObjectPreset.scene` its :class:`~soijax.scene.SceneSpec`.
How each sags and bends at rest is in ``benchmarks/RESULTS.md`` (Object presets).

The same objects resting on a table, ``bag-table``, ``collar-table`` and ``hem-table``
(:data:`ON_TABLE`), remember their path as fabric does: dry friction in the bending joints
(``bend_friction``: a fifth of the largest moment the loop's own weight puts on a joint at
rest; more holds the loop up against its weight instead of letting it sag) and a table top
(``table_below`` under the handles, about 3 cm above the lowest point the loop hangs to
without it) that the loop's lower part rests and drags on (``table_friction`` 1.0: canvas on
a tablecloth or a rubber mat, whose static coefficients run 0.8-1.2), solved to convergence
(20 solver iterations: friction only holds in a converged solve; the hem's at a 1 ms step, at
which its stiff band no longer pulls its closing connects 1 mm open). How much the settled shape
depends on the path is :func:`soijax.tasks.memory.path_memory`, in ``benchmarks/RESULTS.md``.
Their datasets draw each episode's physics from :data:`FABRIC_RANGES` around the preset's
values (``ObjectPreset.physics``, which :meth:`ObjectPreset.scene` records); the contact-free
:data:`PRESETS`, on which the first shipped datasets and models were made, keep fixed physics.

A knit's stretch is modelled as compliance in bending (more, softer links) at a fixed
length, not as a soft closing ``connect``: that would put all the stretch into the two
closing points and break the < 1 mm closing gap the data and the tests hold the scene to.
No fabric hangs under the bag rim: the scene is contact-free and MJX has no flex, so a
sheet would be a grid of capsules (a deeper tree, a longer compile) for what is,
quasi-statically, mostly extra weight; that weight is in the rim's mass.
"""

from __future__ import annotations

import dataclasses
from typing import Dict

import numpy as np

from soijax.constraints import Bounds
from soijax.scene import LoopParams, PhysicsRanges, SceneSpec, SimParams

MAX_LINKS = 24  # MJX compile time grows with the tree depth (n_links / 4)
GRAVITY = 9.81


def loop_length(loop: LoopParams) -> float:
    """Perimeter of the loop's rest polygon, m (the loop is inextensible)."""
    n = loop.n_links
    return float(2 * n * loop.radius * np.sin(np.pi / n))


def gravity_bending_number(loop: LoopParams) -> float:
    """``w·R³ / EI`` (weight per length, radius, rigidity ``EI = k·l``): above 1 the loop sags, below 1 it holds."""
    length = loop_length(loop)
    w = loop.mass * GRAVITY / length
    ei = loop.bend_stiffness * length / loop.n_links
    return float(w * loop.radius**3 / ei)


_BAG_LOOP = LoopParams()
_BAG_BOUNDS = Bounds()


def scaled_bounds(loop: LoopParams, reference: Bounds = _BAG_BOUNDS, reference_loop: LoopParams = _BAG_LOOP) -> Bounds:
    """``reference`` scaled by the ratio of loop lengths, rounded to 0.1 mm (the bag's come back unchanged).

    Geometrically similar constraints: ``d_ub`` stays the same fraction of the taut
    distance, and the largest yaw per step ``eps / rot_radius`` stays 0.3 rad.
    """
    s = loop_length(loop) / loop_length(reference_loop)
    if s == 1.0:
        return reference
    r = lambda x: round(x * s, 4)  # noqa: E731
    b = reference
    return Bounds(eps=r(b.eps), d_lb=r(b.d_lb), d_ub=r(b.d_ub), rot_radius=r(b.rot_radius))


@dataclasses.dataclass(frozen=True)
class ObjectPreset:
    """One object: the scene's loop, integration settings and bounds, and what it stands for.

    Attributes:
      name: the preset's name (a key of :data:`PRESETS`).
      loop, sim: the :class:`~soijax.scene.SceneSpec` fields of the object.
      bounds: step / gripper-distance constraints for this object's size.
      description: what the object is, in one line.
      physics: the ranges its datasets' episodes draw their physics from (fixed by default).
    """

    name: str
    loop: LoopParams
    sim: SimParams
    bounds: Bounds
    description: str
    physics: PhysicsRanges = PhysicsRanges()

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

    def scene(self, n_particles: int = SceneSpec.n_particles, physics: PhysicsRanges | None = None) -> SceneSpec:
        """The scene record of this object with ``n_particles`` particles per frame.

        ``physics``: the ranges its episodes draw their physics from (None: the preset's own).
        """
        return SceneSpec(
            self.loop, self.sim, self.bounds, n_particles, self.name, self.physics if physics is None else physics
        )

    def plant(self, backend: str = "mujoco"):
        """A stateful scene of this object (:func:`soijax.sim.plant.make_plant`), at rest."""
        from soijax.sim.plant import make_plant

        return make_plant(backend, self.loop, self.sim)


# How much one kind of object differs from the next, as factors on a preset's values
# (:class:`~soijax.scene.PhysicsRanges`), for episodes that each draw their own physics.
FABRIC_RANGES = PhysicsRanges(
    bend_stiffness=(0.7, 1.4),  # two totes or two shirts of one kind differ in bending by about that
    damping=(0.7, 1.4),  # with the stiffness: the relaxation time stays near the preset's
    bend_friction=(0.5, 2.0),  # fabric hysteresis varies more: weave, finish, wear, humidity
    mass=(0.8, 1.25),  # a heavier or lighter canvas or jersey of the same cut
    table_friction=(0.7, 1.3),  # a tablecloth (about 0.7) to a rubber mat (about 1.3)
    table_below=(0.8, 1.25),  # the table a little higher or lower under the handles
)


def _make(name: str, loop: LoopParams, description: str, sim: SimParams = SimParams()) -> ObjectPreset:
    return ObjectPreset(name=name, loop=loop, sim=sim, bounds=scaled_bounds(loop), description=description)


# Every preset keeps the default SimParams: the light and the stiff links are both
# stable at its 2 ms step with the implicit integrator. Relaxation time damping/stiffness
# stays near the bag's 0.2 s, so that an action settles alike on each object.
PRESETS: Dict[str, ObjectPreset] = {
    p.name: p
    for p in (
        # the library defaults, so that --object bag reproduces the datasets and the shipped
        # models: 16 links, radius 0.15 m (a 0.94 m rim; tote openings are 0.8-1.0 m), 0.08 kg
        # (the hemmed rim band plus the share of the wall that hangs from it), bending 0.02 N·m/rad
        _make("bag", LoopParams(), "opening rim of a fabric tote bag, 0.94 m (the library defaults)"),
        _make(
            "collar",
            LoopParams(
                n_links=24,  # the most MJX compiles in reasonable time: more shape freedom per length
                radius=0.0764,  # 0.48 m: adult neck openings are 0.45-0.5 m
                capsule_radius=0.005,
                mass=0.02,  # the rib band, the neckline seam and the jersey next to it
                bend_stiffness=0.003,  # the lowest that still opens into a short oval (softer: a drooping cup)
                damping=0.0015,  # relaxation 0.5 s
            ),
            "T-shirt collar (rib neckband), 0.48 m: light, floppy, many links",
        ),
        _make(
            "hem",
            LoopParams(
                n_links=16,
                radius=0.16,  # 1.0 m: a shirt 50 cm wide laid flat
                capsule_radius=0.008,
                mass=0.12,  # the hem band plus the shirt body that hangs from it
                bend_stiffness=0.12,  # the fold and the stitching make a hem the stiffest line of a shirt
                damping=0.02,  # relaxation 0.17 s
            ),
            "T-shirt bottom hem, 1.0 m: folded and stitched, heavier and stiff",
        ),
    )
}


def _on_table(base: ObjectPreset, description: str, sim: Dict[str, float] | None = None, **loop) -> ObjectPreset:
    loop = dataclasses.replace(base.loop, **loop)
    sim = dataclasses.replace(base.sim, iterations=20, **(sim or {}))
    return ObjectPreset(f"{base.name}-table", loop, sim, scaled_bounds(loop), description, FABRIC_RANGES)


# MuJoCo keeps a constraint's time constant at 2 timesteps or more, so the closing connects
# tighten only with the step: at 1 ms and 0.002 s, half the 2 ms step's, they pull closed four
# times as hard, and the same 0.1 s action is 100 physics steps
_HALF_STEP = dict(timestep=0.001, move_steps=50, settle_steps=50, closing_solref=0.002)


ON_TABLE: Dict[str, ObjectPreset] = {
    p.name: p
    for p in (
        # bending 0.007 N·m/rad (EI = 4e-4 N·m², a 4 cm band of heavy canvas folded in a hem):
        # the bag's 0.02 holds the rim so close to its circle that the table's friction cannot
        # keep a dragged shape (measured in benchmarks/RESULTS.md); relaxation stays 0.2 s
        _on_table(
            PRESETS["bag"],
            "the bag's rim, softer, its lower part resting on a table 7 cm under the handles",
            bend_stiffness=0.007,
            damping=0.0014,
            bend_friction=0.002,
            table_below=0.07,
        ),
        _on_table(
            PRESETS["collar"],
            "the collar of a shirt lying on a table, the neckline lifted by two points",
            bend_friction=0.00025,
            table_below=0.025,
        ),
        # at the 2 ms step the stiff, heavy band pulled nearly taut and dragged on the table opened its
        # closing connects by up to 1.4 mm (the < 1 mm the data hold the loop to); at 1 ms, 0.6 mm
        _on_table(
            PRESETS["hem"],
            "the hem of a shirt lying on a table, lifted by two points",
            sim=_HALF_STEP,
            bend_friction=0.0048,
            table_below=0.024,
        ),
    )
}


def preset(name: str) -> ObjectPreset:
    """The preset called ``name`` (of :data:`PRESETS` or :data:`ON_TABLE`); ValueError lists the choices."""
    key = str(name).strip().lower()
    found = PRESETS.get(key) or ON_TABLE.get(key)
    if found is None:
        raise ValueError(f"unknown object {name!r}; choose one of: {', '.join([*PRESETS, *ON_TABLE])}")
    return found
