"""The one-shot subcommands, ``soijax plan | perceive | inspect``, and the files they read.

Every input file is checked before any work (a wrong shape, dtype, NaN, or a file that
is not an array is one line naming the file and the fix), and every output's directory
too (:func:`check_output`), so a typo fails in a second, not after a compile. The
commands' parsers are :func:`soijax.cli.build_parser`'s.
"""

from __future__ import annotations

import json
from pathlib import Path


def load_array_file(path: str, what: str):
    """The array of a ``.npy`` file, or the arrays of an ``.npz`` (a dict-like), with messages for the rest."""
    import numpy as np

    from soijax.fileio import looks_like

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no {what} file at {p}" + (" (it is a directory)" if p.is_dir() else ""))
    try:
        return np.load(p, allow_pickle=False)
    except (OSError, EOFError, ValueError) as e:  # numpy's errors for a foreign or truncated file
        with open(p, "rb") as f:
            kind = looks_like(f.read(4096))
        told = f"it is {kind}" if kind else f"truncated or foreign: {type(e).__name__}"
        raise ValueError(
            f"{p} is not a readable .npy or .npz array file ({told}); save the {what} with numpy.save or numpy.savez"
        ) from None


def _array(data, path, name: str):
    """``data`` itself (an .npy's array), or its array ``name`` (an .npz's)."""
    import numpy as np

    if isinstance(data, np.lib.npyio.NpzFile):
        if name not in data.files:
            raise ValueError(f"{path} holds {sorted(data.files)}, no array named {name!r}")
        return data[name]
    return data


def _checked_points(a, path, what: str, n: int):
    """``a`` as (n, 3) float32 points, finite."""
    import numpy as np

    if np.asarray(a).dtype.kind not in "fiu":
        raise ValueError(f"{path}: the {what} must be numbers, got an array of dtype {np.asarray(a).dtype}")
    a = np.asarray(a, np.float64)
    if a.shape != (n, 3):
        raise ValueError(
            f"{path}: the {what} must be ({n}, 3) points (the model's particle count), got shape {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{path}: the {what} holds NaN or infinite values")
    return a.astype(np.float32)


def read_points(path: str, what: str, n: int):
    """(n, 3) float32 points from a ``.npy`` file, or the ``what`` array of an ``.npz``; checked."""
    return _checked_points(_array(load_array_file(path, what), path, what), path, what, n)


def read_observation(path: str, n: int, bounds):
    """``(particles (n, 3), grippers (2, 4))`` of an observation ``.npz``; checked against ``bounds``."""
    import numpy as np

    data = load_array_file(path, "observation")
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ValueError(
            f"{path} is one array; an observation is an .npz with particles (n, 3) and grippers "
            f"(2, 4): numpy.savez(path, particles=..., grippers=...)"
        )
    particles = _checked_points(_array(data, path, "particles"), path, "particles", n)
    grip = np.asarray(_array(data, path, "grippers"))
    if grip.shape != (2, 4) or grip.dtype.kind not in "fiu":
        raise ValueError(
            f"{path}: the grippers must be (2, 4) poses (x, y, z, yaw per gripper), got shape "
            f"{grip.shape} of {grip.dtype}"
        )
    if not np.all(np.isfinite(grip)):
        raise ValueError(f"{path}: the grippers hold NaN or infinite values")
    d = float(np.linalg.norm(grip[0, :3] - grip[1, :3]))
    if not bounds.d_lb <= d <= bounds.d_ub:
        raise ValueError(
            f"{path}: the grippers are {d:.3f} m apart, outside the model's bounds "
            f"[{bounds.d_lb}, {bounds.d_ub}] m (Bounds.d_lb, Bounds.d_ub)"
        )
    return particles, grip.astype(np.float32)


def check_output(path: str, option: str) -> None:
    """Refuse an output path whose directory does not exist, before any work is done."""
    parent = Path(path).resolve().parent
    if not parent.is_dir():
        raise FileNotFoundError(f"{option} {path}: no directory {parent} to write it in; create it first")
    if Path(path).is_dir():
        raise ValueError(f"{option} {path} is a directory; give a file name")


