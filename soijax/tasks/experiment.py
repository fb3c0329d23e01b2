"""What the experiment scripts share: model lookup, planner overrides from the command line, JSON output.

``experiments/manipulation_tables.py`` and ``experiments/mpc_heatmap.py`` both resolve
models (``--model OBJ=PATH``, ``--models DIR``, else the shipped ones), planners (the
default one of the device, with ``--horizon``/``--samples``/... overrides) and costs (the
model's own, with ``--sinkhorn-iterations``) the same way; the scripts import only the
library, so these live here.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path
from typing import Dict, Optional, Sequence

import jax
import numpy as np

from soijax.costs import CostConfig
from soijax.planning.mpc import PlannerConfig
from soijax.tasks.evaluation import CPU_PLANNER, default_model, on_accelerator


def add_planner_args(ap: argparse.ArgumentParser, horizon: bool = True, lbfgs: bool = True) -> None:
    """Planner and cost overrides: unset ones keep the default planner (the paper's on an
    accelerator, evaluate's CPU_PLANNER on a CPU) and the cost the model was trained with."""
    g = ap.add_argument_group("planner overrides")
    if horizon:
        g.add_argument("--horizon", type=int, default=None)
    g.add_argument("--samples", type=int, default=None)
    g.add_argument("--refine", type=int, default=None)
    if lbfgs:
        g.add_argument("--lbfgs-steps", type=int, default=None)
    g.add_argument("--linesearch", choices=("backtracking", "parallel", "zoom", "none"), default=None)
    g.add_argument("--sinkhorn-iterations", type=int, default=None, help="of the planning cost")


def base_planner(args) -> PlannerConfig:
    base = PlannerConfig() if on_accelerator() else CPU_PLANNER
    over = {
        k: getattr(args, a)
        for k, a in (
            ("horizon", "horizon"),
            ("samples", "samples"),
            ("refine", "refine"),
            ("lbfgs_steps", "lbfgs_steps"),
            ("linesearch", "linesearch"),
        )
        if getattr(args, a, None) is not None
    }
    return dataclasses.replace(base, **over)


def planning_cost(args, ckpt) -> CostConfig:
    """The model's own cost (``ckpt``: a checkpoint or model file; None: the default cost), with the overrides."""
    cost = (ckpt.cost if ckpt is not None else None) or CostConfig()
    if getattr(args, "sinkhorn_iterations", None) is not None:
        cost = dataclasses.replace(cost, sinkhorn_iterations=args.sinkhorn_iterations)
    return cost


def model_size(size: str) -> str:
    if size == "auto":
        return "paper" if on_accelerator() else "small"
    return size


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
    "add_planner_args",
    "base_planner",
    "clean",
    "device_kind",
    "enable_cache",
    "model_path",
    "model_size",
    "parse_models",
    "planning_cost",
]
