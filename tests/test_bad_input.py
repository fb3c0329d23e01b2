"""Bad input, everywhere: every refusal is one line naming the problem, exit 2, no traceback.

Every case here fails before anything is compiled (the checks come first: that is what a
user wants too), so the file runs in seconds beyond the imports. The README's table
"What is checked" lists the same cases.
"""

import dataclasses
import errno
import importlib
import json
import pkgutil

import numpy as np
import pytest

import soijax
from soijax import cli
from soijax.models import load_model, save_model
from soijax.tasks.servoing import DEMO_CHECKPOINT

MODEL = str(DEMO_CHECKPOINT)  # the bag's small GNN: 64 particles
HEM_MODEL = str(DEMO_CHECKPOINT.with_name("hem-small.msgpack"))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Good and bad input files, by name."""
    d = tmp_path_factory.mktemp("bad")
    f = {"dir": d, "missing": d / "missing.bin", "emptydir": d / "emptydir"}
    f["emptydir"].mkdir()
    f["empty"] = d / "empty.msgpack"
    f["empty"].write_bytes(b"")
    f["truncated"] = d / "truncated.msgpack"
    f["truncated"].write_bytes(DEMO_CHECKPOINT.read_bytes()[:300])
    f["png"] = d / "image.png"
    f["png"].write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
    f["npz"] = d / "chunk.npz"
    np.savez(f["npz"], particles=np.zeros((2, 64, 3)))
    f["jsonl"] = d / "log.jsonl"
    f["jsonl"].write_text('{"kind": "header"}\n')
    f["foreign_log"] = d / "foreign.jsonl"
    f["foreign_log"].write_text('[1, 2, 3]\n{"kind": "trial"}\n')
    f["notrial_log"] = d / "notrial.jsonl"
    f["notrial_log"].write_text('{"kind": "trial", "index": "three"}\n')
    rest = np.zeros((64, 3), np.float32)
    for name, arr in (
        ("target", rest),
        ("nan", np.full((64, 3), np.nan, np.float32)),
        ("inf", np.where(np.eye(64, 3) > 0, np.inf, 0).astype(np.float32)),
        ("short", np.zeros((10, 3), np.float32)),
        ("flat", np.zeros((64, 2), np.float32)),
        ("text", np.array(["a"] * 3)),
    ):
        f[name] = d / f"{name}.npy"
        np.save(f[name], arr)
    f["wrongkey"] = d / "wrongkey.npz"
    np.savez(f["wrongkey"], points=rest)
    grip = np.array([[0.15, 0.0, 0.5, 0.0], [-0.15, 0.0, 0.5, 0.0]])
    for name, kw in (
        ("obs_nogrip", dict(particles=rest)),
        ("obs_nangrip", dict(particles=rest, grippers=np.full((2, 4), np.nan))),
        ("obs_shape", dict(particles=rest[:32], grippers=grip)),
        ("obs_far", dict(particles=rest, grippers=grip * [[4, 1, 1, 1], [4, 1, 1, 1]])),
        ("obs_gripshape", dict(particles=rest, grippers=grip[:, :3])),
    ):
        f[name] = d / f"{name}.npz"
        np.savez(f[name], **kw)
    # frames files: one lacking depth, one with broken intrinsics
    rgb, depth = np.zeros((2, 8, 8, 3), np.uint8), np.ones((2, 8, 8), np.float32)
    K, T = np.tile(np.eye(3), (2, 1, 1)), np.tile(np.eye(4), (2, 1, 1))
    f["frames_nodepth"] = d / "nodepth.npz"
    np.savez(f["frames_nodepth"], rgb=rgb, K=K, T_world_cam=T)
    f["frames_nanK"] = d / "nanK.npz"
    np.savez(f["frames_nanK"], rgb=rgb, depth=depth, K=np.full((2, 3, 3), np.nan), T_world_cam=T)
    f["frames_rgbfloat"] = d / "rgbfloat.npz"
    np.savez(f["frames_rgbfloat"], rgb=rgb.astype(np.float32), depth=depth, K=K, T_world_cam=T)
    shipped = load_model(DEMO_CHECKPOINT)
    f["sceneless"] = save_model(d / "sceneless.msgpack", shipped.model, shipped.params, scene=None, cost=shipped.cost)
    return f


# (argv with {name} placeholders for the files above, a fragment the one line must hold)
CASES = [
    # usage: options, types, ranges
    (["plan", MODEL, "--target", "{target}", "--bogus"], "unrecognized arguments: --bogus"),
    (["demo", "--demo.planner.sample", "3"], "did you mean --demo.planner.samples?"),
    (["demo", "--demo.plan", "3"], "unrecognized arguments: --demo.plan"),  # no abbreviations
    (["plan"], "the following arguments are required: model, --target"),
    (["demo", "--demo.planner.samples", "abc"], "argument --demo.planner.samples: expected an integer, got 'abc'"),
    (["train", "{emptydir}", "--model.hidden", "1.5"], "argument --model.hidden: expected an integer, got '1.5'"),
    (["demo", "--demo.threshold", "nan"], "argument --demo.threshold: expected a finite number, got 'nan'"),
    (["demo", "--demo.planner.terminal_only", "maybe"], "expected true or false, got 'maybe'"),
    (["demo", "--demo.perception", "maybe"], "DemoConfig.perception must be one of none, gps, lps, got 'maybe'"),
    (["train", "{emptydir}", "--model.action_scale", "1,x"], "expected comma-separated numbers, got '1,x'"),
    (["fit", "{emptydir}", "--kind", "spring"], "argument --kind: invalid choice: 'spring'"),
    (
        ["demo", "--demo.planner.samples", "-5"],
        "PlannerConfig.samples must be >= 1, got -5 (from --demo.planner.samples -5)",
    ),
    (["demo", "--demo.planner.horizon", "0"], "PlannerConfig.horizon must be >= 1, got 0"),
    (
        ["plan", MODEL, "--target", "{target}", "--planner.refine", "99"],
        "PlannerConfig.refine must lie in [1, samples]",
    ),
    (["plan", MODEL, "--target", "{target}", "--planner.linesearch", "wolfe"], "PlannerConfig.linesearch must be"),
    (["evaluate", "--eval.cost.sinkhorn_epsilon", "0"], "CostConfig.sinkhorn_epsilon must be positive"),
    (["demo", "--demo.cost.sinkhorn_epsilon", "-1"], "CostConfig.sinkhorn_epsilon must be positive"),
    (
        ["generate", "{dir}/g", "--data.bounds.eps", "0"],
        "Bounds.eps must be positive, got 0.0 (from --data.bounds.eps 0.0)",
    ),
    (["generate", "{dir}/g", "--data.bounds.d_lb", "0.5"], "need 0 <= d_lb < d_ub, got d_lb=0.5, d_ub=0.36"),
    (["generate", "{dir}/g", "--data.sim.timestep", "0"], "SimParams.timestep must be positive"),
    (["generate", "{dir}/g", "--data.loop.n_links", "10"], "LoopParams.n_links must be a multiple of 4"),
    (["generate", "{dir}/g", "--data.n_episodes", "-3"], "GenerateConfig.n_episodes must be at least 1, got -3"),
    (["generate", "{dir}/g", "--data.cameras.dropout_rate", "1.5"], "CameraConfig.dropout_rate must be in [0, 1)"),
    (["generate", "{dir}/g", "--data.policy.max_tries", "0"], "PolicyConfig.max_tries must be at least 1"),
    (["generate", "{dir}/g", "--object", "sock"], "unknown object 'sock'; choose one of: bag, collar, hem"),
    (
        ["generate", "{dir}/g", "--data.physics.mass", "2,1"],
        "PhysicsRanges.mass must be a (low, high) pair of factors 0 < low <= high, got (2.0, 1.0) "
        "(from --data.physics.mass 2.0,1.0)",
    ),
    (["generate", "{dir}/g", "--data.physics.table_below", "0.8"], "PhysicsRanges.table_below must be a (low, high)"),
    (["generate", "{dir}/g", "--data.physics.damping", "0,1"], "PhysicsRanges.damping must be a (low, high) pair"),
    (["generate", "{dir}/g", "--data.physics.damping", "a,1"], "expected comma-separated numbers, got 'a,1'"),
    (["train", "{emptydir}", "--train.epochs", "0"], "TrainConfig.epochs must be >= 1, got 0"),
    (["train", "{emptydir}", "--train.split", "0.5,0.5,0.5"], "TrainConfig.split must be three positive"),
    (["train", "{emptydir}", "--model.radius", "0"], "ModelConfig.radius must be positive"),
    (["fit", "{emptydir}", "--kind", "msm", "--fit.epochs", "0"], "TrainConfig.epochs must be >= 1"),
    (["evaluate", "--eval.task", "nope"], "unknown task 'nope'; choose one of: servo:LO-SO"),
    (["evaluate", "--eval.object", "sock"], "unknown object 'sock'"),
    (["evaluate", "--eval.trials", "0"], "EvaluateConfig.trials must be >= 1"),
    (["evaluate", "--eval.perception", "eyes"], "EvaluateConfig.perception must be one of"),
    (["evaluate", "--eval.physics", "unseen"], "EvaluateConfig.physics must be one of ('fixed', 'train', 'held_out')"),
    (["demo", "--object", "sock"], "DemoConfig.object must be one of bag, collar, hem"),
    (["demo", "--demo.task", "servo:XX"], "DemoConfig.task must be one of servo:LO-SO"),
    (["demo", "--demo.backend", "gpu"], "DemoConfig.backend must be auto, mujoco or mjx"),
    (["demo", "--demo.model", "spring"], "DemoConfig.model must be gnn, msm, fem or gdoom"),
    (["demo", "--demo.out", "{dir}/nowhere/demo.png"], "no directory"),
    (["perceive", "--scene", "bag", "--perception.voxel_size", "0"], "PerceptionConfig.voxel_size must be positive"),
    (["perceive", "--scene", "bag", "--cameras.width", "0"], "CameraConfig.width (image size, px) must be >= 1"),
    (["perceive", "--scene", "bag", "--method", "eyes"], "argument --method: invalid choice: 'eyes'"),
    (["perceive"], "give a frames file (soijax perceive FRAMES.npz) or --scene OBJECT"),
    (["perceive", "{npz}", "--scene", "bag"], "not both or neither"),
    (["perceive", "--scene", "sock"], "unknown object 'sock'"),
    (["perceive", "--scene", "bag", "--actions", "-1"], "--actions must be >= 0"),
    (["perceive", "{target}", "--save-frames", "{dir}/f.npz"], "--save-frames writes a rendered scene's frames"),
    (["perceive", "--scene", "bag", "--out", "{dir}/nowhere/p.npy"], "--out {dir}/nowhere/p.npy: no directory"),
    # files: missing, empty, truncated, foreign
    (["perceive", "{missing}"], "no frames file at"),
    (["perceive", "{png}"], "is not a frames .npz (it is a PNG image)"),
    (["perceive", "{target}"], "is one array, not a frames .npz"),
    (["perceive", "{frames_nodepth}"], "lacks depth"),
    (["perceive", "{frames_nanK}"], "intrinsics K must be a finite (3, 3) pinhole matrix"),
    (["perceive", "{frames_rgbfloat}"], "rgb must be an (H, W, 3) uint8 image"),
    (["inspect", MODEL], "is a file, not a dataset"),
    (["train", MODEL], "is a file, not a dataset"),
    (["inspect", "{emptydir}"], "it has no meta.json"),
    (["inspect", "{missing}"], "no dataset directory at"),
    (["plan", "{missing}", "--target", "{target}"], "no checkpoint at"),
    (["plan", "{emptydir}", "--target", "{target}"], "(it is a directory)"),
    (["plan", "{empty}", "--target", "{target}"], "(truncated or corrupted: the file is empty); pass a model file"),
    (["plan", "{truncated}", "--target", "{target}"], "is not a readable checkpoint (truncated or corrupted"),
    (["plan", "{png}", "--target", "{target}"], "is not a checkpoint: it is a PNG image; pass a model file written by"),
    (["plan", "{npz}", "--target", "{target}"], "is not a checkpoint: it is a zip archive (a NumPy .npz?)"),
    (["plan", "{jsonl}", "--target", "{target}"], "is not a checkpoint: it is JSON text"),
    (["plan", "{sceneless}", "--target", "{target}"], "records no scene"),
    (["demo", "--demo.checkpoint", "{png}"], "it is a PNG image"),
    (["evaluate", "--eval.model", "{truncated}"], "truncated or corrupted"),
    # targets and observations
    (["plan", MODEL, "--target", "{missing}"], "no target file at"),
    (["plan", MODEL, "--target", "{png}"], "is not a readable .npy or .npz array file (it is a PNG image)"),
    (["plan", MODEL, "--target", "{empty}"], "(it is empty (0 bytes))"),
    (["plan", MODEL, "--target", "{nan}"], "the target holds NaN or infinite values"),
    (["plan", MODEL, "--target", "{inf}"], "the target holds NaN or infinite values"),
    (
        ["plan", MODEL, "--target", "{short}"],
        "the target must be (64, 3) points (the model's particle count), got shape (10, 3)",
    ),
    (["plan", MODEL, "--target", "{flat}"], "got shape (64, 2)"),
    (["plan", MODEL, "--target", "{text}"], "the target must be numbers"),
    (["plan", MODEL, "--target", "{wrongkey}"], "holds ['points'], no array named 'target'"),
    (["plan", MODEL, "--target", "{target}", "--observation", "{target}"], "is one array; an observation is an .npz"),
    (["plan", MODEL, "--target", "{target}", "--observation", "{obs_nogrip}"], "no array named 'grippers'"),
    (["plan", MODEL, "--target", "{target}", "--observation", "{obs_nangrip}"], "the grippers hold NaN or infinite"),
    (["plan", MODEL, "--target", "{target}", "--observation", "{obs_gripshape}"], "the grippers must be (2, 4) poses"),
    (["plan", MODEL, "--target", "{target}", "--observation", "{obs_shape}"], "the particles must be (64, 3) points"),
    (["plan", MODEL, "--target", "{target}", "--observation", "{obs_far}"], "outside the model's bounds"),
    (["plan", MODEL, "--target", "{target}", "--repeats", "-1"], "--repeats must be >= 0"),
    (["plan", MODEL, "--target", "{target}", "--out", "{dir}/nowhere/plan.json"], "no directory"),
    # logs, and models of another object or particle count
    (["evaluate", "--eval.out", "{foreign_log}", "--eval.trials", "1"], "line 1 is not a record of an evaluation log"),
    (["evaluate", "--eval.out", "{notrial_log}", "--eval.trials", "1"], "line 1 is not a record of an evaluation log"),
    (["evaluate", "--eval.out", "{png}", "--eval.trials", "1"], "line 1 is not JSON"),
    (["evaluate", "--eval.model", HEM_MODEL], "was trained on hem (16 links, radius 0.16 m), not on the bag"),
    (["evaluate", "--eval.model", MODEL, "--eval.particles", "32"], "was fitted on 64 particles a scene, not the 32"),
    (["demo", "--object", "hem", "--demo.checkpoint", MODEL], "was trained on bag"),
    (["demo", "--task", "servo:LO-RO", "--object", "collar", "--demo.checkpoint", HEM_MODEL], "was trained on hem"),
]


def _argv(argv, files):
    return [a.format(**{k: str(v) for k, v in files.items()}) for a in argv]


@pytest.mark.parametrize("argv, fragment", CASES, ids=[" ".join(a)[:60] for a, _ in CASES])
def test_bad_input_is_one_line_naming_the_problem(argv, fragment, files, capsys):
    argv = _argv(argv, files)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    command = next(a for a in argv if not a.startswith("-"))
    assert lines[0].startswith(f"soijax {command}: error: "), lines[0]
    assert fragment.format(**{k: str(v) for k, v in files.items()}) in lines[0]


def test_bad_files_leave_nothing_behind(files):
    """The refused generate runs above wrote no dataset, and the refused logs were not appended to."""
    assert not (files["dir"] / "g").exists()
    assert files["foreign_log"].read_text() == '[1, 2, 3]\n{"kind": "trial"}\n'


def test_debug_shows_the_traceback(files, monkeypatch, capsys):
    argv = ["plan", str(files["missing"]), "--target", str(files["target"])]
    for debug_argv in (["--debug"] + argv, argv + ["--debug"]):
        with pytest.raises(FileNotFoundError, match="no checkpoint at"):
            cli.main(debug_argv)
    monkeypatch.setenv("SOIJAX_DEBUG", "1")
    with pytest.raises(FileNotFoundError):
        cli.main(argv)
    monkeypatch.setenv("SOIJAX_DEBUG", "0")  # off again
    assert cli.main(argv) == 2
    capsys.readouterr()


@pytest.mark.parametrize(
    "error, status, fragment",
    [
        (
            RuntimeError("boom"),
            1,
            "internal error: RuntimeError: boom (a bug in soijax; rerun with --debug or "
            "SOIJAX_DEBUG=1 to see the traceback)",
        ),
        (
            OSError(errno.ENOSPC, "No space left on device", "/data/model.msgpack"),
            1,
            "error: No space left on device: /data/model.msgpack; check the path",
        ),
        (PermissionError(errno.EACCES, "Permission denied", "/ro/out.png"), 1, "error: Permission denied: /ro/out.png"),
        (KeyError("x"), 1, "internal error: KeyError: 'x' (a bug in soijax"),
        (ValueError("first\n  second"), 2, "error: first; second"),  # a message of several lines stays one
        (KeyboardInterrupt(), 130, "interrupted"),
    ],
)
def test_other_failures_are_one_line_too(error, status, fragment, files, monkeypatch, capsys):
    def fail(args):
        raise error

    monkeypatch.setattr(cli, "run_inspect", fail)  # build_parser binds the function when main runs
    assert cli.main(["inspect", str(files["emptydir"])]) == status
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("soijax inspect: ") and fragment in err, err


def test_help_has_no_internal_artefacts(capsys):
    import argparse

    sub = next(a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    commands = list(sub.choices)  # every subcommand, those added later too
    assert {"demo", "generate", "train", "fit", "evaluate", "plan", "perceive", "inspect"} <= set(commands)
    assert cli.main(["--help"]) == 0
    top = capsys.readouterr().out
    assert all(c in top for c in commands)
    for command in [None] + commands:
        assert cli.main(([command] if command else []) + ["--help"]) == 0
        out = capsys.readouterr().out
        for artefact in (
            "NONETYPE",
            "NoneType",
            "<class",
            "typing.",
            "Optional[",
            "``",
            ":class:",
            ":func:",
            "TUPLE",
            "Config(",
            "default: \n",
            "<function",
        ):
            assert artefact not in out, (command, artefact)
    capsys.readouterr()


# ----------------------------------------------------------------------------- the public API


def _configs():
    from soijax.constraints import Bounds
    from soijax.control.vs import VSConfig
    from soijax.costs import CostConfig
    from soijax.data import GenerateConfig, PolicyConfig
    from soijax.models import FITTING, ModelConfig, TrainConfig
    from soijax.models.fem import FEMConfig
    from soijax.models.gdoom import GDOOMConfig
    from soijax.models.msm import MSMConfig
    from soijax.perception import PerceptionConfig
    from soijax.planning import PlannerConfig
    from soijax.scene import LoopParams, SceneSpec, SimParams
    from soijax.sim.cameras import CameraConfig
    from soijax.tasks.evaluation import EvaluateConfig
    from soijax.tasks.servoing import DemoConfig

    return [
        (lambda: PlannerConfig(samples=0), "PlannerConfig.samples must be >= 1"),
        (lambda: PlannerConfig(horizon=0), "PlannerConfig.horizon must be >= 1"),
        (lambda: PlannerConfig(memory=0), "PlannerConfig.memory must be >= 1"),
        (lambda: PlannerConfig(learning_rate=0.0), "PlannerConfig.learning_rate must be positive"),
        (lambda: PlannerConfig(tol=-1.0), "PlannerConfig.tol must be >= 0"),
        (lambda: PlannerConfig(optimizer="adam"), "PlannerConfig.optimizer must be"),
        (lambda: Bounds(eps=0.0), "Bounds.eps must be positive"),
        (lambda: Bounds(d_lb=0.4, d_ub=0.3), "Bounds.d_lb and Bounds.d_ub need 0 <= d_lb < d_ub"),
        (lambda: Bounds(rot_radius=0.0), "Bounds.rot_radius must be positive"),
        (lambda: CostConfig(sinkhorn_epsilon=0.0), "CostConfig.sinkhorn_epsilon must be positive"),
        (lambda: CostConfig(reduction="max"), "CostConfig.reduction must be one of"),
        (lambda: ModelConfig(hidden=0), "ModelConfig.hidden must be >= 1"),
        (lambda: ModelConfig(history=0), "ModelConfig.history must be >= 1"),
        (lambda: ModelConfig(action_scale=(1.0, 1.0)), "ModelConfig.action_scale must be 4 positive numbers"),
        (lambda: TrainConfig(batch_size=0), "TrainConfig.batch_size must be >= 1"),
        (lambda: TrainConfig(learning_rate=-1e-3), "TrainConfig.learning_rate must be positive"),
        (lambda: TrainConfig(split=(0.9, 0.1, 0.0)), "TrainConfig.split must be three positive"),
        (lambda: dataclasses.replace(FITTING, split=(0.7, 0.2)), "TrainConfig.split must be three positive"),
        (lambda: SimParams(move_steps=0), "SimParams.move_steps must be >= 1"),
        (lambda: SimParams(settle_steps=-1), "SimParams.settle_steps must be >= 0"),
        (lambda: LoopParams(mass=0.0), "LoopParams.mass must be positive"),
        (lambda: LoopParams(damping=-1.0), "LoopParams.damping must be >= 0"),
        (lambda: SceneSpec(n_particles=0), "SceneSpec.n_particles must be at least 1"),
        (lambda: CameraConfig(fovy=180.0), "CameraConfig.fovy must be in (0, 180)"),
        (lambda: CameraConfig(min_depth=5.0), "CameraConfig.min_depth and max_depth"),
        (lambda: GenerateConfig(batch_size=0), "GenerateConfig.batch_size must be at least 1"),
        (lambda: GenerateConfig(backend="gpu"), "GenerateConfig.backend must be"),
        (lambda: PolicyConfig(z_min=0.5, z_max=0.4), "PolicyConfig.z_max must exceed z_min"),
        (lambda: PerceptionConfig(n_particles=0), "PerceptionConfig.n_particles must be >= 1"),
        (lambda: PerceptionConfig(lps_cell=0.0), "PerceptionConfig.lps_cell must be positive"),
        (lambda: PerceptionConfig(sampling="grid"), "PerceptionConfig.sampling must be"),
        (lambda: PerceptionConfig(rim_hsv=(1.0, 2.0, 3.0)), "PerceptionConfig.rim_hsv: want 6 numbers"),
        (lambda: EvaluateConfig(batch=-1), "EvaluateConfig.batch must be >= 0"),
        (lambda: DemoConfig(steps=0), "DemoConfig.steps must be >= 1"),
        (lambda: DemoConfig(task="servo:LO-LO"), "DemoConfig.task must be one of"),
        (lambda: VSConfig(keypoints=2), "VSConfig.keypoints must be >= 3"),
        (lambda: MSMConfig(nodes=3), "MSMConfig.nodes must be >= 5"),
        (lambda: FEMConfig(nodes=4), "FEMConfig.nodes must be >= 8"),
        (lambda: GDOOMConfig(keypoints=2), "GDOOMConfig.keypoints must be >= 3"),
    ]


@pytest.mark.parametrize("case", range(len(_configs())))
def test_configurations_refuse_bad_values_naming_the_field(case):
    make, fragment = _configs()[case]
    with pytest.raises(ValueError) as e:
        make()
    assert fragment in str(e.value) and "\n" not in str(e.value)


def test_every_configuration_dataclass_validates():
    """A configuration added later without a ``__post_init__`` is caught here."""
    missing = []
    for info in pkgutil.walk_packages(soijax.__path__, "soijax."):
        module = importlib.import_module(info.name)
        for name, obj in vars(module).items():
            if (
                isinstance(obj, type)
                and dataclasses.is_dataclass(obj)
                and obj.__module__ == info.name
                and (name.endswith(("Config", "Params")) or name == "Bounds")
            ):
                if "__post_init__" not in vars(obj):
                    missing.append(f"{info.name}.{name}")
    assert not missing, missing


@pytest.fixture(scope="module")
def controller():
    from soijax.control import Controller
    from soijax.models import load_model
    from soijax.planning import PlannerConfig

    fitted = load_model(DEMO_CHECKPOINT)
    planner = PlannerConfig(horizon=1, samples=2, refine=1, lbfgs_steps=0)
    return Controller(fitted.model, fitted.params, planner, fitted.scene.bounds, fitted.cost)


def test_controller_refuses_bad_host_inputs_before_compiling(controller):
    import jax
    import jax.numpy as jnp

    from soijax.models.gnn import DynState

    n, key = 64, jax.random.PRNGKey(0)
    grip = np.array([[0.15, 0.0, 0.5, 0.0], [-0.15, 0.0, 0.5, 0.0]], np.float32)
    good = DynState(np.zeros((1, n, 3), np.float32), grip)
    target = np.zeros((n, 3), np.float32)
    bad = [
        ((good, np.full((n, 3), np.nan, np.float32)), "target holds NaN or infinite values"),
        ((good, np.zeros((n, 2), np.float32)), "target must be (n, 3)"),
        ((good, jnp.zeros((3, n, 3))), "target must be (n, 3)"),  # a JAX array's shape is checked too
        ((good._replace(particles=np.zeros((2, n, 3), np.float32)), target), "state.particles must be (1, n, 3)"),
        ((good._replace(particles=np.zeros((n, 3), np.float32)), target), "state.particles must be (1, n, 3)"),
        ((good._replace(grippers=np.full((2, 4), np.inf, np.float32)), target), "state.grippers holds NaN"),
        ((good._replace(grippers=grip[:, :3]), target), "state.grippers must be (2, 4)"),
        ((good._replace(grippers=[[0.0] * 4] * 2), target), "state.grippers must be an array"),
    ]
    for (state, tgt), fragment in bad:
        with pytest.raises(ValueError) as e:
            controller.solve(state, tgt, key)
        assert fragment in str(e.value), (fragment, str(e.value))
        with pytest.raises(ValueError):
            controller.act(state, tgt, key, controller.initial_memory())
    batch = DynState(np.zeros((2, 1, n, 3), np.float32), np.stack([grip, grip]))
    with pytest.raises(ValueError, match=r"target must be \(B, n, 3\)"):
        controller.solve_batch(batch, np.zeros((n, 3), np.float32), jax.random.split(key, 2))
    with pytest.raises(ValueError, match="target holds NaN"):
        controller.solve_batch(batch, np.full((2, n, 3), np.nan, np.float32), jax.random.split(key, 2))
    assert controller.traces == 0  # every refusal came before the solve was traced


def test_read_log_refuses_foreign_lines_but_keeps_a_torn_last_one(tmp_path):
    from soijax.tasks.evaluation import read_log

    log = tmp_path / "log.jsonl"
    header = {"kind": "header", "config": {}}
    trial = {"kind": "trial", "index": 0}
    log.write_text(json.dumps(header) + "\n" + json.dumps(trial) + "\n" + '{"kind": "tri')  # killed mid-write
    out = read_log(log)
    assert out["header"] == header and list(out["trials"]) == [0]
    log.write_text(json.dumps(header) + "\n" + "42\n" + json.dumps(trial) + "\n")
    with pytest.raises(ValueError, match="line 2 is not a record of an evaluation log"):
        read_log(log)