def run_plan(args) -> int:
    """``soijax plan``: one solve of a model file's MPC towards a target file."""
    import time

    import jax
    import jax.numpy as jnp
    import numpy as np

    from soijax.config import from_options
    from soijax.control import Controller
    from soijax.device import announce
    from soijax.models import load_model
    from soijax.models.gnn import DynState
    from soijax.planning import PlannerConfig
    from soijax.sim import make_plant

    # every input is checked before the model is compiled
    planner = from_options(args, "planner", PlannerConfig.preset(announce().planner))
    if args.repeats < 0:
        raise ValueError(f"--repeats must be >= 0 (timed solves after the first), got {args.repeats}")
    if args.out:
        check_output(args.out, "--out")
    fitted = load_model(args.model)
    if fitted.scene is None:
        raise ValueError(
            f"{args.model} records no scene, so its bounds and particle count are unknown; retrain it "
            f"with `soijax train` (which records the dataset's scene)"
        )
    scene, n = fitted.scene, fitted.scene.n_particles
    target = read_points(args.target, "target", n)
    if args.observation:
        obs, grip = read_observation(args.observation, n, scene.bounds)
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
    print(
        f"{fitted.model.kind} model {args.model}: {planner.samples} samples, horizon {planner.horizon}, "
        f"{planner.refine} refined by {planner.lbfgs_steps} L-BFGS steps"
    )
    print(
        f"planned cost {float(res.cost):.5f} (best sample {float(res.shooting_cost):.5f}), gradient norm "
        f"{float(res.grad_norm):.2e}, converged {bool(res.converged)}"
    )
    print("first action (dx dy dz dyaw per gripper): " + " ".join(f"{v:+.4f}" for v in actions[0]))
    timing = f"median {np.median(times):.1f} ms over {len(times)} solves" if times else "no timed repeats"
    print(f"solve: first {compile_s:.1f} s (compile), then {timing} on {jax.devices()[0].device_kind}")
    if args.out:
        from soijax.fileio import atomic_write_bytes

        atomic_write_bytes(
            args.out,
            json.dumps(
                {
                    "actions": actions.tolist(),
                    "cost": float(res.cost),
                    "shooting_cost": float(res.shooting_cost),
                    "converged": bool(res.converged),
                    "grippers": np.asarray(res.grippers).tolist(),
                    "compile_s": compile_s,
                    "solve_ms": times,
                    "device": jax.devices()[0].device_kind,
                },
                indent=1,
            ).encode(),
        )
        print(f"result: {args.out}")
    return 0


def scene_frames(obj_name: str, actions: int, cameras, noise: bool, seed: int, n: int):
    """``(frames, grippers (2, 4), particles (n, 3))`` of an object's simulated scene, at rest or after
    ``actions`` of the demo's scripted squeeze, seen by the camera rig (depth noise if ``noise``)."""
    from soijax import constraints as cons
    from soijax.sim import cameras as C
    from soijax.sim import make_plant
    from soijax.sim.objects import preset
    from soijax.tasks.servoing import squeeze_and_turn

    obj = preset(obj_name)
    plant = make_plant("mujoco", obj.loop, obj.sim)
    script = squeeze_and_turn(actions)
    if actions and not cons.is_feasible(obj.bounds, plant.gripper_pose(), script):
        raise ValueError(f"--actions {actions}: the scripted squeeze leaves the {obj.name}'s gripper bounds; use fewer")
    for a in script:
        plant.step(a)
    frames = C.render_plant(plant, C.camera_rig(cameras))
    if noise:
        frames = C.add_noise(frames, seed, cameras)
    return frames, plant.gripper_pose(), plant.particles(n)


