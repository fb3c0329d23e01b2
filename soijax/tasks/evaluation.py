"""``soijax evaluate``: batched trials of a task, one log line per trial, resumable.

:func:`evaluate` draws the trials of a :class:`~soijax.tasks.trials.Task` on an object
(:func:`~soijax.tasks.trials.draw_trial`) and runs them in fixed chunks of ``batch``
scenes with :func:`soijax.control.runner.run_episodes` (a
:class:`~soijax.sim.batch.PlantBatch`: MJX on an accelerator, C MuJoCo on a CPU), appending
each trial's record to the JSONL log (:mod:`soijax.tasks.evaluation_log`) as soon as its
chunk finishes. A killed run resumes where it stopped: the log's header records the
configuration and model, a second run of the same configuration skips the chunks whose
trials are all logged, and a trial's result depends only on its own seed
(:func:`~soijax.tasks.trials.trial_key`), never on its chunk, so the table is the same. A
different configuration on an existing log is refused (``fresh=True`` starts it over).
With ``perception`` ``gps`` or ``lps`` a refused observation is never planned on
(:mod:`soijax.perception.observe`), and the trial's record says so
(:func:`~soijax.tasks.evaluation_log.perception_record`).
"""

from __future__ import annotations

import dataclasses
import datetime
import time
from pathlib import Path
from typing import Any, List, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from soijax import faults
from soijax.costs import CostConfig
from soijax.device import defaults
from soijax.fileio import check_writable
from soijax.planning.mpc import PlannerConfig
from soijax.scene import FACTOR_FIELDS
from soijax.tasks import trials as trials_lib
from soijax.tasks.evaluation_log import (
    HEADER_FORMAT,
    append,
    file_digest,
    format_summary,
    perception_record,
    read_log,
    run_identity,
    summarize,
    trial_record,
)
from soijax.tasks.run_config import RunConfig, model_kinds

_append = append  # the name the fault tests arm
ASSETS = Path(__file__).resolve().parent.parent / "assets"
MODELS = ASSETS / "models"
SOLVERS = ("auto", "batch", "each")


