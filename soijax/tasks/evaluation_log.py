"""The evaluation log: one JSONL file a run, one line a trial, readable after a kill.

One JSON object per line: ``{"kind": "header", ...}`` first (the configuration, the
model's path, fingerprint and configuration, the scene, soijax and jax versions, the
date); ``{"kind": "run", ...}`` each time a process starts on it (device, compile
seconds); then ``{"kind": "trial", ...}`` per trial (:func:`trial_record`). Every record is
written whole and flushed (:func:`append`), so a run killed at any point leaves whole
lines, a torn last one at most, which :func:`read_log` drops and the next append cuts off.
:func:`run_identity` reads a header of any format as today's, so that a run resumes the log
its own configuration wrote. A write that fails on a full or read-only disk is an :class:`~soijax.fileio.OutputError`
naming the log. :func:`summarize` makes a case's table numbers from its trial records.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from soijax import faults
from soijax.costs import CostConfig, hybrid_metric
from soijax.fileio import raise_write_error
from soijax.planning.mpc import PlannerConfig
from soijax.tasks import trials as trials_lib

# 2: every key of the configuration and the model's kind written; 1 left out the defaults
# (controller mpc, physics fixed, model kind gnn) and the planner fields added since
HEADER_FORMAT = 2
# PlannerConfig fields whose default runs another program than a header without them ran
PLANNER_BEFORE = {"hoist": False}


def file_digest(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_log(path) -> Dict:
    """``{"header": dict | None, "runs": [...], "trials": {index: record}}`` of a JSONL log.

    Every record ends with a newline, written in one go (:func:`append`): a last line
    without one was cut short by a kill and is dropped unread, even when what is there
    happens to parse (a kill just before the newline); the next append cuts it off. Any
    other unreadable line is an error.
    """
    path = Path(path)
    out = {"header": None, "runs": [], "trials": {}}
    if not path.exists():
        return out
    lines = path.read_bytes().split(b"\n")
    for k, line in enumerate(lines[:-1]):  # lines[-1]: after the last newline, empty or torn
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):  # a binary file passed as the log reads as not JSON
            if k == len(lines) - 1:  # torn last line (no newline yet): the kill came mid-write
                break
            raise ValueError(f"{path}: line {k + 1} is not JSON; the log is damaged (move it away to start over)")
        kind = rec.get("kind") if isinstance(rec, dict) else None
        if not isinstance(kind, str) or (kind == "trial" and not isinstance(rec.get("index"), int)):
            raise ValueError(
                f"{path}: line {k + 1} is not a record of an evaluation log (a JSON object with a "
                f'"kind"); pass another --eval.out, or move the file away to start over'
            )
        if kind == "header":
            out["header"] = rec
        elif kind == "run":
            out["runs"].append(rec)
        elif kind == "trial":
            out["trials"][int(rec["index"])] = rec
    return out


def _as_today(cls, recorded: dict, before: dict) -> dict:
    """``recorded`` (a dataclass's fields) with the fields it lacks: ``before``'s, else the defaults."""
    from soijax.config import from_dict

    try:
        return dataclasses.asdict(from_dict(cls, {**before, **recorded}))
    except (TypeError, ValueError):  # a field gone since, or a value refused now: no run of today's
        return recorded


def run_identity(header: dict) -> dict:
    """What a log's runs share, from its header (of any format) in today's layout: the
    configuration (the resolved planner and cost included) and the model's digest and kind.

    A run appends to a log only where the two are equal. A key a format-1 header left out
    takes the value it meant; a planner or cost field missing from a header did not exist
    when it was written and takes the value that runs the program the log ran
    (:data:`PLANNER_BEFORE`, else the field's default). Compared as JSON reads it back
    (tuples as lists).
    """
    cfg = {"controller": "mpc", "physics": "fixed", **(header.get("config") or {})}
    if isinstance(cfg.get("planner"), dict):
        cfg["planner"] = _as_today(PlannerConfig, cfg["planner"], PLANNER_BEFORE)
    if isinstance(cfg.get("cost"), dict):
        cfg["cost"] = _as_today(CostConfig, cfg["cost"], {})
    model = header.get("model") or {}
    return json.loads(
        json.dumps({"config": cfg, "model": {"sha256": model.get("sha256"), "kind": model.get("kind", "gnn")}})
    )


def append(path: Path, records: List[dict]) -> None:
    """Append whole lines and flush them to disk: what was written survives a kill.

    A torn last line (a kill in the middle of a write) is cut off first, so that the log
    stays one JSON object per line."""
    text = "".join(json.dumps(r, separators=(",", ":")) + "\n" for r in records)
    try:
        with open(path, "ab+") as f:
            size = f.seek(0, os.SEEK_END)
            if size:
                f.seek(max(0, size - (1 << 20)))
                tail = f.read()
                if not tail.endswith(b"\n"):
                    cut = tail.rfind(b"\n")
                    f.truncate(size - len(tail) + cut + 1 if cut >= 0 else max(0, size - len(tail)))
            f.seek(0, os.SEEK_END)
            data = text.encode()
            if faults.armed("evaluate.append"):  # a kill test's torn line: all but half the last line, then the kill
                last = data.rfind(b"\n", 0, len(data) - 1) + 1  # where the last line starts
                cut = last + (len(data) - last) // 2
                f.write(data[:cut])
                f.flush()
                faults.checkpoint("evaluate.append")
                data = data[cut:]
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:  # full or read-only: one line naming the log and the fix; the log keeps whole lines
        raise_write_error(path, e)


def _round(a, digits: int = 7):
    return np.round(np.asarray(a, np.float64), digits).tolist()


def trial_record(
    trial: trials_lib.Trial,
    task: trials_lib.Task,
    particles,
    grippers,
    actions,
    solve_ms,
    residual,
    batch: int,
    perception: Optional[dict] = None,
) -> dict:
    """The log line of one finished trial.

    ``particles`` (S+1, n, 3) and ``grippers`` (S+1, 2, 4) are the simulator's, before each
    step and at the end; ``actions`` (S, 8); ``solve_ms`` (S,) the wall time of each
    batched solve (``batch`` scenes at once); ``residual`` (S+1,) the closing gap, m.
    Distances in cm; ``error_cm`` is what the tables average over successful trials: the
    final distance for servoing, the episode's mean shape error for preserving.
    ``actions_sha256``: SHA-256 of the executed actions as float32 bytes (``actions`` itself is
    rounded to 9 decimals). ``perception``: the trial's :func:`perception_record` (runs that
    perceive), added as is.
    """
    dist = np.array([hybrid_metric(p, trial.target_particles) for p in particles])
    rec = {
        "kind": "trial",
        "index": trial.index,
        "key": trial.key,
        "task": trial.task,
        "object": trial.object,
        "start_category": trial.start_category,
        "target_category": trial.target_category,
        "draws": trial.draws,
        "initial_cm": 100 * float(dist[0]),
        "final_cm": 100 * float(dist[-1]),
        "ratio": float(dist[-1] / dist[0]),
        "success": bool(dist[-1] < task.threshold),
        "distance_cm": _round(100 * dist, 4),
    }
    if task.kind == "preserve":
        shape = np.array(
            [
                trials_lib.shape_error(p, g, trial.start_particles, trial.start_grippers)
                for p, g in zip(particles, grippers)
            ]
        )
        rec["shape_error_cm"] = _round(100 * shape, 4)
        rec["mean_shape_error_cm"] = 100 * float(shape[1:].mean())
        rec["error_cm"] = rec["mean_shape_error_cm"]
    else:
        rec["error_cm"] = rec["final_cm"]
    rec.update(
        {
            "actions": _round(actions, 9),
            # the executed float32 actions bit for bit: two runs of one command compare on this
            "actions_sha256": hashlib.sha256(np.ascontiguousarray(actions, np.float32).tobytes()).hexdigest(),
            "solve_ms": _round(solve_ms, 3),
            "batch": int(batch),
            "closing_gap_mm": 1e3 * float(np.max(residual)),
            "start": _round(trial.start_particles, 5),
            "target": _round(trial.target_particles, 5),
            "final": _round(particles[-1], 5),
            "start_grippers": _round(trial.start_grippers, 6),
            "target_grippers": _round(trial.target_grippers, 6),
            "final_grippers": _round(grippers[-1], 6),
        }
    )
    if perception is not None:
        rec.update(perception)
    return rec


def perception_record(ok, reasons, held) -> dict:
    """A trial's perception fields: ``ok`` and ``reasons`` one per observation (S+1, the first
    before step 0), ``held`` one per step.

    ``perception_failures``: observations refused; ``perception_failed``: ``[observation,
    reason]`` of each (observation ``t`` is the one after ``t`` steps); ``held_steps``: the
    steps that executed the zero action without planning; ``perception_recovered``: false
    when the trial's last observation was refused (it ended blind).
    """
    failed = [[t, r] for t, (good, r) in enumerate(zip(ok, reasons)) if not good]
    return {
        "perception_failures": len(failed),
        "perception_failed": failed,
        "held_steps": [int(t) for t in np.flatnonzero(np.asarray(held, bool))],
        "perception_recovered": bool(ok[-1]) if len(ok) else True,
    }


def summarize(records: List[dict]) -> dict:
    """The table's numbers for one case, from its trial records.

    ``mean_cm`` ± ``std_cm``: the error (``error_cm``) over the *successful* trials, as the
    paper reports it; ``success_rate`` in %; medians of the initial and final distances
    and of their ratio over all trials; ``solve_ms``: median per batched step (with the
    batch size), ``scenes_per_s``: scenes solved per second in those steps.
    """
    if not records:
        return {"trials": 0}
    ok = [r for r in records if r["success"]]
    err = np.array([r["error_cm"] for r in ok])
    solve = np.concatenate([r["solve_ms"] for r in records])
    batch = records[0]["batch"]
    out = {
        "task": records[0]["task"],
        "object": records[0]["object"],
        "trials": len(records),
        "successes": len(ok),
        "success_rate": 100.0 * len(ok) / len(records),
        "mean_cm": float(err.mean()) if len(ok) else float("nan"),
        "std_cm": float(err.std()) if len(ok) else float("nan"),
        "median_initial_cm": float(np.median([r["initial_cm"] for r in records])),
        "min_initial_cm": float(np.min([r["initial_cm"] for r in records])),
        "median_final_cm": float(np.median([r["final_cm"] for r in records])),
        "median_ratio": float(np.median([r["ratio"] for r in records])),
        "solve_ms": float(np.median(solve)),
        "batch": batch,
        "scenes_per_s": float(1e3 * batch / np.median(solve)),
    }
    if "mean_shape_error_cm" in records[0]:
        out["median_shape_error_cm"] = float(np.median([r["mean_shape_error_cm"] for r in records]))
    return out


def format_summary(s: dict) -> str:
    """A few lines of a :func:`summarize` result, for the terminal."""
    if not s.get("trials"):
        return "no trials"
    err = (
        f"error over the successful {s['mean_cm']:.2f} ± {s['std_cm']:.2f} cm"
        if s["successes"]
        else "no error to average (none succeeded)"
    )
    lines = [
        f"{s['object']} {s['task']}: {s['successes']}/{s['trials']} succeeded ({s['success_rate']:.1f} %), {err}",
        f"  distance to target, median: initial {s['median_initial_cm']:.2f} cm (min {s['min_initial_cm']:.2f}), "
        f"final {s['median_final_cm']:.2f} cm, final/initial {s['median_ratio']:.3f}",
    ]
    if "median_shape_error_cm" in s:
        lines.append(
            f"  shape error over the episode, median of the trials' means: {s['median_shape_error_cm']:.2f} cm"
        )
    lines.append(
        f"  solve: median {s['solve_ms']:.0f} ms a step for {s['batch']} scenes at once "
        f"({s['scenes_per_s']:.1f} scenes/s)"
    )
    return "\n".join(lines)


__all__ = [
    "HEADER_FORMAT",
    "PLANNER_BEFORE",
    "append",
    "file_digest",
    "format_summary",
    "perception_record",
    "read_log",
    "run_identity",
    "summarize",
    "trial_record",
]