def run_perceive(args) -> int:
    """``soijax perceive``: GPS or LPS on saved frames or a rendered scene; the particles and a figure."""
    import time

    import numpy as np

    from soijax import costs
    from soijax.config import from_options
    from soijax.perception import PerceptionConfig, load_frames, perceive, save_frames
    from soijax.sim.cameras import CameraConfig
    from soijax.sim.objects import preset
    from soijax.viz import loops_png

    config = from_options(args, "perception", PerceptionConfig())
    cameras = from_options(args, "cameras", CameraConfig())
    if bool(args.frames) == bool(args.scene):
        raise ValueError("give a frames file (soijax perceive FRAMES.npz) or --scene OBJECT, not both or neither")
    if args.scene:
        preset(args.scene)  # an unknown object fails before any rendering
    if args.actions < 0:
        raise ValueError(f"--actions must be >= 0 (0: the scene at rest), got {args.actions}")
    if args.save_frames and not args.scene:
        raise ValueError("--save-frames writes a rendered scene's frames; it needs --scene OBJECT")
    for option, path in (("--out", args.out), ("--figure", args.figure), ("--save-frames", args.save_frames)):
        if path:
            check_output(path, option)
    if args.scene:
        t0 = time.perf_counter()
        frames, grippers, reference = scene_frames(
            args.scene, args.actions, cameras, not args.no_noise, args.seed, config.n_particles
        )
        views, source = (
            frames,
            (
                f"the {args.scene}'s scene"
                + (f" after {args.actions} scripted actions" if args.actions else " at rest")
                + f", {len(frames)} rendered views "
                f"({cameras.width}×{cameras.height}) in {time.perf_counter() - t0:.2f} s"
            ),
        )
        if args.save_frames:
            save_frames(args.save_frames, frames, grippers, reference)
            print(f"frames: {args.save_frames}")
    else:
        views, extras = load_frames(args.frames)
        grippers, reference = extras.get("grippers"), extras.get("particles")
        source = f"{args.frames}, {len(views)} views"
        if args.out.endswith(".npz") and grippers is None:
            raise ValueError(
                f"--out {args.out}: an .npz is an observation for `soijax plan` (particles and grippers), "
                f"and {args.frames} holds no grippers; write the particles alone (--out NAME.npy)"
            )
    t0 = time.perf_counter()
    perceive(views, config, args.method, grippers=grippers)
    first_ms = 1e3 * (time.perf_counter() - t0)
    t0 = time.perf_counter()  # timed again: the first call loads Open3D (seconds)
    result = perceive(views, config, args.method, grippers=grippers)
    wall_ms = 1e3 * (time.perf_counter() - t0)
    particles = np.asarray(result.particles, np.float32)
    print(
        f"{args.method.upper()} on {source}: {len(particles)} particles from {len(result.cloud)} SOI points in "
        f"{wall_ms:.1f} ms ({sum(result.timings.values()):.1f} ms in its stages; the first call, which loads "
        f"Open3D, {first_ms:.0f} ms)"
    )
    for note in result.notes:
        print(f"  note: {note}")
    title = f"{args.method.upper()}: {len(particles)} particles, {wall_ms:.0f} ms"
    if reference is not None:
        d = np.linalg.norm(particles[:, None].astype(np.float64) - reference[None], axis=-1)
        cd = 100 * 0.5 * float(d.min(axis=1).mean() + d.min(axis=0).mean())  # per-point Euclidean Chamfer
        if len(reference) == len(particles):
            emd = 100 * costs.exact_emd(particles, reference, "mean")
            hybrid = 100 * costs.hybrid_metric(particles, reference)
            print(
                f"error against the simulator's {len(reference)} particles: hybrid {hybrid:.2f} cm (CD {cd:.2f} cm, "
                f"EMD {emd:.2f} cm; the perceived ones lie on the loop's surface, the simulator's on its centre line)"
            )
            title += f"; hybrid {hybrid:.2f} cm from the simulator's"
        else:
            print(f"error against the {len(reference)} reference particles: CD {cd:.2f} cm")
    if args.out.endswith(".npz"):  # an observation: what `soijax plan --observation` reads
        from soijax.fileio import atomic_write

        grip = np.asarray(grippers, np.float32)
        atomic_write(args.out, lambda f: np.savez(f, particles=particles, grippers=grip))
        print(f"observation: {args.out} (particles {particles.shape[0]}×3 and grippers 2×4, float32)")
    elif args.out:
        from soijax.fileio import atomic_write

        atomic_write(args.out, lambda f: np.save(f, particles))
        print(f"particles: {args.out} ({particles.shape[0]}×3 float32, m)")
    if args.figure:
        loops = [result.cloud, particles] + ([reference] if reference is not None else [])
        labels = [f"SOI cloud ({len(result.cloud)})", f"{args.method.upper()} particles"] + (
            ["simulator"] if reference is not None else []
        )
        handles = [None, result.handles] + ([grippers] if reference is not None else [])
        print(f"figure: {loops_png(args.figure, loops, labels, handles, title=title)}")
    return 0


def run_inspect(args) -> int:
    """``soijax inspect``: a dataset's summary and a figure of a few frames."""
    import numpy as np

    from soijax.data import load_dataset
    from soijax.viz import loops_png

    ds = load_dataset(args.dataset)
    meta, cfg = ds.meta, ds.meta["config"]
    print(
        f"{args.dataset}: {ds.n_episodes} episodes × {ds.n_frames} frames × {ds.n_particles} particles "
        f"({ds.n_episodes * ds.n_frames} frames; backend {meta.get('backend', '?')}, "
        f"created {meta.get('created', '?')}, soijax {meta.get('soijax_version', '?')})"
    )
    print(f"object: {cfg.get('object') or 'custom'}; loop {json.dumps(cfg['loop'])}")
    print(f"bounds: {json.dumps(cfg['bounds'])}; seed {cfg['seed']}")
    for name, arr in ds.arrays().items():
        if arr.dtype.kind == "f":
            print(
                f"  {name:10s} {str(arr.shape):22s} min {arr.min():+.4f}  max {arr.max():+.4f}  mean {arr.mean():+.4f}"
            )
    g = ds.grippers
    d = np.linalg.norm(g[..., 0, :3] - g[..., 1, :3], axis=-1)
    print(
        f"  gripper distance  min {d.min():.4f}  max {d.max():.4f} m; "
        f"worst closing gap {1e3 * ds.residual.max():.3f} mm"
    )
    frames = sorted({0, ds.n_frames // 2, ds.n_frames - 1})
    fig = loops_png(
        args.figure,
        [ds.particles[0, t] for t in frames],
        [f"episode 0, frame {t}" for t in frames],
        [ds.grippers[0, t] for t in frames],
        title=f"{args.dataset}: episode 0",
    )
    print(f"figure: {fig}")
    return 0


__all__ = [
    "check_output",
    "load_array_file",
    "read_observation",
    "read_points",
    "run_inspect",
    "run_perceive",
    "run_plan",
]
