"""Shape-servoing tasks: a target loop shape and a closed-loop episode towards it.

A target is made by driving the simulator with a known action sequence, so it is
always a shape the loop can really take; the controller then starts from the rest
pose and has to find its own way there.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import NamedTuple, Optional

import jax
import numpy as np

from soijax import constraints as cons
from soijax import sim as sim_lib
from soijax.control.mpc import Controller
from soijax.control.runner import EpisodeLog, run_episode
from soijax.costs import CostConfig
from soijax.planning.mpc import PlannerConfig
from soijax.tasks.run_config import RunConfig

# the bag's small model (experiments/make_models.sh bag small): quick to plan with on a CPU
DEMO_CHECKPOINT = Path(__file__).resolve().parent.parent / "assets" / "models" / "bag-small.msgpack"


def squeeze_and_turn(steps: int, approach: float = 0.01, lift: float = 0.004, turn: float = 0.08) -> np.ndarray:
    """(steps, 8) a scripted feasible sequence: grippers approach, rise/fall and turn.

    From the round rest shape it produces a narrower, tilted, twisted loop: a shape
    change, not only a rigid motion.
    """
    a = np.array([-approach, approach / 2, lift, turn, approach, approach / 2, -lift, -turn], np.float32)
    return np.tile(a, (steps, 1))


def rollout_target(plant, actions: np.ndarray, n_particles: int):
    """Target particles (n, 3) and gripper poses (2, 4) after ``actions`` from rest.

    ``plant`` is reset before and after, so it is left at the rest pose.
    """
    plant.reset()
    for a in actions:
        plant.step(a)
    out = plant.particles(n_particles), plant.gripper_pose()
    plant.reset()
    return out


@dataclasses.dataclass(frozen=True)
class DemoConfig(
    RunConfig,
    defaults={"object": "", "task": "", "out": "soijax_demo.png", "planner": PlannerConfig.preset("demo")},
):
    """The closed-loop servoing demo: a :class:`~soijax.tasks.run_config.RunConfig` (with the
    demo's defaults) and these.

    Attributes:
      checkpoint: model file (any kind); empty: the one ``model`` names (a kind: the file
        shipped for the object, the GNN's small one). With ``object`` set, its scene must be
        that object's (a model only knows what it learned).
      target_steps: scripted actions that make the target shape.
    """

    checkpoint: str = ""
    target_steps: int = 10

    _empty = {"object": "the bag", "task": "the scripted squeeze"}

    def __post_init__(self):
        super().__post_init__()
        if self.target_steps < 1:
            raise ValueError(f"DemoConfig.target_steps must be >= 1, got {self.target_steps}")


def planning_cost(config: DemoConfig, ckpt) -> CostConfig:
    """The cost the demo plans with (:meth:`~soijax.tasks.run_config.RunConfig.planning_cost`)."""
    return config.planning_cost(ckpt)


class DemoResult(NamedTuple):
    log: EpisodeLog
    initial_cm: float
    final_cm: float
    success: bool
    figure: Path
    seconds: float
    episode: Optional[Path] = None  # the recorded episode (soijax view FILE)


def episode_path(out) -> Path:
    """Where the demo records its episode: beside its figure, ``NAME.episode.npz``."""
    return Path(out).with_suffix(".episode.npz")


def run_demo(config: DemoConfig = DemoConfig(), progress: bool = True, echo=print, viewer=None) -> DemoResult:
    """Servo the loop from its rest shape to a scripted target; print numbers, write a PNG and the episode.

    ``viewer``: a :class:`soijax.viewer.Viewer` to stream each step into (the start first, while
    the solve compiles); None: the episode is only recorded.
    """
    from soijax.models import load_model
    from soijax.tasks.evaluation import check_scene, default_model
    from soijax.viz import loops_gif, loops_png

    t0 = time.time()
    obj = config.object or "bag"
    kind = config.model_kind
    if config.checkpoint or kind is None:
        path = Path(config.checkpoint or config.model)
    elif kind == "gnn" or config.controller == "vs":  # vs: the GNN's file says the scene
        path = DEMO_CHECKPOINT if obj == "bag" else default_model(obj, size="small")
    else:
        path = default_model(obj, kind=kind)
    ckpt = load_model(path)
    if ckpt.scene is None:  # a model only knows the scene it learned: no guessing
        raise ValueError(
            f"{path} does not record the scene it was trained on, so the demo cannot know which "
            f"loop to servo; train it with `soijax train` (which records the dataset's scene) or "
            f"pass scene=Dataset.scene to soijax.models.train"
        )
    if config.object:  # a model of another object (or particle count) is refused, not run
        check_scene(ckpt, config.object, path)
    scene = ckpt.scene
    n = scene.n_particles
    bounds = scene.bounds
    what = (
        "model-free visual servoing"
        if config.controller == "vs"
        else f"{ckpt.model.kind} model {path.name} (history {ckpt.model.history})"
    )
    echo(f"controller: {what}; scene: {scene.loop.n_links}-link loop, {n} particles, simulator: {config.backend}")
    plant = sim_lib.make_plant(config.backend, scene.loop, scene.sim)
    if config.task:
        from soijax.tasks.trials import Task, draw_trial

        trial = draw_trial(Task(config.task), obj, 0, config.seed, n)
        target, target_grip = trial.target_particles, trial.target_grippers
        plant.set_state(trial.start_state)
        echo(
            f"task {config.task} on the {obj}: trial 0 of seed {config.seed}, from a {trial.start_category} "
            f"to a {trial.target_category} shape, {100 * trial.initial_distance:.2f} cm apart"
        )
    else:
        target_actions = squeeze_and_turn(config.target_steps)
        if not cons.is_feasible(bounds, plant.gripper_pose(), target_actions):
            raise ValueError("the scripted target sequence breaks the constraint set; lower --demo.target_steps")
        target, target_grip = rollout_target(plant, target_actions, n)
    cost = planning_cost(config, ckpt)
    source = "the checkpoint's" if config.cost is None else "--demo.cost"
    echo(
        f"planning cost ({source}): "
        f"{cost.alpha}·CD + {cost.beta}·EMD, {cost.chamfer} Chamfer, {cost.reduction}, "
        f"Sinkhorn {cost.sinkhorn_solver} {cost.sinkhorn_iterations} it., ε {cost.sinkhorn_epsilon} m"
    )
    if config.controller == "vs":
        from soijax.control.vs import VisualServo, VSConfig

        controller = VisualServo(VSConfig(), bounds, n)
    else:
        controller = Controller(ckpt.model, ckpt.params, config.run_planner(), bounds, cost)
    observe = None
    if config.perception != "none":
        from soijax.perception import PerceptionConfig, observer

        observe = observer(PerceptionConfig(n_particles=n), method=config.perception, n_particles=n)
    from soijax.tasks.recording import Recorder, plan_predictor, save_episode

    recorder = Recorder(
        target,
        bounds,
        config.threshold,
        plan_predictor(controller),
        target_grip,
        label=f"demo: {what}",
        on_update=None if viewer is None else viewer.show,
    )
    recorder.begin(plant.particles(n), plant.gripper_pose())
    log = run_episode(plant, controller, target, config.steps, n, config.seed, observe, progress, on_step=recorder)
    initial_cm, final_cm = 100 * float(log.distance[0]), 100 * float(log.distance[-1])
    success = bool(log.distance[-1] < config.threshold)
    fig = loops_png(
        config.out,
        [log.particles[0], target, log.particles[-1]],
        ["initial", "target", "achieved"],
        [log.grippers[0], target_grip, log.grippers[-1]],
        title=f"shape servoing: {initial_cm:.2f} cm → {final_cm:.2f} cm ({'success' if success else 'failure'})",
        distances=log.distance,
    )
    gif = loops_gif(Path(config.out).with_suffix(".gif"), log.particles, target, log.distance)
    episode = save_episode(episode_path(config.out), recorder.episode())
    seconds = time.time() - t0
    echo(
        f"hybrid distance to target: initial {initial_cm:.2f} cm, final {final_cm:.2f} cm "
        f"(threshold {100 * config.threshold:.0f} cm) -> {'SUCCESS' if success else 'FAILURE'}"
    )
    echo(
        f"solve time: first {log.solve_ms[0] / 1e3:.1f} s (compile), then median {np.median(log.solve_ms[1:]):.0f} ms "
        f"on {jax.devices()[0].device_kind}; closing gap <= {1e3 * log.closing_residual.max():.2f} mm"
    )
    echo(f"figure: {fig}, animation: {gif}, episode: {episode} (soijax view {episode})  ({seconds:.0f} s in all)")
    return DemoResult(log, initial_cm, final_cm, success, fig, seconds, episode)


__all__ = [
    "DEMO_CHECKPOINT",
    "DemoConfig",
    "DemoResult",
    "episode_path",
    "planning_cost",
    "rollout_target",
    "run_demo",
    "squeeze_and_turn",
]