@dataclasses.dataclass(frozen=True)
class EvaluateConfig(RunConfig):
    """One evaluation run: a :class:`~soijax.tasks.run_config.RunConfig` and these.

    Attributes:
      trials: how many trials (the paper: 60 per case).
      batch: trials run at once (fixed chunks); 0: the device's (:func:`soijax.device.defaults`).
      solver: ``batch`` (one batched solve of the chunk a step), ``each`` (one solve per
        trial) or ``auto``: the device's.
      particles: particles a scene is observed with when the controller has no model file
        to say (``vs``); 0: as many as the object's shipped GNN.
      physics: the trials' physics (:data:`soijax.tasks.trials.PHYSICS`): ``fixed`` (the
        preset's), ``train`` (drawn from the model's training ranges, or
        :data:`~soijax.sim.objects.FABRIC_RANGES` if it learned fixed physics) or ``held_out``
        (from just outside them); other than fixed, each trial runs in C MuJoCo in its own loop.
    """

    trials: int = 60
    batch: int = 0
    solver: str = "auto"
    particles: int = 0
    physics: str = "fixed"

    _positive = ("trials",)

    def __post_init__(self):
        super().__post_init__()
        if self.batch < 0:
            raise ValueError(f"EvaluateConfig.batch must be >= 0 (0: automatic), got {self.batch}")
        if self.solver not in SOLVERS:
            raise ValueError(f"EvaluateConfig.solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.particles < 0:
            raise ValueError(f"EvaluateConfig.particles must be >= 0 (0: the model's), got {self.particles}")
        if self.physics not in trials_lib.PHYSICS:
            raise ValueError(f"EvaluateConfig.physics must be one of {trials_lib.PHYSICS}, got {self.physics!r}")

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
        if self.model_kind is not None:
            return self.model_kind
        from soijax.models import load_model

        return load_model(self.model).model.kind


def default_model(obj: str, size: str = "auto", kind: str = "gnn") -> Path:
    """The model file shipped for object ``obj``.

    ``kind`` ``"gnn"``: ``size`` ``"paper"`` (hidden 300), ``"small"`` (hidden 64, what a CPU
    runs quickly) or ``"auto"`` (paper on an accelerator). The baselines (``msm``, ``fem``,
    ``gdoom``) are shipped in one size, ``<obj>-<kind>.msgpack``.
    """
    if kind not in model_kinds():
        raise ValueError(f"unknown model kind {kind!r}; known: {', '.join(model_kinds())}")
    if kind != "gnn":
        path = MODELS / f"{obj}-{kind}.msgpack"
        if not path.exists():
            raise FileNotFoundError(
                f"no {kind} model is shipped for {obj!r} ({path}); fit one with "
                f"`soijax fit DATASET --fit.kind {kind} --out PATH` and pass --eval.model PATH"
            )
        return path
    if size == "auto":
        size = defaults().model_size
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


class EvaluateResult(NamedTuple):
    """What :func:`evaluate` returns: the log's path, the :func:`summarize` numbers, every
    trial's record (the log's and this call's) and how many trials this call ran."""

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
        "controller": config.controller,
        "physics": config.physics,
    }
    if config.physics != "fixed":
        cfg["physics_ranges"] = dataclasses.asdict(trial_ranges(scene))
    return {
        "kind": "header",
        "format": HEADER_FORMAT,
        "config": cfg,
        "model": model_info,
        "scene": scene.to_dict(),
        "task_spec": dataclasses.asdict(config.task_spec),
        "soijax": getattr(soijax, "__version__", "?"),
        "jax": jax.__version__,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def trial_ranges(scene):
    """The ranges trials draw their physics from: the scene's if it varies, else
    :data:`~soijax.sim.objects.FABRIC_RANGES`."""
    from soijax.sim.objects import FABRIC_RANGES

    return scene.physics if scene.physics.varied else FABRIC_RANGES


def trial_plants(backend: str, obj, chunk, size: int):
    """The plants a chunk of trials runs on: one :class:`~soijax.sim.batch.PlantBatch` of the
    preset (``backend``) when every trial has the preset's physics, else one C MuJoCo scene of
    each trial's own loop (:class:`~soijax.control.runner.PlantList`)."""
    from soijax.control.runner import PlantList
    from soijax.sim.batch import make_batch
    from soijax.sim.host import HostLoop

    if all(t.physics is None for t in chunk):
        return make_batch(backend, obj.loop, obj.sim, size)
    return PlantList([HostLoop(obj.loop if t.physics is None else t.physics, obj.sim) for t in chunk])


def _model_info(path, fitted) -> dict:
    return {
        "path": str(path),
        "sha256": file_digest(path),
        "config": dataclasses.asdict(fitted.model.config),
        "dataset_fingerprint": (fitted.extra or {}).get("dataset_fingerprint"),
        "kind": fitted.model.kind,
    }


class Built(NamedTuple):
    """A run's controller and what its log's header says of it."""

    controller: Any  # a ClosedLoopController: the MPC, or visual servoing
    model_info: dict
    scene: Any  # the SceneSpec the trials are drawn in
    n_particles: int
    planner: PlannerConfig
    cost: CostConfig


def build_controller(config: EvaluateConfig, planner=None, cost=None) -> Built:
    """The controller of ``config``: the MPC with its model (checked against the object), or
    visual servoing."""
    from soijax.control.mpc import Controller
    from soijax.models import load_model
    from soijax.sim.objects import preset

    obj = preset(config.object)
    planner = planner or config.run_planner()
    if config.controller == "vs":
        from soijax.control.vs import VisualServo, VSConfig

        reference = load_model(default_model(config.object))  # the scene (and particle count) trials use
        n = config.particles or reference.scene.n_particles
        scene = dataclasses.replace(reference.scene, n_particles=n)
        vs_config = VSConfig()
        cost = cost or config.cost or CostConfig()
        info = {"kind": "vs", "path": None, "sha256": None, "config": dataclasses.asdict(vs_config)}
        return Built(VisualServo(vs_config, obj.bounds, n), info, scene, n, planner, cost)
    kind = config.model_kind
    path = Path(config.model) if kind is None else default_model(config.object, kind=kind)
    fitted = load_model(path)
    check_scene(fitted, config.object, path)
    n = fitted.scene.n_particles
    if config.particles and config.particles != n:
        raise ValueError(
            f"{path} was fitted on {n} particles a scene, not the {config.particles} asked for "
            f"(EvaluateConfig.particles); leave it at 0"
        )
    cost = cost or config.planning_cost(fitted)
    controller = Controller(fitted.model, fitted.params, planner, obj.bounds, cost)
    return Built(controller, _model_info(path, fitted), fitted.scene, n, planner, cost)


def evaluate(
    config: EvaluateConfig, progress: bool = True, fresh: bool = False, echo=print, controller=None, on_episode=None
) -> EvaluateResult:
    """Run (or resume) the trials of ``config``; return the log's path, summary and records.

    ``controller``: a :class:`~soijax.control.mpc.Controller` to reuse across calls (it must be
    the model of ``config``; its compiled solve is kept), else one is built.
    ``on_episode``: called with the :class:`soijax.viewer.Episode` so far of the first trial this
    call runs, at its start and after each of its steps (a viewer's ``show``; the last call
    holds the whole trial); the trials' results do not depend on it.
    """
    from soijax.control.runner import run_episodes
    from soijax.sim.objects import preset

    obj = preset(config.object)
    built, model_info, scene, n, planner, cost = build_controller(config)
    device = defaults()
    batch = min(config.batch or device.chunk or config.trials, config.trials)
    solver = device.solver if config.solver == "auto" else config.solver
    backend = device.backend if config.backend == "auto" else config.backend
    if config.physics != "fixed":  # a scene of its own a trial: C MuJoCo's (a batch in MJX has one model)
        backend = "mujoco"
    task = config.task_spec
    ranges = trial_ranges(scene)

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
        append(path, [header])
    elif run_identity(log["header"]) != run_identity(header):
        differ = ", ".join(_differences(run_identity(log["header"]), run_identity(header)))
        raise ValueError(
            f"{path} is the log of another run (it differs from this one in {differ}); "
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
        plants = None if config.physics != "fixed" else trial_plants(backend, obj, [], batch)
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=config.trials, initial=len(done), desc=f"{config.object} {config.task}", unit="trial")
        t_run = time.time()
        compile_s = None
        for k in todo:
            idx = list(range(k, min(k + batch, config.trials)))
            chunk = [
                trials_lib.draw_trial(task, config.object, i, config.seed, n, physics=config.physics, ranges=ranges)
                for i in idx
            ]
            chunk = chunk + [chunk[-1]] * (batch - len(chunk))  # the last chunk padded: one compiled shape
            if config.physics != "fixed":  # each trial's own loop
                plants = trial_plants(backend, obj, chunk, batch)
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
                append(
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
                from soijax.tasks.recording import Recorder, plan_predictor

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
            episodes = run_episodes(
                controller,
                plants,
                np.stack([t.target_particles for t in chunk]),
                [t.key for t in chunk],
                config.steps,
                n,
                starts=np.stack([t.start_state for t in chunk]),
                observers=observers,
                solver=solver,
                on_step=recorder,
            )
            recs = [
                trial_record(
                    chunk[j],
                    task,
                    episodes.particles[j],
                    episodes.grippers[j],
                    episodes.actions[j],
                    episodes.solve_ms,
                    episodes.closing_residual[j],
                    batch,
                    None
                    if observers is None
                    else perception_record(episodes.perception_ok[j], episodes.perception_reason[j], episodes.held[j]),
                )
                for j in range(len(idx))
                if idx[j] not in done
            ]
            for r in recs:
                t = chunk[idx.index(r["index"])]
                if t.physics is not None:
                    r["physics"] = {k: getattr(t.physics, k) for k in FACTOR_FIELDS}
            append(path, recs)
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


def _differences(a, b, prefix: str = "") -> List[str]:
    """The dotted keys where the nested dicts ``a`` and ``b`` differ."""
    if not (isinstance(a, dict) and isinstance(b, dict)):
        return [] if a == b else [prefix.rstrip(".")]
    return [d for k in sorted(set(a) | set(b)) for d in _differences(a.get(k), b.get(k), f"{prefix}{k}.")]


def _warm_up(controller, chunk, n, batch, solver) -> None:
    from soijax.control.mpc import stack_memory
    from soijax.control.runner import scene_inputs
    from soijax.models import gnn as model_lib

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
    else:  # the same calls as run_episodes', so that no compile is left for the timed steps
        jax.block_until_ready(controller.act(*scene_inputs(state, targets, keys, memory, 0))[0].actions)


__all__ = [
    "Built",
    "EvaluateConfig",
    "EvaluateResult",
    "build_controller",
    "check_scene",
    "default_model",
    "evaluate",
    "format_summary",
    "perception_record",
    "read_log",
    "run_identity",
    "summarize",
    "trial_plants",
    "trial_ranges",
    "trial_record",
]
