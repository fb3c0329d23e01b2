"""Perception: SOI particles from four RGB-D views, host-side numpy + Open3D.

GPS, the paper's Algorithm 1 (:mod:`~soijax.perception.gps`, its stages in
:mod:`~soijax.perception.stages`); LPS, the convex-hull baseline (:mod:`~soijax.perception.lps`);
:func:`perceive` and frames files (:mod:`~soijax.perception.methods`); :func:`observer` for the
closed loop (:mod:`~soijax.perception.observe`). Both samplers take the views and a
:class:`PerceptionConfig` and return a :class:`Perception`; bad input raises
:class:`PerceptionError` (a ``ValueError``).
"""

from soijax.perception.gps import (
    PAPER_MS,
    PAPER_ROWS,
    Perception,
    PerceptionConfig,
    as_views,
    global_particle_sampling,
    paper_rows,
)
from soijax.perception.lps import local_particle_sampling
from soijax.perception.methods import FRAME_ARRAYS, METHODS, load_frames, perceive, save_frames
from soijax.perception.observe import observer
from soijax.perception.stages import HSVRange, PerceptionError

__all__ = [
    "FRAME_ARRAYS",
    "HSVRange",
    "METHODS",
    "PAPER_MS",
    "PAPER_ROWS",
    "Perception",
    "PerceptionConfig",
    "PerceptionError",
    "as_views",
    "global_particle_sampling",
    "load_frames",
    "local_particle_sampling",
    "observer",
    "paper_rows",
    "perceive",
    "save_frames",
]
