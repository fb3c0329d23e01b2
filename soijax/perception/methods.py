"""The perception methods by name: GPS (the paper's) and LPS (the baseline)."""

from __future__ import annotations

from soijax.perception.gps import Perception, PerceptionConfig, global_particle_sampling
from soijax.perception.lps import local_particle_sampling

METHODS = {"gps": global_particle_sampling, "lps": local_particle_sampling}


def perceive(views, config: PerceptionConfig = PerceptionConfig(), method: str = "gps", grippers=None) -> Perception:
    """SOI particles from ``views`` by ``method`` (``"gps"`` or ``"lps"``)."""
    try:
        fn = METHODS[method]
    except KeyError:
        raise ValueError(f"unknown perception method {method!r} (want one of {sorted(METHODS)})") from None
    return fn(views, config, grippers)


__all__ = ["METHODS", "perceive"]
