"""Batched trials of a task: ``soijax evaluate``, one JSONL log line per trial, resumable.

:func:`evaluate` draws the trials of a :class:`~soijax.tasks.trials.Task` on an object
(:func:`~soijax.tasks.trials.draw_trial`), runs them in fixed chunks of ``batch``
scenes at once — a :class:`~soijax.sim.batch.PlantBatch` (MJX ``vmap``ped over trials
on an accelerator, C MuJoCo scenes on a CPU) driven by one
:meth:`~soijax.planning.Controller.solve_batch` per control step — and appends each
trial's record (actions, distances, solve times, success) to a JSONL file as soon as
its chunk finishes. A run killed at any point (SIGKILL included) resumes where it
stopped: the log's first line records the run's configuration and model, a second run
of the same configuration skips the chunks whose trials are all logged, and every
trial's result depends only on its own seed (:func:`~soijax.tasks.trials.trial_key`),
never on the chunk it ran in, so the table is the same. A different configuration on
an existing log is refused (``fresh=True`` starts it over).

The log
-------
One JSON object per line: ``{"kind": "header", ...}`` first (the configuration, the
model's path, fingerprint and configuration, the scene, soijax and jax versions, the
date); ``{"kind": "run", ...}`` each time a process starts on it (device, compile
seconds); then ``{"kind": "trial", ...}`` per trial (see :func:`trial_record`).
:func:`read_log` reads it back (a last line without its newline, from a kill
mid-write, is dropped, and cut off by the next append) and :func:`summarize` makes the
table's numbers. Before anything is compiled the log's directory is checked
(:func:`soijax.fileio.check_writable`): writable, with room for the trials' lines; a
write that fails later on a full or read-only disk is an
:class:`~soijax.fileio.OutputError` naming the log, which keeps whole lines only.

Perception failures
-------------------
With ``perception="gps"`` or ``"lps"`` an observation that fails (perception raised, or
gave too few, non-finite or implausibly moved points) is never planned on: the fallback
of :mod:`soijax.perception.observe` (the model's prediction, then the zero action) takes
over for that trial, and its record says so: ``perception_failures``,
``perception_failed`` (``[observation, reason]`` pairs), ``held_steps`` and
``perception_recovered`` (:func:`perception_record`).
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Dict, List, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from soijax import faults
from soijax.costs import CostConfig, hybrid_metric
from soijax.fileio import check_writable, raise_write_error
from soijax.planning.mpc import PlannerConfig
from soijax.tasks import trials as trials_lib

ASSETS = Path(__file__).resolve().parent.parent / "assets"
MODELS = ASSETS / "models"
PERCEPTION = ("none", "gps", "lps")
MODEL_KINDS = ("gnn", "msm", "fem", "gdoom")

# on two CPU cores the paper's solve (256 samples, 8 refined by 11 L-BFGS steps) of the
# paper-sized model takes tens of seconds; this one, with the small model, about half a
# second (measured: 0.9 s beside other jobs, against 2.7 s for 64 samples, horizon 6, the
# best 2 refined by 6 steps)
CPU_PLANNER = PlannerConfig(horizon=4, samples=32, refine=2, lbfgs_steps=3)
SOLVERS = ("auto", "batch", "each")
CONTROLLERS = ("mpc", "vs")


@dataclasses.dataclass(frozen=True)
class EvaluateConfig:
    """One evaluation run.

    Attributes:
      task: a task name (:func:`soijax.tasks.trials.task_names`).
      object: the object preset the trials are drawn on (bag, collar, hem).
      trials: how many trials (the paper: 60 per case).
      steps: control steps per trial.
      threshold: success threshold on the final hybrid distance, m (the paper's 5 cm).
      seed: the run's seed; trial ``i``'s own seed derives from it.
      model: the dynamics model the MPC plans with: a kind (``gnn``, ``msm``, ``fem``,
        ``gdoom``: the file shipped for the object, :func:`default_model`; the GNN
        paper-sized on an accelerator, small on a CPU) or a model file's path (any kind,
        read by :func:`soijax.models.base.load_model`); empty: ``gnn``. Ignored by
        ``controller="vs"``.
      controller: ``"mpc"`` (the planner with ``model``) or ``"vs"`` (model-free visual
        servoing, :mod:`soijax.control.vs`).
      particles: particles a scene is observed with when the controller has no model file
        to say (``vs``); 0: as many as the object's shipped GNN.
      out: the JSONL log; empty: ``runs/evaluate/<object>_<task>[_<perception>].jsonl``.
      batch: trials run at once (fixed chunks); 0: all of them on an accelerator, 4 on a CPU.
      backend: simulator, ``"auto"`` (MJX on an accelerator, C MuJoCo on a CPU),
        ``"mujoco"`` or ``"mjx"``.
      perception: ``"none"`` (the planner gets the simulator's particles), ``"gps"`` or
        ``"lps"`` (particles perceived from the four rendered RGB-D cameras with depth
        noise); distances are always measured on the simulator's particles.
      planner: MPC settings; None: the paper's on an accelerator, :data:`CPU_PLANNER` on a CPU.
      cost: planning cost; None: the one the model was trained with (its checkpoint's).
      solver: ``"batch"`` (one :meth:`~soijax.planning.Controller.solve_batch` of the whole
        chunk a step), ``"each"`` (one :meth:`~soijax.planning.Controller.solve` per trial)
        or ``"auto"``: batch on an accelerator; each on a CPU, where a batch of 4 took as
        long as 4 solves and twice as long to compile (measured: 105 s against 63 s).
    """

    task: str = "servo:LO-SO"
    object: str = "bag"
    trials: int = 60
    steps: int = 20
    threshold: float = 0.05
    seed: int = 0
    model: str = ""
    out: str = ""
    batch: int = 0
    backend: str = "auto"
    perception: str = "none"
    planner: Optional[PlannerConfig] = None
    cost: Optional[CostConfig] = None
    solver: str = "auto"
    controller: str = "mpc"
    particles: int = 0

    def __post_init__(self):
        trials_lib.parse(self.task)
        from soijax.sim.objects import preset

        preset(self.object)
        for name in ("trials", "steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"EvaluateConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.batch < 0:
            raise ValueError(f"EvaluateConfig.batch must be >= 0 (0: automatic), got {self.batch}")
        if not self.threshold > 0:
            raise ValueError(f"EvaluateConfig.threshold must be positive, got {self.threshold}")
        if self.perception not in PERCEPTION:
            raise ValueError(f"EvaluateConfig.perception must be one of {PERCEPTION}, got {self.perception!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"EvaluateConfig.solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"EvaluateConfig.controller must be one of {CONTROLLERS}, got {self.controller!r}")
        if self.particles < 0:
            raise ValueError(f"EvaluateConfig.particles must be >= 0 (0: the model's), got {self.particles}")
        if self.backend not in ("auto", "mujoco", "mjx"):
            raise ValueError(f"EvaluateConfig.backend must be auto, mujoco or mjx, got {self.backend!r}")

    @property
    def task_spec(self) -> trials_lib.Task:
        return trials_lib.Task(self.task, steps=self.steps, threshold=self.threshold)

    def log_path(self) -> Path:
        if self.out:
            return Path(self.out)
        tail = "" if self.perception == "none" else f"_{self.perception}"
        method = self.method
        head = "" if method == "gnn" else f"{method}_"
        return Path("runs") / "evaluate" / f"{head}{self.object}_{self.task.replace(':', '_')}{tail}.jsonl"

    @property
    def method(self) -> str:
        """``vs``, or the model kind the MPC plans with (a path's kind is read from the file)."""
        if self.controller == "vs":
            return "vs"
        if not self.model or self.model in MODEL_KINDS:
            return self.model or "gnn"
        from soijax.models.base import load_model

        return load_model(self.model).model.kind


def on_accelerator() -> bool:
    return jax.default_backend() != "cpu"


def default_model(obj: str, size: str = "auto", kind: str = "gnn") -> Path:
    """The model file shipped for object ``obj``.

    ``kind`` ``"gnn"``: ``size`` ``"paper"`` (hidden 300), ``"small"`` (hidden 64, what a CPU
    runs quickly) or ``"auto"`` (paper on an accelerator). The baselines (``msm``, ``fem``,
    ``gdoom``) are shipped in one size, ``<obj>-<kind>.msgpack``.
    """
    if kind not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {kind!r}; known: {', '.join(MODEL_KINDS)}")
    if kind != "gnn":
        path = MODELS / f"{obj}-{kind}.msgpack"
        if not path.exists():
            raise FileNotFoundError(
                f"no {kind} model is shipped for {obj!r} ({path}); fit one with "
                f"`soijax fit DATASET --fit.kind {kind} --out PATH` and pass --eval.model PATH"
            )
        return path
    if size == "auto":
        size = "paper" if on_accelerator() else "small"
    if size not in ("paper", "small"):
        raise ValueError(f"model size must be paper, small or auto, got {size!r}")
    path = MODELS / f"{obj}-{size}.msgpack"
    if not path.exists():
        raise FileNotFoundError(
            f"no {size} model is shipped for {obj!r} ({path}); pass --eval.model PATH, or make "
            f"one with experiments/make_models.sh"
        )
    return path


def check_scene(ckpt, obj: str, path) -> None:
    """Refuse a checkpoint trained on another object than ``obj`` (or on no recorded scene)."""
    from soijax.sim.objects import preset

    scene = ckpt.scene
    if scene is None:
        raise ValueError(
            f"{path} records no scene, so it cannot be checked against {obj!r}; retrain it with "
            f"`soijax train` (which records the dataset's scene)"
        )
    p = preset(obj)
    trained_on = scene.object or "a custom loop"
    if (scene.object and scene.object != p.name) or scene.loop != p.loop or scene.sim != p.sim:
        raise ValueError(
            f"{path} was trained on {trained_on} ({scene.loop.n_links} links, radius "
            f"{scene.loop.radius} m), not on the {p.name} ({p.loop.n_links} links, radius "
            f"{p.loop.radius} m): a model only knows the object it learned; pass the {p.name}'s model"
        )
    if scene.bounds != p.bounds:
        raise ValueError(f"{path} was trained with bounds {scene.bounds}, the {p.name} preset has {p.bounds}")


def file_digest(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# ----------------------------------------------------------------------------- the log


def read_log(path) -> Dict:
    """``{"header": dict | None, "runs": [...], "trials": {index: record}}`` of a JSONL log.

    Every record ends with a newline, written in one go (:func:`_append`): a last line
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


def _append(path: Path, records: List[dict]) -> None:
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


# ----------------------------------------------------------------------------- running


class _SceneView:
    """Scene ``i`` of a plant batch as the cameras and perception see a plant."""

    def __init__(self, batch, i: int):
        self._batch, self._i = batch, i
        self.mj_model = batch.mj_model

    def mj_data(self):
        return self._batch.mj_data(self._i)

    def gripper_pose(self):
        return self._batch.gripper_pose()[self._i]

    def particles(self, n: int):
        return self._batch.particles(n)[self._i]


# module level, so that every chunk of every run calls the same compiled functions
_split = jax.jit(jax.vmap(jax.random.split))


@jax.jit
def _scene(state, targets, keys, memory, i):
    """Scene ``i`` of batched solve inputs; ``i`` traced, so one compile serves every scene."""
    return jax.tree.map(lambda x: x[i], (state, targets, keys, memory))


def run_chunk(
    plants,
    controller,
    chunk: List[trials_lib.Trial],
    steps: int,
    n_particles: int,
    observers=None,
    on_step=None,
    solver: str = "batch",
    view=None,
    check=None,
    perception_log=None,
):
    """Run the trials of ``chunk`` at once, one batched solve per step.

    ``view``: called after each step with the :class:`~soijax.planning.closed_loop.StepView`
    of the chunk's first trial (a :class:`soijax.viewer.Recorder`), as
    :func:`~soijax.planning.run_closed_loop` calls its ``on_step``.

    ``plants``: a :class:`~soijax.sim.batch.PlantBatch` of ``len(chunk)`` scenes.
    ``observers``: one ``observe(scene) -> (n, 3)`` per trial, or None for the simulator's
    particles. ``solver``: ``"batch"`` (one batched solve a step) or ``"each"`` (a solve per
    trial, in turn). Each trial's random-shooting stream is ``PRNGKey(trial.key)`` split once a
    step, as :func:`soijax.planning.run_closed_loop` splits its seed, so a trial run here
    takes the same actions as that trial run alone there.

    Perception failures: each trial's observations go through its own
    :class:`~soijax.perception.observe.ObservationGuard` (``check``: its
    :class:`~soijax.perception.observe.ObservationCheck`, None for the defaults), with the
    fallback of :func:`~soijax.planning.run_closed_loop`: a refused observation is replaced
    by the model's prediction, and a trial with nothing safe to plan on executes the zero
    action, its controller memory kept. ``perception_log``: a list that receives one dict a
    trial (:func:`perception_record`'s fields); the simulator's particles are never refused.

    Returns (particles (B, S+1, n, 3), grippers (B, S+1, 2, 4), actions (B, S, 8),
    solve_ms (S,), residual (B, S+1)), all from the simulator.
    """
    from soijax.models import gnn as model_lib
    from soijax.planning.closed_loop import model_predictor, observation_guard, planner_frames, stack_memory

    b = len(chunk)
    h = controller.history
    plants.set_states(np.stack([t.start_state for t in chunk]))
    guards = None
    if observers is not None:
        predict = model_predictor(controller)  # one for all the chunk's trials
        guards = [observation_guard(controller, n_particles, check, predict) for _ in range(b)]
    nothing = np.full((n_particles, 3), np.nan, np.float32)

    def look():
        truth = plants.particles(n_particles)
        if observers is None:
            return truth, truth
        seen = [g.look(obs, _SceneView(plants, i)) for i, (g, obs) in enumerate(zip(guards, observers))]
        return np.stack([nothing if p is None else p for p in seen]), truth

    targets = jnp.asarray(np.stack([t.target_particles for t in chunk]), jnp.float32)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray([t.key % (2**31) for t in chunk], jnp.int32))
    memory = stack_memory(controller.initial_memory(), b)
    seen, truth = look()
    hist = [seen] * h
    parts, grips, resid = [truth], [plants.gripper_pose()], [plants.closing_residual().max(axis=1)]
    actions, solve_ms, held = [], [], []
    for _ in range(steps):
        pair = _split(keys)
        keys, sub = pair[:, 0], pair[:, 1]
        frames = np.stack([planner_frames([f[i] for f in hist], h) for i in range(b)])
        state = model_lib.DynState(jnp.asarray(frames, jnp.float32), jnp.asarray(grips[-1], jnp.float32))
        # never plan on garbage: a trial with no belief, or a state that is not finite, stands still
        hold = np.zeros(b, bool)
        if guards is not None:
            hold = np.array([g.hold() or not np.all(np.isfinite(frames[i])) for i, g in enumerate(guards)])
        t0 = time.perf_counter()
        if solver == "batch":
            res, new_memory = controller.act_batch(state, targets, sub, memory)
            first = res.actions[:, 0]
        else:
            outs = []
            for i in range(b):
                scene = _scene(state, targets, sub, memory, i)
                outs.append((None, scene[3]) if hold[i] else controller.act(*scene))
            first = jnp.stack([jnp.zeros(8, jnp.float32) if r is None else r.actions[0] for r, _ in outs])
            new_memory = jax.tree.map(lambda *m: jnp.stack(m), *[m for _, m in outs])
        a = np.asarray(first)
        hold |= ~np.all(np.isfinite(a), axis=1)  # a planner that failed: stand still, not NaN to the arms
        if hold.any():
            a = np.where(hold[:, None], np.float32(0), a)
            keep = jnp.asarray(hold)
            new_memory = jax.tree.map(
                lambda new, old: jnp.where(keep.reshape((b,) + (1,) * (new.ndim - 1)), old, new), new_memory, memory
            )
        memory = new_memory
        solve_ms.append(1e3 * (time.perf_counter() - t0))
        if guards is not None:
            for i, g in enumerate(guards):
                g.executed(model_lib.DynState(frames[i], np.asarray(grips[-1][i], np.float32)), a[i])
        plants.step(a)
        before = (parts[-1][0], hist[-1][0], grips[-1][0])
        seen, truth = look()
        hist.append(seen)
        parts.append(truth)
        grips.append(plants.gripper_pose())
        resid.append(plants.closing_residual().max(axis=1))
        actions.append(a)
        held.append(hold)
        if view is not None:
            from soijax.planning.closed_loop import StepView, standstill

            first_of = lambda tree: jax.tree.map(lambda x: x[0], tree)  # noqa: E731
            res0 = first_of(res) if solver == "batch" else outs[0][0]
            if hold[0]:
                res0 = standstill(controller.horizon, before[2])
            view(
                StepView(
                    len(actions) - 1,
                    *before,
                    first_of(state),
                    res0,
                    solve_ms[-1],
                    truth[0],
                    seen[0],
                    grips[-1][0],
                    np.asarray(chunk[0].target_particles),
                )
            )
        if on_step is not None:
            on_step()
    if perception_log is not None:
        held_steps = np.stack(held, 1) if held else np.zeros((b, 0), bool)
        for i in range(b):
            ok = guards[i].ok if guards is not None else [True] * (steps + 1)
            reasons = guards[i].reasons if guards is not None else [""] * (steps + 1)
            perception_log.append(perception_record(ok, reasons, held_steps[i]))
    return (np.stack(parts, 1), np.stack(grips, 1), np.stack(actions, 1), np.array(solve_ms), np.stack(resid, 1))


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


class EvaluateResult(NamedTuple):
    path: Path
    summary: dict
    records: List[dict]
    ran: int  # trials run by this call (the rest were in the log already)


def _header(config: EvaluateConfig, model_info: dict, scene, planner, cost, batch, backend, solver) -> dict:
    import soijax

    cfg = {
        "task": config.task,
        "object": config.object,
        "trials": config.trials,
        "steps": config.steps,
        "threshold": config.threshold,
        "seed": config.seed,
        "batch": batch,
        "backend": backend,
        "solver": solver,
        "perception": config.perception,
        "planner": dataclasses.asdict(planner),
        "cost": cost.to_dict(),
    }
    if config.controller != "mpc":  # logs from before other controllers existed stay resumable
        cfg["controller"] = config.controller
    return {
        "kind": "header",
        "format": 1,
        "config": cfg,
        "model": model_info,
        "scene": scene.to_dict(),
        "task_spec": dataclasses.asdict(config.task_spec),
        "soijax": getattr(soijax, "__version__", "?"),
        "jax": jax.__version__,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def _model_info(path, fitted) -> dict:
    info = {
        "path": str(path),
        "sha256": file_digest(path),
        "config": dataclasses.asdict(fitted.model.config),
        "dataset_fingerprint": (fitted.extra or {}).get("dataset_fingerprint"),
    }
    if fitted.model.kind != "gnn":  # a GNN's header reads as it did before other kinds existed
        info["kind"] = fitted.model.kind
    return info


def build_controller(config: EvaluateConfig, planner=None, cost=None):
    """``(controller, model_info, scene, n_particles, planner, cost)`` for ``config``: the MPC with
    its model (checked against the object), or visual servoing."""
    from soijax.models.base import load_model
    from soijax.planning.closed_loop import Controller
    from soijax.sim.objects import preset

    obj = preset(config.object)
    planner = planner or config.planner or (PlannerConfig() if on_accelerator() else CPU_PLANNER)
    if config.controller == "vs":
        from soijax.control.vs import VisualServo, VSConfig
        from soijax.models.checkpoint import load_checkpoint

        reference = load_checkpoint(default_model(config.object))  # the scene (and particle count) trials use
        n = config.particles or reference.scene.n_particles
        scene = dataclasses.replace(reference.scene, n_particles=n)
        vs_config = VSConfig()
        cost = cost or config.cost or CostConfig()
        info = {"kind": "vs", "path": None, "sha256": None, "config": dataclasses.asdict(vs_config)}
        return VisualServo(vs_config, obj.bounds, n), info, scene, n, planner, cost
    model = config.model or "gnn"
    path = default_model(config.object, kind=model) if model in MODEL_KINDS else Path(model)
    fitted = load_model(path)
    check_scene(fitted, config.object, path)
    n = fitted.scene.n_particles
    if config.particles and config.particles != n:
        raise ValueError(
            f"{path} was fitted on {n} particles a scene, not the {config.particles} asked for "
            f"(EvaluateConfig.particles); leave it at 0"
        )
    cost = cost or config.cost or fitted.cost or CostConfig()
    controller = Controller(fitted.model, fitted.params, planner, obj.bounds, cost)
    return controller, _model_info(path, fitted), fitted.scene, n, planner, cost


def _same_run(a: dict, b: dict) -> bool:
    return (
        a["config"] == b["config"]
        and a["model"]["sha256"] == b["model"]["sha256"]
        and a["model"].get("kind") == b["model"].get("kind")
    )


def evaluate(
    config: EvaluateConfig, progress: bool = True, fresh: bool = False, echo=print, controller=None, on_episode=None
) -> EvaluateResult:
    """Run (or resume) the trials of ``config``; return the log's path, summary and records.

    ``controller``: a :class:`~soijax.planning.Controller` to reuse across calls (it must be
    the model of ``config``; its compiled solve is kept), else one is built.
    ``on_episode``: called with the :class:`soijax.viewer.Episode` so far of the first trial this
    call runs, at its start and after each of its steps (a viewer's ``show``; the last call
    holds the whole trial); the trials' results do not depend on it.
    """
    from soijax.sim.batch import make_batch
    from soijax.sim.objects import preset

    obj = preset(config.object)
    built, model_info, scene, n, planner, cost = build_controller(config)
    batch = config.batch or (config.trials if on_accelerator() else 4)
    batch = min(batch, config.trials)
    solver = config.solver
    if solver == "auto":
        solver = "batch" if on_accelerator() else "each"
    backend = config.backend
    if backend == "auto":
        backend = "mjx" if on_accelerator() else "mujoco"
    task = config.task_spec

    path = config.log_path()
    # a trial's line: three particle sets and per-step numbers as text, about 10 bytes a number
    check_writable(path.parent, config.trials * (100 * n + 200 * config.steps + 4096), "evaluation log")
    path.parent.mkdir(parents=True, exist_ok=True)
    header = _header(config, model_info, scene, planner, cost, batch, backend, solver)
    if fresh and path.exists():
        path.unlink()
    log = read_log(path)
    if log["header"] is None:
        if log["trials"]:
            raise ValueError(f"{path} holds trials but no header line; move it away to start over")
        _append(path, [header])
    elif not _same_run(log["header"], header):
        raise ValueError(
            f"{path} is the log of another run (its configuration or model differs from this one); "
            f"pass --fresh to start it over, or another --eval.out"
        )
    done = log["trials"]
    todo = [
        k for k in range(0, config.trials, batch) if any(i not in done for i in range(k, min(k + batch, config.trials)))
    ]
    ran = 0
    if controller is not None and (
        getattr(controller, "planner", None) != getattr(built, "planner", None)
        or getattr(controller, "cost", None) != getattr(built, "cost", None)
        or controller.bounds != obj.bounds
        or type(controller) is not type(built)
    ):
        raise ValueError(
            "the controller passed to evaluate plans with other settings than the run's (planner, cost "
            "or bounds); build it from the same EvaluateConfig, or pass none"
        )
    if todo:
        if controller is None:
            controller = built
        plants = make_batch(backend, obj.loop, obj.sim, batch)
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=config.trials, initial=len(done), desc=f"{config.object} {config.task}", unit="trial")
        t_run = time.time()
        compile_s = None
        for k in todo:
            idx = list(range(k, min(k + batch, config.trials)))
            chunk = [trials_lib.draw_trial(task, config.object, i, config.seed, n) for i in idx]
            chunk = chunk + [chunk[-1]] * (batch - len(chunk))  # the last chunk padded: one compiled shape
            observers = None
            if config.perception != "none":
                from soijax.perception import PerceptionConfig, observer

                observers = [
                    observer(PerceptionConfig(n_particles=n), method=config.perception, seed=t.key) for t in chunk
                ]
            if compile_s is None:  # compile outside the timed steps, on this chunk's shapes
                t0 = time.perf_counter()
                _warm_up(controller, chunk, n, batch, solver)
                compile_s = time.perf_counter() - t0
                _append(
                    path,
                    [
                        {
                            "kind": "run",
                            "device": jax.devices()[0].device_kind,
                            "backend": backend,
                            "compile_s": round(compile_s, 2),
                            "jax": jax.__version__,
                            "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                        }
                    ],
                )
            recorder = None
            if on_episode is not None and ran == 0:
                from soijax.viewer import Recorder, plan_predictor

                t = chunk[0]
                recorder = Recorder(
                    t.target_particles,
                    obj.bounds,
                    config.threshold,
                    plan_predictor(controller),
                    t.target_grippers,
                    label=f"{config.object} {config.task}, trial {t.index}",
                    on_update=on_episode,
                )
                recorder.begin(t.start_particles, t.start_grippers)
            plog = None if observers is None else []
            parts, grips, acts, solve_ms, resid = run_chunk(
                plants, controller, chunk, config.steps, n, observers, solver=solver, view=recorder, perception_log=plog
            )
            recs = [
                trial_record(
                    chunk[j],
                    task,
                    parts[j],
                    grips[j],
                    acts[j],
                    solve_ms,
                    resid[j],
                    batch,
                    None if plog is None else plog[j],
                )
                for j in range(len(idx))
                if idx[j] not in done
            ]
            _append(path, recs)
            faults.checkpoint("evaluate.chunk")
            for r in recs:
                done[r["index"]] = r
            ran += len(recs)
            if bar is not None:
                bar.update(len(recs))
                ok = [r["success"] for r in done.values()]
                bar.set_postfix(success=f"{100 * np.mean(ok):.0f}%")
        if bar is not None:
            bar.close()
        echo(
            f"{config.object} {config.task}: {ran} trials in {time.time() - t_run:.0f} s "
            f"(compile {compile_s:.0f} s) on {jax.devices()[0].device_kind}"
        )
    records = [done[i] for i in sorted(done) if i < config.trials]
    return EvaluateResult(path, summarize(records), records, ran)


def _warm_up(controller, chunk, n, batch, solver) -> None:
    from soijax.models import gnn as model_lib
    from soijax.planning.closed_loop import stack_memory

    h = controller.history
    p = jnp.asarray(np.stack([t.start_particles for t in chunk]), jnp.float32)
    state = model_lib.DynState(
        jnp.repeat(p[:, None], h, axis=1), jnp.asarray(np.stack([t.start_grippers for t in chunk]), jnp.float32)
    )
    targets = jnp.asarray(np.stack([t.target_particles for t in chunk]), jnp.float32)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(batch))
    memory = stack_memory(controller.initial_memory(), batch)
    if solver == "batch":
        jax.block_until_ready(controller.act_batch(state, targets, keys, memory)[0].actions)
    else:  # the same calls as run_chunk's, so that no compile is left for the timed steps
        jax.block_until_ready(controller.act(*_scene(state, targets, keys, memory, 0))[0].actions)


# ----------------------------------------------------------------------------- the numbers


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
    "CPU_PLANNER",
    "format_summary",
    "EvaluateConfig",
    "EvaluateResult",
    "check_scene",
    "default_model",
    "evaluate",
    "perception_record",
    "read_log",
    "run_chunk",
    "summarize",
    "trial_record",
]
