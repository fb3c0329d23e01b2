"""The ``soijax`` command: ``soijax demo | generate | train | fit | evaluate | plan | perceive | view | inspect``.

Every subcommand's settings are dataclasses; each field is an option named by its
dotted path (``soijax train DATA --train.epochs 5 --model.hidden 64``), see
:mod:`soijax.config`. ``soijax SUBCOMMAND --help`` lists them with their defaults.

Every local device is used (``--train.devices``, ``generate --devices``; 0 means all),
and several hosts when ``SOIJAX_COORDINATOR``, ``SOIJAX_NUM_PROCESSES`` and
``SOIJAX_PROCESS_ID`` are set (:mod:`soijax.distributed`).
"""

from __future__ import annotations

import argparse
import difflib
import json
import os
import sys
from pathlib import Path
from typing import Callable, NamedTuple, Optional

from soijax.cli_tools import check_output, run_inspect, run_perceive, run_plan

# each subcommand's one line: ``soijax --help`` lists them without building the parsers
# (which import the configurations, hence JAX); train's and fit's are their parsers' own
COMMANDS = {
    "demo": "closed-loop shape servoing with the shipped model; prints numbers, writes a PNG",
    "generate": "collect random-policy episodes in MJX and write a dataset",
    "train": "train the particle dynamics on a dataset",
    "fit": "fit a baseline dynamics model (mass-spring, FEM, keypoint graph) to a dataset",
    "evaluate": "batched closed-loop trials of a task; one JSONL line per trial, resumable",
    "plan": "one MPC solve from a model file and a target file; prints the plan and its timing",
    "perceive": "SOI particles from RGB-D frames or a rendered scene (GPS or LPS); writes them and a figure",
    "view": "open a recorded episode in a browser viewer (play, pause, step slider, layers)",
    "inspect": "summarise a dataset, write a figure of a few frames; refuses damaged files",
}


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
    print(
        f"viewer: {viewer.url} (the episode appears there step by step; from another machine: "
        f"ssh -L {viewer.port}:localhost:{viewer.port} THIS_HOST)"
    )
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
    from soijax.device import announce
    from soijax.tasks.servoing import DemoConfig, run_demo

    cfg = from_options(args, "demo", DemoConfig())
    check_output(cfg.out, "--demo.out")
    announce()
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

        from soijax.scene import PhysicsRanges
        from soijax.sim.objects import preset

        obj = preset(args.object)
        physics = PhysicsRanges() if args.fixed_physics else obj.physics  # the table objects' vary
        cfg = dataclasses.replace(cfg, loop=obj.loop, sim=obj.sim, bounds=obj.bounds, object=obj.name, physics=physics)
    cfg = from_options(args, "data", cfg)
    out = generate(cfg, args.out, progress=not args.quiet, overwrite=args.overwrite, devices=args.devices)
    print(f"wrote {cfg.n_episodes} episodes × {cfg.n_frames} frames to {out}")
    return 0


def _train(args) -> int:
    from soijax.config import from_options
    from soijax.data import load_dataset
    from soijax.fileio import atomic_write_bytes
    from soijax.models import GNN, ModelConfig, TrainConfig, loss_curve_png, train

    mcfg = from_options(args, "model", ModelConfig())  # the options first: a typo fails before the data load
    tcfg = from_options(args, "train", TrainConfig.for_kind("gnn"))
    ds = load_dataset(args.dataset)
    out = Path(args.out)
    particles, grippers, actions = ds.action_frames()  # the action boundaries, whatever frames_per_action
    result = train(
        GNN(mcfg, int(particles.shape[2])),
        particles,
        grippers,
        actions,
        tcfg,
        checkpoint=out,
        progress=not args.quiet,
        scene=ds.scene,
        extra={"dataset": str(args.dataset)},
    )
    curve = out.with_suffix(".png")
    loss_curve_png(result.history, curve)
    # every epoch (the checkpoint holds the history up to its best epoch only)
    atomic_write_bytes(out.with_suffix(".history.json"), json.dumps(result.history, indent=1).encode())
    seconds = sum(h["seconds"] for h in result.history)
    print(
        f"best validation loss {result.best_val:.4e} at epoch {result.best_epoch}; {len(result.history)} epochs "
        f"in {seconds:.1f} s; checkpoint {out}; curve {curve}"
    )
    return 0


