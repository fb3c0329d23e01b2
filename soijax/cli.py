"""The ``soijax`` command: ``soijax demo | generate | train | fit | evaluate | plan | view | inspect``.

Every subcommand's settings are dataclasses; each field is an option named by its
dotted path (``soijax train DATA --train.epochs 5 --model.hidden 64``), see
:mod:`soijax.config`. ``soijax SUBCOMMAND --help`` lists them with their defaults.

Every local device is used (``--train.devices``, ``generate --devices``; 0 means all),
and several hosts when ``SOIJAX_COORDINATOR``, ``SOIJAX_NUM_PROCESSES`` and
``SOIJAX_PROCESS_ID`` are set (:mod:`soijax.distributed`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def _enable_cache() -> None:
    import jax

    cache = os.environ.get("SOIJAX_JAX_CACHE", str(Path.home() / ".cache" / "soijax" / "jax"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _start_viewer(args, label: str):
    """The live viewer of ``--view`` (None without it); its URL printed before the run starts."""
    if not args.view:
        return None
    from soijax.viewer import Viewer, has_display

    viewer = Viewer(args.view_host, args.view_port, label=label)
    print(f"viewer: {viewer.url} (the episode appears there step by step; from another machine: "
          f"ssh -L {viewer.port}:localhost:{viewer.port} THIS_HOST)")
    if not args.no_browser and has_display():
        import webbrowser

        webbrowser.open(viewer.url)
    return viewer


def _keep_viewing(args, viewer) -> None:
    """After the run: keep the viewer serving (``--view-seconds``, else until Ctrl-C)."""
    if viewer is not None:
        from soijax.viewer import serve

        serve(viewer, args.view_seconds, open_browser=False)


def _demo(args) -> int:
    from soijax.config import from_options
    from soijax.tasks.servoing import DemoConfig, run_demo

    cfg = from_options(args, "demo", DemoConfig())
    viewer = _start_viewer(args, "soijax demo")
    result = run_demo(cfg, progress=not args.quiet, viewer=viewer)
    _keep_viewing(args, viewer)
    return 0 if result.success or not args.strict else 1


def _generate(args) -> int:
    from soijax.config import from_options
    from soijax.data import GenerateConfig, generate

    cfg = GenerateConfig()
    if args.object:  # the preset's scene and bounds first, then the --data.* overrides on top
        import dataclasses

        from soijax.sim.objects import preset

        obj = preset(args.object)
        cfg = dataclasses.replace(cfg, loop=obj.loop, sim=obj.sim, bounds=obj.bounds, object=obj.name)
    cfg = from_options(args, "data", cfg)
    out = generate(cfg, args.out, progress=not args.quiet, overwrite=args.overwrite, devices=args.devices)
    print(f"wrote {cfg.n_episodes} episodes × {cfg.n_frames} frames to {out}")
    return 0


def _train(args) -> int:
    from soijax.config import from_options
    from soijax.data import load_dataset
    from soijax.dynamics import ModelConfig, TrainConfig, loss_curve_png, train
    from soijax.fileio import atomic_write_bytes

    ds = load_dataset(args.dataset)
    mcfg = from_options(args, "model", ModelConfig())
    tcfg = from_options(args, "train", TrainConfig())
    out = Path(args.out)
    particles, grippers, actions = ds.action_frames()  # the action boundaries, whatever frames_per_action
    result = train(
        particles, grippers, actions, mcfg, tcfg, checkpoint=out, progress=not args.quiet,
        scene=ds.scene, extra={"dataset": str(args.dataset)},
    )
    curve = out.with_suffix(".png")
    loss_curve_png(result.history, curve)
    # every epoch (the checkpoint holds the history up to its best epoch only)
    atomic_write_bytes(out.with_suffix(".history.json"), json.dumps(result.history, indent=1).encode())
    seconds = sum(h["seconds"] for h in result.history)
    print(f"best validation loss {result.best_val:.4e} at epoch {result.best_epoch}; {len(result.history)} epochs "
          f"in {seconds:.1f} s; checkpoint {out}; curve {curve}")
    return 0


def _fit(args) -> int:
    import importlib
    import inspect

    from soijax.config import from_options
    from soijax.dynamics.interface import KINDS
    from soijax.fileio import atomic_write_bytes

    if args.kind == "gnn":
        raise ValueError("the GNN is trained with `soijax train DATASET --out PATH`; `soijax fit` fits the "
                         "baselines (--kind msm, fem or gdoom)")
    module = importlib.import_module(KINDS[args.kind].split(":")[0])
    fit_default = inspect.signature(module.fit_dataset).parameters["fit"].default  # the kind's own budget
    fcfg = from_options(args, "fit", fit_default)
    out = Path(args.out or f"{args.kind}.msgpack")
    result = module.fit_dataset(args.dataset, out, fit=fcfg, progress=not args.quiet)
    history = out.with_suffix(".history.json")
    if not history.exists():
        atomic_write_bytes(history, json.dumps(result.history, indent=1).encode())
    print(f"{args.kind}: held-out loss {100 * result.initial['test']:.3f} cm before fitting, {100 * result.test:.3f} cm "
          f"after (validation {100 * result.best_val:.3f} cm at epoch {result.best_epoch}); {result.seconds:.0f} s; "
          f"model {out}")
    return 0


def _evaluate(args) -> int:
    from soijax.config import from_options
    from soijax.tasks.evaluation import EvaluateConfig, evaluate, format_summary

    cfg = from_options(args, "eval", EvaluateConfig())
    if args.record and not Path(args.record).resolve().parent.is_dir():  # refused before the run, not after
        raise FileNotFoundError(f"--record {args.record}: no directory {Path(args.record).parent}; make it first")
    viewer = _start_viewer(args, f"soijax evaluate {cfg.object} {cfg.task}")
    first = []  # the first trial run now, as the viewer sees it

    def on_episode(episode):
        first[:] = [episode]
        if viewer is not None:
            viewer.show(episode)

    watch = on_episode if viewer is not None or args.record else None
    result = evaluate(cfg, progress=not args.quiet, fresh=args.fresh, on_episode=watch)
    print(format_summary(result.summary))
    print(f"log: {result.path} ({result.ran} trials run now, {len(result.records)} in all)")
    if args.record and first:
        from soijax.viewer import save_episode

        print(f"episode of the first trial run now: {save_episode(args.record, first[0])} "
              f"(soijax view {args.record})")
    elif watch is not None and not first:
        print("no trial ran now (the log holds them all), so there is no episode to show or record; --fresh runs "
              "them again")
    _keep_viewing(args, viewer)
    return 0


def _read_points(path: str, what: str, n: int):
    """(n, 3) float32 points from a ``.npy`` file, or the ``what`` array of an ``.npz``; checked."""
    import numpy as np

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no {what} file at {p}")
    try:
        data = np.load(p, allow_pickle=False)
    except (OSError, EOFError, ValueError) as e:  # numpy's errors for a foreign or truncated file
        raise ValueError(f"{p} is not a readable .npy or .npz array file ({type(e).__name__}); save the {what} with "
                         f"numpy.save") from None
    if isinstance(data, np.lib.npyio.NpzFile):
        if what not in data.files:
            raise ValueError(f"{p} holds {sorted(data.files)}, no array named {what!r}")
        data = data[what]
    a = np.asarray(data, np.float64)
    if a.shape != (n, 3):
        raise ValueError(f"{p}: the {what} must be ({n}, 3) points (the model's particle count), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{p}: the {what} holds NaN or infinite values")
    return a.astype(np.float32)


def _plan(args) -> int:
    import time

    import jax
    import jax.numpy as jnp
    import numpy as np

    from soijax.config import from_options
    from soijax.dynamics.interface import load_model
    from soijax.dynamics.model import DynState
    from soijax.planning import Controller, PlannerConfig
    from soijax.sim import make_plant
    from soijax.tasks.evaluation import CPU_PLANNER, on_accelerator

    fitted = load_model(args.model)
    if fitted.scene is None:
        raise ValueError(f"{args.model} records no scene, so its bounds and particle count are unknown")
    scene, n = fitted.scene, fitted.scene.n_particles
    planner = from_options(args, "planner", PlannerConfig() if on_accelerator() else CPU_PLANNER)
    target = _read_points(args.target, "target", n)
    if args.observation:
        obs = _read_points(args.observation, "particles", n)
        grip = np.load(args.observation)["grippers"] if args.observation.endswith(".npz") else None
        if grip is None or np.shape(grip) != (2, 4) or not np.all(np.isfinite(grip)):
            raise ValueError(f"{args.observation}: an observation is an .npz with particles (n, 3) and grippers (2, 4)")
    else:  # the scene at rest
        plant = make_plant("mujoco", scene.loop, scene.sim)
        obs, grip = plant.particles(n).astype(np.float32), plant.gripper_pose()
    controller = Controller(fitted.model, fitted.params, planner, scene.bounds, fitted.cost)
    state = DynState(jnp.broadcast_to(jnp.asarray(obs), (controller.history, n, 3)), jnp.asarray(grip, jnp.float32))
    key = jax.random.PRNGKey(args.seed)
    t0 = time.perf_counter()
    res = jax.block_until_ready(controller.solve(state, jnp.asarray(target), key))
    compile_s = time.perf_counter() - t0
    times = []
    for k in range(args.repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(controller.solve(state, jnp.asarray(target), jax.random.fold_in(key, k)).actions)
        times.append(1e3 * (time.perf_counter() - t0))
    actions = np.asarray(res.actions)
    print(f"{fitted.model.kind} model {args.model}: {planner.samples} samples, horizon {planner.horizon}, "
          f"{planner.refine} refined by {planner.lbfgs_steps} L-BFGS steps")
    print(f"planned cost {float(res.cost):.5f} (best sample {float(res.shooting_cost):.5f}), gradient norm "
          f"{float(res.grad_norm):.2e}, converged {bool(res.converged)}")
    print("first action (dx dy dz dyaw per gripper): " + " ".join(f"{v:+.4f}" for v in actions[0]))
    timing = f"median {np.median(times):.1f} ms over {len(times)} solves" if times else "no timed repeats"
    print(f"solve: first {compile_s:.1f} s (compile), then {timing} on {jax.devices()[0].device_kind}")
    if args.out:
        from soijax.fileio import atomic_write_bytes

        atomic_write_bytes(args.out, json.dumps({
            "actions": actions.tolist(), "cost": float(res.cost), "shooting_cost": float(res.shooting_cost),
            "converged": bool(res.converged), "grippers": np.asarray(res.grippers).tolist(),
            "compile_s": compile_s, "solve_ms": times, "device": jax.devices()[0].device_kind}, indent=1).encode())
        print(f"result: {args.out}")
    return 0


def _inspect(args) -> int:
    import numpy as np

    from soijax.data import load_dataset
    from soijax.viz import loops_png

    ds = load_dataset(args.dataset)
    meta, cfg = ds.meta, ds.meta["config"]
    print(f"{args.dataset}: {ds.n_episodes} episodes × {ds.n_frames} frames × {ds.n_particles} particles "
          f"({ds.n_episodes * ds.n_frames} frames; backend {meta.get('backend', '?')}, "
          f"created {meta.get('created', '?')}, soijax {meta.get('soijax_version', '?')})")
    print(f"object: {cfg.get('object') or 'custom'}; loop {json.dumps(cfg['loop'])}")
    print(f"bounds: {json.dumps(cfg['bounds'])}; seed {cfg['seed']}")
    for name, arr in ds.arrays().items():
        if arr.dtype.kind == "f":
            print(f"  {name:10s} {str(arr.shape):22s} min {arr.min():+.4f}  max {arr.max():+.4f}  "
                  f"mean {arr.mean():+.4f}")
    g = ds.grippers
    d = np.linalg.norm(g[..., 0, :3] - g[..., 1, :3], axis=-1)
    print(f"  gripper distance  min {d.min():.4f}  max {d.max():.4f} m; "
          f"worst closing gap {1e3 * ds.residual.max():.3f} mm")
    frames = sorted({0, ds.n_frames // 2, ds.n_frames - 1})
    fig = loops_png(
        args.figure, [ds.particles[0, t] for t in frames], [f"episode 0, frame {t}" for t in frames],
        [ds.grippers[0, t] for t in frames], title=f"{args.dataset}: episode 0",
    )
    print(f"figure: {fig}")
    return 0


def _view(args) -> int:
    from soijax.viewer import view

    view(args.episode, host=args.host, port=args.port, seconds=args.seconds, open_browser=not args.no_browser)
    return 0


def _add_view_options(p, what: str) -> None:
    p.add_argument("--view", action="store_true", help=f"stream {what} into a browser viewer (soijax.viewer) and "
                                                       "keep serving it afterwards")
    p.add_argument("--view-host", default="127.0.0.1", help="address the viewer listens on (0.0.0.0: every "
                                                            "interface); default only this machine")
    p.add_argument("--view-port", type=int, default=8080, help="the viewer's port (the next free one if taken)")
    p.add_argument("--view-seconds", type=float, default=None, metavar="S",
                   help="after the run, serve the viewer S more seconds (default: until Ctrl-C)")
    p.add_argument("--no-browser", action="store_true", help="print the viewer's URL, open no browser (a machine "
                                                             "without a display never opens one)")


def build_parser() -> argparse.ArgumentParser:
    from soijax.config import add_options
    from soijax.data import GenerateConfig
    from soijax.dynamics import ModelConfig, TrainConfig
    from soijax.tasks.servoing import DemoConfig

    parser = argparse.ArgumentParser(prog="soijax", description=__doc__.splitlines()[0])
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="closed-loop shape servoing with the shipped model; prints numbers, writes a PNG")
    p.add_argument("--strict", action="store_true", help="exit 1 if the episode fails")
    _add_view_options(p, "the episode")
    add_options(p, "demo", DemoConfig())
    p.set_defaults(func=_demo)

    p = sub.add_parser("generate", help="collect random-policy episodes in MJX and write a dataset")
    p.add_argument("out", help="dataset directory")
    p.add_argument("--overwrite", action="store_true", help="replace a dataset with another configuration")
    from soijax.sim.objects import PRESETS

    p.add_argument("--object", default="", metavar="NAME",
                   help=f"object preset ({', '.join(PRESETS)}; see soijax.sim.objects): sets data.loop, data.sim "
                        "and data.bounds before the --data.* options apply")
    p.add_argument("--devices", type=int, default=0, metavar="N",
                   help="MJX backend: local devices to shard the episodes over (0: all; the data do not depend on it)")
    add_options(p, "data", GenerateConfig())
    p.set_defaults(func=_generate)

    p = sub.add_parser("train", help="train the particle dynamics on a dataset")
    p.add_argument("dataset", help="dataset directory (from `soijax generate`)")
    p.add_argument("--out", default="model.msgpack", help="checkpoint path (a loss-curve PNG goes beside it)")
    add_options(p, "model", ModelConfig())
    add_options(p, "train", TrainConfig())
    p.set_defaults(func=_train)

    from soijax.baselines.fitting import FitConfig

    p = sub.add_parser("fit", help="fit a baseline dynamics model (mass-spring, FEM, keypoint graph) to a dataset",
                       description="Fit a baseline model of soijax.baselines to a dataset's training split, on the "
                                   "GNN's split and loss; writes a model file `soijax evaluate --eval.model PATH` "
                                   "plans with. The --fit.* defaults shown are the generic ones; each kind starts "
                                   "from its own budget (its fit_dataset's), and options given replace its fields.")
    p.add_argument("dataset", help="dataset directory (from `soijax generate`)")
    p.add_argument("--kind", required=True, choices=("msm", "fem", "gdoom"), help="which baseline")
    p.add_argument("--out", default="", help="model file (default KIND.msgpack); its history goes beside it")
    add_options(p, "fit", FitConfig())
    p.set_defaults(func=_fit)

    from soijax.tasks.evaluation import EvaluateConfig
    from soijax.tasks.trials import task_names

    p = sub.add_parser(
        "evaluate", help="batched closed-loop trials of a task; one JSONL line per trial, resumable",
        description="Run the trials of a manipulation task with a model, as a batch, logging each trial to a "
                    "JSONL file; a killed run resumes. Tasks: " + ", ".join(task_names()) + ". Objects: "
                    + ", ".join(PRESETS) + ". Example: soijax evaluate --eval.task servo:LO-SO --eval.object bag "
                    "--eval.trials 60 --eval.model PATH. Methods: --eval.model gnn|msm|fem|gdoom (the model "
                    "shipped for the object, or a model file's path) with the MPC, or --eval.controller vs "
                    "(model-free visual servoing).")
    p.add_argument("--fresh", action="store_true", help="start the log over instead of resuming it")
    _add_view_options(p, "the first trial run")
    p.add_argument("--record", default="", metavar="FILE",
                   help="write the first trial run as an episode file (.npz) for `soijax view FILE`")
    add_options(p, "eval", EvaluateConfig())
    p.set_defaults(func=_evaluate)

    from soijax.planning import PlannerConfig

    p = sub.add_parser("plan", help="one MPC solve from a model file and a target file; prints the plan and its timing",
                       description="One solve of the planner: the model file's model (any kind), a target of "
                                   "(n, 3) particles (.npy, or the 'target' array of an .npz), from an observation "
                                   "(.npz with 'particles' (n, 3) and 'grippers' (2, 4)) or the scene at rest. "
                                   "Planner defaults: the paper's on an accelerator, evaluate's light one on a CPU.")
    p.add_argument("model", help="model file (a GNN checkpoint or a baseline's, see `soijax fit`)")
    p.add_argument("--target", required=True, help="target particles, .npy or .npz")
    p.add_argument("--observation", default="", help=".npz with particles and grippers (default: the scene at rest)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=5, help="timed solves after the first (compiling) one")
    p.add_argument("--out", default="", help="write the plan and timings here (JSON)")
    add_options(p, "planner", PlannerConfig(), "; default: the paper's on an accelerator, CPU_PLANNER on a CPU")
    p.set_defaults(func=_plan)

    p = sub.add_parser("view", help="open a recorded episode in a browser viewer (play, pause, step slider, layers)",
                       description="Serve a recorded episode (from `soijax demo`, or `soijax evaluate --record`) "
                                   "as a 3-D page: the loop's particles, the target, the grippers and their bounds, "
                                   "the planner's predicted rollout and the distance over time. Prints the URL; on "
                                   "a remote machine forward the port: ssh -L PORT:localhost:PORT HOST.")
    p.add_argument("episode", help="episode file (.npz), e.g. soijax_demo.episode.npz")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: every interface)")
    p.add_argument("--port", type=int, default=8080, help="port (the next free one if taken)")
    p.add_argument("--seconds", type=float, default=None, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    p.add_argument("--no-browser", action="store_true", help="print the URL, open no browser (a machine without a "
                                                             "display never opens one)")
    p.set_defaults(func=_view)

    p = sub.add_parser("inspect", help="summarise a dataset, write a figure of a few frames; refuses damaged files")
    p.add_argument("dataset")
    p.add_argument("--figure", default="soijax_inspect.png", help="where the figure goes")
    p.set_defaults(func=_inspect)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from soijax.distributed import initialize

    initialize()  # a multi-host run when SOIJAX_COORDINATOR (or JAX_COORDINATOR_ADDRESS) is set
    _enable_cache()
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"soijax {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

