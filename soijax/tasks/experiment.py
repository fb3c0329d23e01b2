"""What the experiment scripts share: model lookup, the compile cache, JSON output.

The tables and the heat map resolve models the same way (``--model OBJ=PATH``, ``--models
DIR``, else the shipped ones); their planners and costs are ``--planner.FIELD`` and
``--cost.FIELD`` options (:mod:`soijax.config`) over the device's preset and the model's cost.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Dict, Optional, Sequence

import jax
import numpy as np

from soijax.device import defaults
from soijax.tasks.evaluation import default_model


def model_size(size: str) -> str:
    """``size``, or the device's (:func:`soijax.device.defaults`) for ``auto``."""
    return defaults().model_size if size == "auto" else size


def model_path(obj: str, explicit: Dict[str, str], models_dir: Optional[str], size: str) -> Path:
    """The checkpoint for ``obj``: ``--model OBJ=PATH``, else ``--models DIR``, else the shipped one."""
    if obj in explicit:
        return Path(explicit[obj])
    size = model_size(size)
    if models_dir:
        for name in (f"{obj}.msgpack", f"{obj}-{size}.msgpack"):
            if (Path(models_dir) / name).exists():
                return Path(models_dir) / name
        raise FileNotFoundError(f"--models {models_dir}: neither {obj}.msgpack nor {obj}-{size}.msgpack is there")
    return default_model(obj, size)


def parse_models(items: Sequence[str]) -> Dict[str, str]:
    out = {}
    for item in items or ():
        obj, sep, path = item.partition("=")
        if not sep or not obj or not path:
            raise SystemExit(f"--model wants OBJ=PATH (e.g. bag=runs/bag.msgpack), got {item!r}")
        out[obj] = path
    return out


def enable_cache() -> None:
    """JAX's persistent compile cache where ``soijax`` keeps it (``SOIJAX_JAX_CACHE``), unless one is set."""
    import os

    if jax.config.jax_compilation_cache_dir is None:
        cache = os.environ.get("SOIJAX_JAX_CACHE", str(Path.home() / ".cache" / "soijax" / "jax"))
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def device_kind() -> str:
    return jax.devices()[0].device_kind


def clean(x):
    """JSON-safe: NaN and inf become None, numpy scalars plain numbers, tuples lists."""
    if isinstance(x, dict):
        return {str(k): clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, Path):
        return str(x)
    return x


__all__ = [
    "clean",
    "device_kind",
    "enable_cache",
    "model_path",
    "model_size",
    "parse_models",
]