def _fit(args) -> int:
    import importlib

    from soijax.config import from_options
    from soijax.fileio import atomic_write_bytes
    from soijax.models import KINDS, TrainConfig

    if args.kind == "gnn":
        raise ValueError(
            "the GNN is trained with `soijax train DATASET --out PATH`; `soijax fit` fits the "
            "baselines (--kind msm, fem or gdoom)"
        )
    module = importlib.import_module(KINDS[args.kind].__module__)
    fcfg = from_options(args, "fit", TrainConfig.for_kind(args.kind))  # the kind's own budget, then the options
    out = Path(args.out or f"{args.kind}.msgpack")
    result = module.fit_dataset(args.dataset, out, fit=fcfg, progress=not args.quiet)
    history = out.with_suffix(".history.json")
    if not history.exists():
        atomic_write_bytes(history, json.dumps(result.history, indent=1).encode())
    print(
        f"{args.kind}: held-out loss {100 * result.initial['test']:.3f} cm before fitting, {100 * result.test:.3f} cm "
        f"after (validation {100 * result.best_val:.3f} cm at epoch {result.best_epoch}); {result.seconds:.0f} s; "
        f"model {out}"
    )
    return 0


def _evaluate(args) -> int:
    from soijax.config import from_options
    from soijax.device import announce
    from soijax.tasks.evaluation import EvaluateConfig, evaluate, format_summary

    cfg = from_options(args, "eval", EvaluateConfig())
    announce()
    if args.record:  # refused before the run, not after
        check_output(args.record, "--record")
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

        print(f"episode of the first trial run now: {save_episode(args.record, first[0])} (soijax view {args.record})")
    elif watch is not None and not first:
        print(
            "no trial ran now (the log holds them all), so there is no episode to show or record; --fresh runs "
            "them again"
        )
    _keep_viewing(args, viewer)
    return 0


class Parser(argparse.ArgumentParser):
    """argparse as pytest uses it: no abbreviated options (``--demo.plan`` is not
    ``--demo.planner.*``), and a usage error is one line naming the fix, not the usage.

    Every parser takes ``--quiet`` and ``--debug``, so that they may follow the subcommand
    (``soijax demo --quiet``) as well as precede it.
    """

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)
        # SUPPRESS: a subcommand's parser leaves the flag as the top-level parser set it
        self.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress bars")
        self.add_argument(
            "--debug",
            action="store_true",
            default=argparse.SUPPRESS,
            help="show the traceback of a failure (or set SOIJAX_DEBUG=1)",
        )

    def error(self, message):
        unknown = [a for a in message.split(": ", 1)[-1].split() if a.startswith("--")]
        if message.startswith("unrecognized arguments") and unknown:
            close = difflib.get_close_matches(unknown[0].split("=")[0], self._option_string_actions, n=1)
            if close:
                message += f" (did you mean {close[0]}?)"
        self.exit(2, f"{self.prog}: error: {message}; see `{self.prog} --help`\n")

    def subcommand(self, name: str) -> argparse.ArgumentParser:
        """The parser of subcommand ``name`` (this one if it has none of that name)."""
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction) and name in action.choices:
                return action.choices[name]
        return self


def _view(args) -> int:
    from soijax.viewer import view

    view(args.episode, host=args.host, port=args.port, seconds=args.seconds, open_browser=not args.no_browser)
    return 0


def _add_view_options(p, what: str) -> None:
    p.add_argument(
        "--view",
        action="store_true",
        help=f"stream {what} into a browser viewer (soijax.viewer) and keep serving it afterwards",
    )
    p.add_argument(
        "--view-host",
        default="127.0.0.1",
        help="address the viewer listens on (0.0.0.0: every interface); default only this machine",
    )
    p.add_argument("--view-port", type=int, default=8080, help="the viewer's port (the next free one if taken)")
    p.add_argument(
        "--view-seconds",
        type=float,
        default=None,
        metavar="S",
        help="after the run, serve the viewer S more seconds (default: until Ctrl-C)",
    )
    p.add_argument(
        "--no-browser",
        action="store_true",
        help="print the viewer's URL, open no browser (a machine without a display never opens one)",
    )


def _top_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="soijax", description=__doc__.splitlines()[0].replace("``", ""))
    parser.set_defaults(quiet=False, debug=False)
    return parser


def _demo_arguments(p) -> None:
    from soijax.tasks.run_config import object_names

    p.add_argument("--strict", action="store_true", help="exit 1 if the episode fails")
    # the short spellings write the same destinations as --demo.object and --demo.task
    p.add_argument(
        "--object",
        dest="demo.object",
        default=None,
        metavar="NAME",
        help=f"{' | '.join(object_names())}: the object and its shipped model (same as --demo.object)",
    )
    p.add_argument(
        "--task",
        dest="demo.task",
        default=None,
        metavar="TASK",
        help="a task of `soijax evaluate`, e.g. servo:LO-RO, preserve:any: its trial 0's start and target "
        "instead of the scripted squeeze (same as --demo.task)",
    )
    _add_view_options(p, "the episode")


def _generate_arguments(p) -> None:
    from soijax.tasks.run_config import object_names

    p.add_argument("out", help="dataset directory")
    p.add_argument("--overwrite", action="store_true", help="replace a dataset with another configuration")
    p.add_argument(
        "--object",
        default="",
        metavar="NAME",
        help=f"object preset ({', '.join(object_names())}; see soijax.sim.objects): sets data.loop, data.sim, "
        "data.bounds and data.physics (the ranges each episode draws its physics from: those of the objects on a "
        "table vary) before the --data.* options apply",
    )
    p.add_argument(
        "--fixed-physics",
        action="store_true",
        help="with --object: every episode in the preset's own physics (data.physics fixed), as before the ranges",
    )
    p.add_argument(
        "--devices",
        type=int,
        default=0,
        metavar="N",
        help="MJX backend: local devices to shard the episodes over (0: all; the data do not depend on it)",
    )


def _train_arguments(p) -> None:
    p.add_argument("dataset", help="dataset directory (from `soijax generate`)")
    p.add_argument("--out", default="model.msgpack", help="checkpoint path (a loss-curve PNG goes beside it)")


def _fit_arguments(p) -> None:
    from soijax.models import KINDS

    p.add_argument("dataset", help="dataset directory (from `soijax generate`)")
    p.add_argument("--kind", required=True, choices=tuple(k for k in KINDS if k != "gnn"), help="which baseline")
    p.add_argument("--out", default="", help="model file (default KIND.msgpack); its history goes beside it")


def _evaluate_arguments(p) -> None:
    p.add_argument("--fresh", action="store_true", help="start the log over instead of resuming it")
    _add_view_options(p, "the first trial run")
    p.add_argument(
        "--record",
        default="",
        metavar="FILE",
        help="write the first trial run as an episode file (.npz) for `soijax view FILE`",
    )


def _plan_arguments(p) -> None:
    p.add_argument("model", help="model file (a GNN checkpoint or a baseline's, see `soijax fit`)")
    p.add_argument("--target", required=True, help="target particles, .npy or .npz")
    p.add_argument("--observation", default="", help=".npz with particles and grippers (default: the scene at rest)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=5, help="timed solves after the first (compiling) one")
    p.add_argument("--out", default="", help="write the plan and timings here (JSON)")


def _perceive_arguments(p) -> None:
    from soijax.sim.objects import PRESETS

    p.add_argument("frames", nargs="?", default="", help="frames .npz (see above); or --scene")
    p.add_argument(
        "--scene",
        default="",
        metavar="OBJECT",
        help=f"render this object's simulated scene instead ({', '.join(PRESETS)})",
    )
    p.add_argument(
        "--actions",
        type=int,
        default=0,
        metavar="N",
        help="--scene: steps of the demo's scripted squeeze before rendering (default 0: at rest)",
    )
    p.add_argument("--no-noise", action="store_true", help="--scene: no depth noise (default: the D435-like model)")
    p.add_argument("--seed", type=int, default=0, help="--scene: depth-noise seed")
    p.add_argument("--method", choices=("gps", "lps"), default="gps", help="default: gps")
    p.add_argument(
        "--out",
        default="perceived.npy",
        help="particles (.npy, n × 3), or an observation for `soijax "
        "plan` (.npz: particles and grippers); empty: not written",
    )
    p.add_argument("--figure", default="perceived.png", help="figure (PNG); empty: none")
    p.add_argument(
        "--save-frames",
        default="",
        metavar="PATH",
        help="--scene: also write the rendered frames "
        "(with the grippers and the simulator's particles) as a frames .npz",
    )


def _view_arguments(p) -> None:
    p.add_argument("episode", help="episode file (.npz), e.g. soijax_demo.episode.npz")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: every interface)")
    p.add_argument("--port", type=int, default=8080, help="port (the next free one if taken)")
    p.add_argument("--seconds", type=float, default=None, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    p.add_argument(
        "--no-browser",
        action="store_true",
        help="print the URL, open no browser (a machine without a display never opens one)",
    )


def _inspect_arguments(p) -> None:
    p.add_argument("dataset")
    p.add_argument("--figure", default="soijax_inspect.png", help="where the figure goes")


class Subcommand(NamedTuple):
    """How :func:`build_parser` makes one subcommand's parser."""

    run: Callable  # the subcommand: args -> exit status
    arguments: Callable  # adds its own arguments to its parser
    options: tuple = ()  # (section, configuration, note): a dataclass whose fields are --section.FIELD options
    description: Optional[str] = None


def _evaluate_description() -> str:
    from soijax.tasks.run_config import model_kinds, object_names, task_names

    return (
        "Run the trials of a manipulation task with a model, as a batch, logging each trial to a JSONL file; a "
        f"killed run resumes. Tasks: {', '.join(task_names())}. Objects: {', '.join(object_names())}. Example: "
        "soijax evaluate --eval.task servo:LO-SO --eval.object bag --eval.trials 60 --eval.model PATH. Methods: "
        f"--eval.model {'|'.join(model_kinds())} (the model shipped for the object, or a model file's path) with "
        "the MPC, or --eval.controller vs (model-free visual servoing)."
    )


def subcommands() -> dict:
    """``{name: Subcommand}`` of every subcommand, in :data:`COMMANDS`' order (imports the configurations)."""
    from soijax.data import GenerateConfig
    from soijax.models import FITTING, ModelConfig, TrainConfig
    from soijax.perception import PerceptionConfig
    from soijax.planning import PlannerConfig
    from soijax.sim.cameras import CameraConfig
    from soijax.tasks.evaluation import EvaluateConfig
    from soijax.tasks.servoing import DemoConfig

    return {
        "demo": Subcommand(_demo, _demo_arguments, (("demo", DemoConfig(), ""),)),
        "generate": Subcommand(_generate, _generate_arguments, (("data", GenerateConfig(), ""),)),
        "train": Subcommand(_train, _train_arguments, (("model", ModelConfig(), ""), ("train", TrainConfig(), ""))),
        "fit": Subcommand(
            _fit,
            _fit_arguments,
            (("fit", FITTING, ""),),
            "Fit a baseline model of soijax.models to a dataset's training split, on the GNN's split and loss; "
            "writes a model file `soijax evaluate --eval.model PATH` plans with. The --fit.* defaults shown are the "
            "generic ones; each kind starts from its own budget (TrainConfig.for_kind), and options given replace "
            "its fields.",
        ),
        "evaluate": Subcommand(
            _evaluate, _evaluate_arguments, (("eval", EvaluateConfig(), ""),), _evaluate_description()
        ),
        "plan": Subcommand(
            run_plan,
            _plan_arguments,
            (("planner", PlannerConfig(), "; default: the device's preset, 'paper' or 'cpu'"),),
            "One solve of the planner: the model file's model (any kind), a target of (n, 3) particles (.npy, or "
            "the 'target' array of an .npz), from an observation (.npz with 'particles' (n, 3) and 'grippers' "
            "(2, 4)) or the scene at rest. Planner defaults: the paper's on an accelerator, evaluate's light one "
            "on a CPU.",
        ),
        "perceive": Subcommand(
            run_perceive,
            _perceive_arguments,
            (("perception", PerceptionConfig(), ""), ("cameras", CameraConfig(), "; --scene only")),
            "Perception on its own: Global Particle Sampling (the paper's) or Local Particle Sampling on saved "
            "RGB-D frames (an .npz with rgb (V, H, W, 3) uint8, depth (V, H, W) metres, K (V, 3, 3) and "
            "T_world_cam (V, 4, 4) camera-to-world, optional grippers (2, 4) and reference particles (n, 3)), or "
            "on an object's simulated scene rendered by the four cameras (--scene). Prints the particle count, the "
            "time and, with a reference, the error; writes the particles (.npy, n × 3, m) and a figure.",
        ),
        "view": Subcommand(
            _view,
            _view_arguments,
            (),
            "Serve a recorded episode (from `soijax demo`, or `soijax evaluate --record`) as a 3-D page: the "
            "loop's particles, the target, the grippers and their bounds, the planner's predicted rollout and the "
            "distance over time. Prints the URL; on a remote machine forward the port: ssh -L "
            "PORT:localhost:PORT HOST.",
        ),
        "inspect": Subcommand(run_inspect, _inspect_arguments),
    }


def build_parser() -> argparse.ArgumentParser:
    """The ``soijax`` parser with every subcommand's (:func:`subcommands`)."""
    from soijax.config import add_options

    parser = _top_parser()
    sub = parser.add_subparsers(dest="command", required=True)
    for name, command in subcommands().items():
        p = sub.add_parser(name, help=COMMANDS[name], description=command.description)
        command.arguments(p)
        for section, instance, note in command.options:
            add_options(p, section, instance, note)
        p.set_defaults(func=command.run)
    return parser


def main(argv=None) -> int:
    """Run one subcommand; returns the exit status (0 done, 1 failed, 2 bad input, 130 interrupted).

    Expected failures (bad options, values or files) print one line, ``soijax CMD: error: ...``,
    and no traceback; ``--debug`` (or ``SOIJAX_DEBUG=1``) lets the exception through.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    if not [a for a in argv if not a.startswith("-")]:  # no subcommand: nothing to build
        parser = _top_parser()
        sub = parser.add_subparsers(dest="command", required=True)
        for name, text in COMMANDS.items():
            sub.add_parser(name, help=text)
    else:
        parser = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
        if extra:  # reported by the subcommand's parser, so that the message names it
            parser.subcommand(args.command).error(f"unrecognized arguments: {' '.join(extra)}")
    except SystemExit as e:  # argparse's --help (0) and usage errors (2), already printed
        return e.code if isinstance(e.code, int) else 2
    if args.debug or os.environ.get("SOIJAX_DEBUG", "").strip().lower() not in ("", "0", "false", "no"):
        return _run(args)
    try:
        return _run(args)
    except KeyboardInterrupt:
        print(f"soijax {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 -- every failure becomes one line; --debug shows the traceback
        status, message = describe_error(e)
        print(f"soijax {args.command}: {message}", file=sys.stderr)
        return status


def _run(args) -> int:
    from soijax.distributed import initialize

    initialize()  # a multi-host run when SOIJAX_COORDINATOR (or JAX_COORDINATOR_ADDRESS) is set
    _enable_cache()
    return args.func(args)


def describe_error(e: BaseException) -> tuple[int, str]:
    """``(exit status, one line)`` for an exception a subcommand raised.

    ValueError and FileNotFoundError are bad input (2): their message is the line. Another
    OSError (a full disk, a read-only directory) is the machine's (1). Anything else is a bug
    in soijax (1), and the line says how to see its traceback.
    """
    if isinstance(e, OSError) and e.errno is not None:  # raised by the OS: errno, strerror, filename
        where = f": {e.filename}" if e.filename else ""
        status = 2 if isinstance(e, (FileNotFoundError, NotADirectoryError, IsADirectoryError)) else 1
        return status, f"error: {e.strerror or e}{where}; check the path, its permissions and the free disk space"
    text = "; ".join(line.strip() for line in str(e).splitlines() if line.strip()) or type(e).__name__
    if isinstance(e, (ValueError, FileNotFoundError)):
        return 2, f"error: {text}"
    return 1, (
        f"internal error: {type(e).__name__}: {text} (a bug in soijax; rerun with --debug or "
        f"SOIJAX_DEBUG=1 to see the traceback)"
    )


if __name__ == "__main__":
    sys.exit(main())
