"""Faults: a SIGKILL at a random point of `generate`, `train` and `evaluate`, then the same
command again, ends where an uninterrupted run ends and loses nothing written before the
kill; output locations that cannot take the output are refused before the work; a
perception failure mid-episode is recorded and never planned on.

The kill tests run the real command line (``python -m soijax.cli``) as a subprocess that
SIGKILLs itself (``SOIJAX_KILL_AT``, :mod:`soijax.faults`) at a point drawn from a seeded
generator: random, and the same every run. The point is one of those the command passes:
after its ``k``-th unit of work (chunk, epoch, chunk of trials) is on disk, or in the
middle of writing unit ``k + 1`` (an atomic write's temporary file written but not renamed,
an append to the evaluation log half done). Meanwhile this process makes the uninterrupted
reference. The same command then runs again to completion in this process
(``soijax.cli.main``; for evaluate, ``evaluate()`` with the reference's compiled
controller, the command's library call, to spare a third trace of the planner).
"""

import dataclasses
import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import pytest
from conftest import eval_argv

from soijax import fileio
from soijax.constraints import is_feasible
from soijax.control import Controller, run_episode
from soijax.control.runner import model_predictor
from soijax.costs import CostConfig
from soijax.data import GenerateConfig, generate, load_dataset
from soijax.data.writer import dataset_bytes
from soijax.fileio import OutputError, check_writable
from soijax.models import GNN, ModelConfig, TrainConfig, load_model, save_model, train, training
from soijax.models import gnn as model_lib
from soijax.models.training import read_resume, resume_path
from soijax.perception import PerceptionError
from soijax.perception.observe import ObservationCheck, ObservationGuard, check_observation
from soijax.planning import PlannerConfig
from soijax.scene import SceneSpec
from soijax.sim.host import HostLoop
from soijax.sim.objects import preset
from soijax.tasks import evaluation as E

ROOT = Path(__file__).resolve().parent.parent
CACHE = os.environ.get("SOIJAX_JAX_CACHE", "/tmp/soijax_jax_cache")
# the kill points: random, and the same ones every run (one generator a command); SOIJAX_KILL_SEED
# draws others, as reproducibly
KILL_SEED = int(os.environ.get("SOIJAX_KILL_SEED", "18"))
IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0

# the smallest sizes the other tests use, so that the compile cache already holds them
N = 16
# tests/test_train_resume.py's dataset (the batch size does not change the data, only the chunks)
DATA = GenerateConfig(n_episodes=6, actions_per_episode=4, batch_size=1, backend="mujoco", n_particles=N, seed=5)
DATA_ARGS = [
    "--data.n_episodes",
    "6",
    "--data.actions_per_episode",
    "4",
    "--data.batch_size",
    "1",
    "--data.backend",
    "mujoco",
    "--data.n_particles",
    str(N),
    "--data.seed",
    "5",
]
MODEL = ModelConfig(hidden=16, propagation_steps=1)
TRAIN = TrainConfig(
    epochs=5, batch_size=4, eval_batch=8, seed=2, cost=dataclasses.replace(TrainConfig().cost, sinkhorn_iterations=10)
)
TRAIN_ARGS = [
    "--model.hidden",
    "16",
    "--model.propagation_steps",
    "1",
    "--train.epochs",
    "5",
    "--train.batch_size",
    "4",
    "--train.eval_batch",
    "8",
    "--train.seed",
    "2",
    "--train.cost.sinkhorn_iterations",
    "10",
]
PLANNER = PlannerConfig(horizon=2, samples=8, refine=1, lbfgs_steps=1)
COST = CostConfig(sinkhorn_iterations=5)
STEPS = 2


def _cli(*args):
    return [sys.executable, "-m", "soijax.cli", "--quiet", *map(str, args)]


def _start(cmd, cwd, kill_at):
    env = dict(os.environ, PYTHONPATH=str(ROOT), SOIJAX_JAX_CACHE=CACHE, SOIJAX_KILL_AT=kill_at)
    log = open(Path(cwd) / "stderr.log", "ab")
    return subprocess.Popen(cmd, cwd=cwd, env=env, stdout=log, stderr=subprocess.STDOUT)


def _log(cwd) -> str:
    return (Path(cwd) / "stderr.log").read_text()[-3000:]


class Killer:
    """Run ``cmd`` in a subprocess (the test makes its reference meanwhile) that kills itself at
    a point drawn from this command's own generator; ``result()`` waits for it and returns
    ``(point, n)``: killed the ``n``-th time it reached ``point``.

    ``points``: ``{point: (lo, hi)}``, the points this command passes and the range of ``n``
    (inclusive) that leaves part of its work undone; the point is drawn first, then ``n``."""

    def __init__(self, cmd, cwd, points: dict):
        rng = np.random.default_rng([KILL_SEED, ["generate", "train", "evaluate"].index(cmd[4])])
        self.point = str(rng.choice(sorted(points)))
        lo, hi = points[self.point]
        self.n = int(rng.integers(lo, hi + 1))
        self.cwd = cwd
        self.proc = _start(cmd, cwd, f"{self.point}:{self.n}")

    def result(self):
        try:
            self.proc.wait(timeout=900)  # a hang guard only: the kill point is the run's own
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"the run did not reach {self.point}:{self.n} in 900 s:\n{_log(self.cwd)}")
        assert self.proc.returncode == -signal.SIGKILL, (self.point, self.n, self.proc.returncode, _log(self.cwd))
        return self.point, self.n


def _temps(d) -> list:
    """The temporary files of killed atomic writes in ``d`` (:func:`soijax.fileio.atomic_write`'s names)."""
    return sorted(p.name for p in Path(d).glob(".*.tmp"))


def _digest(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# ----------------------------------------------------------------------------- preflight


@pytest.fixture
def read_only(tmp_path, monkeypatch):
    """A directory that cannot be written: chmod 0o555, and for root (whom permission bits do
    not stop) a refusing ``os.access`` and a probe write that fails as on a read-only mount."""
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    if IS_ROOT:
        real_access, real_mkstemp = os.access, fileio.tempfile.mkstemp
        inside = lambda p: Path(os.fspath(p)).absolute().is_relative_to(d)  # noqa: E731
        monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if inside(p) else real_access(p, mode, **kw))

        def mkstemp(*a, dir=None, **kw):
            if dir is not None and inside(dir):
                raise OSError(errno.EROFS, "Read-only file system", str(dir))
            return real_mkstemp(*a, dir=dir, **kw)

        monkeypatch.setattr(fileio.tempfile, "mkstemp", mkstemp)
    yield d
    d.chmod(0o755)


def test_read_only_directory_is_refused_before_the_work(read_only, capsys):
    with pytest.raises(OutputError, match=f"cannot write the dataset to {read_only}/data.*not writable"):
        check_writable(read_only / "data", 0, "dataset")  # a directory still to make, in a read-only one
    # every command's library entry point, before it computes anything (no chunk, no epoch, no compile)
    with pytest.raises(OutputError, match="dataset"):
        generate(DATA, str(read_only / "data"), progress=False)
    assert not (read_only / "data").exists()
    with pytest.raises(OutputError, match="evaluation log"):
        E.evaluate(E.EvaluateConfig(trials=1, out=str(read_only / "log.jsonl")), progress=False)
    from soijax.models import msm

    with pytest.raises(OutputError, match="model file"):  # before the dataset is even read
        msm.fit_dataset(read_only / "no-dataset-needed", read_only / "msm.msgpack")
    # the command line: one line naming the path and the fix, exit status 2
    from soijax import cli

    assert cli.main(["--quiet", "generate", str(read_only / "data"), *DATA_ARGS]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("soijax generate: error: cannot write the dataset to") and "\n" not in err
    assert str(read_only) in err and "choose a writable output directory" in err


@pytest.mark.skipif(IS_ROOT, reason="root writes through chmod 0o555; the fixture's monkeypatched case covers it")
def test_a_real_read_only_directory_without_any_patch(tmp_path):
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    try:
        with pytest.raises(OutputError, match="not writable"):
            check_writable(d / "x", 0, "output")
        with pytest.raises(OutputError, match="permission denied"):
            fileio.atomic_write_bytes(d / "f.bin", b"data")
    finally:
        d.chmod(0o755)


def test_full_disk_is_refused_before_the_work(tmp_path, monkeypatch):
    real = shutil.disk_usage
    free = {"bytes": 10 << 20}  # 10 MB free, below the margin alone
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=free["bytes"]))
    with pytest.raises(
        OutputError, match=r"not enough free disk space for the dataset.*10\.5 MB free.*free some space"
    ):
        generate(DATA, str(tmp_path / "data"), progress=False)
    assert not (tmp_path / "data").exists()
    big = dataclasses.replace(DATA, n_episodes=1_000_000)  # 1e6 episodes need GBs: refused with the estimate
    free["bytes"] = 1 << 30
    with pytest.raises(OutputError, match=r"about [\d.]+ GB to write"):
        generate(big, str(tmp_path / "data"), progress=False)
    ds = {
        "particles": np.zeros((6, 4, N, 3), np.float32),
        "grippers": np.zeros((6, 4, 2, 4), np.float32),
        "actions": np.zeros((6, 3, 8), np.float32),
    }
    free["bytes"] = 1 << 20
    with pytest.raises(OutputError, match="checkpoint"):
        train(
            GNN(MODEL, N),
            ds["particles"],
            ds["grippers"],
            ds["actions"],
            TRAIN,
            checkpoint=tmp_path / "m.msgpack",
            progress=False,
        )
    assert not (tmp_path / "m.msgpack").exists()


def test_a_full_disk_while_writing_keeps_the_old_file_and_says_what_to_do(tmp_path):
    path = tmp_path / "f.bin"
    fileio.atomic_write_bytes(path, b"old")

    def fill(f):
        f.write(b"new, half")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OutputError, match=f"could not write {path}: the file system is full; free some space"):
        fileio.atomic_write(path, fill)
    assert path.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["f.bin"]
    with pytest.raises(OutputError, match="read-only; choose a writable output location"):
        fileio.atomic_write(path, lambda f: (_ for _ in ()).throw(OSError(errno.EROFS, "Read-only file system")))
    with pytest.raises(OSError) as other:  # an error that is not the location's stays what it was
        fileio.atomic_write(path, lambda f: (_ for _ in ()).throw(OSError(errno.EIO, "I/O error")))
    assert not isinstance(other.value, OutputError)


def test_a_full_disk_while_appending_to_the_log(tmp_path, monkeypatch):
    log = tmp_path / "log.jsonl"
    E._append(log, [{"kind": "header"}])

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OutputError, match="log.jsonl: the file system is full; free some space and run the same"):
        E._append(log, [{"kind": "trial", "index": 0}])


# ----------------------------------------------------------------------------- a torn log line


def test_a_torn_last_line_is_dropped_even_when_it_parses(tmp_path):
    log = tmp_path / "log.jsonl"
    E._append(log, [{"kind": "header", "config": {}}, {"kind": "trial", "index": 0}])
    whole = log.read_bytes()
    for torn in (b'{"kind":"trial","ind', b'{"kind":"trial","index":1}', b"[1", b"7"):  # the last: a kill before "\n"
        log.write_bytes(whole + torn)
        got = E.read_log(log)
        assert sorted(got["trials"]) == [0], torn
        E._append(log, [{"kind": "trial", "index": 2}])  # the next append cuts the torn line off first
        assert log.read_bytes() == whole + b'{"kind":"trial","index":2}\n'
        assert sorted(E.read_log(log)["trials"]) == [0, 2]
    log.write_bytes(whole + b"[1, 2]\n")
    with pytest.raises(ValueError, match="line 3 is not"):  # a JSON object, or a record of the log
        E.read_log(log)


# ----------------------------------------------------------------------------- kills: generate, train, evaluate


N_CHUNKS = -(-DATA.n_episodes // DATA.batch_size)


def _model(path: Path) -> Path:
    p = preset("bag")
    params = model_lib.init_params(MODEL, jax.random.PRNGKey(0), N)
    save_model(
        path,
        GNN(MODEL, N),
        params,
        scene=SceneSpec(loop=p.loop, sim=p.sim, bounds=p.bounds, n_particles=N, object="bag"),
        cost=COST,
    )
    return path


EVAL_TRIALS = 8


def _eval_config(model, out) -> E.EvaluateConfig:
    return E.EvaluateConfig(
        task="servo:LO-SO",
        object="bag",
        trials=EVAL_TRIALS,
        steps=STEPS,
        model=str(model),
        out=str(out),
        batch=2,
        backend="mujoco",
        planner=PLANNER,
        solver="batch",
    )


def _eval_args(model, out):
    return ["evaluate", *eval_argv(model, out, trials=EVAL_TRIALS, steps=STEPS)]


# where each command can be killed with work left to do: (lo, hi), the n of SOIJAX_KILL_AT=point:n
EVAL_CHUNKS = EVAL_TRIALS // 2
GENERATE_POINTS = {
    "generate.chunk": (1, N_CHUNKS - 1),  # after chunk n - 1
    "fileio.write": (3, N_CHUNKS + 1),
}  # writes: meta.json, then chunk c as write c + 2
TRAIN_POINTS = {
    "train.epoch": (1, TRAIN.epochs - 1),  # after epoch n - 1's state
    # writes: each epoch its best checkpoint (if better, always at epoch 0), then its state;
    # the first epochs + 1 writes are the epochs'
    "fileio.write": (3, TRAIN.epochs + 1),
}
EVAL_POINTS = {
    "evaluate.chunk": (1, EVAL_CHUNKS - 1),  # after trial chunk n - 1
    "evaluate.append": (4, EVAL_CHUNKS + 2),
}  # appends: header, run, then chunk c as append c + 3


@pytest.fixture(scope="module")
def kills(tmp_path_factory):
    """The three killed runs, under way at once in the background (subprocesses, see
    :class:`Killer`), and the uninterrupted dataset made meanwhile here."""
    d = tmp_path_factory.mktemp("faults")
    gen, ev, tr = d / "generate", d / "evaluate", d / "train"
    for x in (gen, ev, tr):
        x.mkdir()
    model = _model(ev / "bag.msgpack")
    log = ev / "killed.jsonl"
    evaluate_killer = Killer(_cli(*_eval_args(model, log)), ev, EVAL_POINTS)
    data = gen / "killed"
    generate_killer = Killer(_cli("generate", data, *DATA_ARGS), gen, GENERATE_POINTS)
    generate(DATA, str(gen / "ref"), progress=False)  # the reference; the train run learns from it

    ckpt = tr / "model.msgpack"
    train_args = ["train", str(gen / "ref"), "--out", str(ckpt), *TRAIN_ARGS]
    train_killer = Killer(_cli(*train_args), tr, TRAIN_POINTS)
    return {
        "generate": (str(gen / "ref"), data, generate_killer),
        "train": (train_args, ckpt, train_killer),
        "evaluate": (model, log, evaluate_killer),
    }


@pytest.fixture(scope="module")
def generated(kills):
    return kills["generate"]


def test_generate_killed_at_a_random_point_resumes_to_the_same_dataset(generated):
    from soijax import cli

    ref_dir, out, killer = generated
    point, n = killer.result()
    k, torn = (n, False) if point == "generate.chunk" else (n - 2, True)  # torn: killed writing chunk k
    print(f"generate killed at {point}:{n}: {k} of {N_CHUNKS} chunks on disk" + (", the next mid-write" * torn))
    before = {p.name: _digest(p) for p in out.glob("episodes_*.npz")}
    meta = json.loads((out / "meta.json").read_text())
    assert meta["complete"] is False and k == len(before) < N_CHUNKS, (point, n, sorted(before))
    assert sorted(before) == [f"episodes_{c:05d}.npz" for c in range(k)]
    temps = _temps(out)  # a kill inside chunk k's write leaves its temporary file, whole but not renamed
    assert [t.rsplit(".", 2)[0] for t in temps] == ([f".episodes_{k:05d}.npz"] if torn else []), temps
    for name in before:  # what the kill left complete is a readable chunk, never a torn one
        np.load(out / name)

    assert cli.main(["--quiet", "generate", str(out), *DATA_ARGS]) == 0  # the same command again
    after = {p.name: _digest(p) for p in out.glob("episodes_*.npz")}
    assert {k: after[k] for k in before} == before  # kept, byte for byte, not recomputed
    assert sorted(p.name for p in out.iterdir()) == sorted(after) + ["meta.json"]  # no temporary file left
    done = json.loads((out / "meta.json").read_text())
    assert done["complete"] is True and done["created"] == meta["created"]
    got, ref = load_dataset(str(out)), load_dataset(ref_dir)
    assert got.config == ref.config == DATA
    for name, v in ref.arrays().items():
        np.testing.assert_array_equal(got.arrays()[name], v, err_msg=name)


def test_the_dataset_estimate_is_what_generate_writes(generated):
    ref = generated[0]
    chunks = sorted(Path(ref).glob("episodes_*.npz"))
    written = sum(p.stat().st_size for p in chunks)
    estimate = dataset_bytes(DATA)
    assert estimate <= written < estimate + 4096 * len(chunks)  # .npz headers: under 4 kB a chunk


# ----------------------------------------------------------------------------- kill: train


def _counting(steps_fns, calls):
    train_step, eval_loss = steps_fns

    def counted(*a):
        calls.append(1)
        return train_step(*a)

    return counted, eval_loss


def test_train_killed_at_a_random_point_resumes_to_the_same_weights(kills, tmp_path, monkeypatch):
    from soijax import cli

    ref_dir = kills["generate"][0]
    args, out, killer = kills["train"]
    state = resume_path(out)
    ds = load_dataset(ref_dir)
    result = train(
        GNN(MODEL, N), *ds.action_frames(), TRAIN, checkpoint=tmp_path / "ref.msgpack", progress=False, scene=ds.scene
    )
    ref = load_model(tmp_path / "ref.msgpack")
    point, n = killer.result()
    writes, best = [], np.inf  # the run's atomic writes in order: "checkpoint" when better, then the epoch's state
    for h in result.history:
        if h["val"] < best:
            best = h["val"]
            writes.append("checkpoint")
        writes.append(h["epoch"])
    # train.epoch:n: after epoch n - 1's state; fileio.write:n: inside write n, the writes before it done
    k = n if point == "train.epoch" else sum(isinstance(w, int) for w in writes[: n - 1])
    print(
        f"train killed at {point}:{n}: {k} of {TRAIN.epochs} epochs on disk"
        + (
            ""
            if point == "train.epoch"
            else ", killed writing "
            + ("the best checkpoint" if writes[n - 1] == "checkpoint" else f"epoch {writes[n - 1]}'s state")
        )
    )
    saved = read_resume(state)  # the kill left a readable state and a readable checkpoint
    assert k == saved["epoch"] + 1, (point, n, writes)
    load_model(out)
    torn = [] if point == "train.epoch" else ["." + (out.name if writes[n - 1] == "checkpoint" else state.name)]
    assert [t.rsplit(".", 2)[0] for t in _temps(out.parent)] == torn, (point, n, writes)
    history_before = json.loads(saved["history"])

    steps = []  # the epochs the second run trains: none of those already done
    real_step = training.make_steps
    monkeypatch.setattr(training, "make_steps", lambda *a: _counting(real_step(*a), steps))
    assert cli.main(["--quiet", *args]) == 0  # the same command again
    assert read_resume(state)["complete"]
    from soijax.data import splits

    tr = splits.split_episodes(DATA.n_episodes, TRAIN.split, TRAIN.seed)[0]
    per_epoch = len(splits.windows(tr, DATA.n_frames, TRAIN.rollout_steps)) // TRAIN.batch_size
    assert len(steps) == (TRAIN.epochs - saved["epoch"] - 1) * per_epoch
    got = load_model(out)
    assert got.extra["epoch"] == ref.extra["epoch"] == result.best_epoch
    for a, b in zip(jax.tree.leaves(got.params), jax.tree.leaves(ref.params)):  # bit for bit
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    history = json.loads(out.with_suffix(".history.json").read_text())
    assert history[: len(history_before)] == history_before  # the epochs before the kill, timings and all
    assert [(h["epoch"], h["train"], h["val"]) for h in history] == [
        (h["epoch"], h["train"], h["val"]) for h in result.history
    ]


# ----------------------------------------------------------------------------- perception failures


@pytest.fixture(scope="module")
def loop_setup():
    p = preset("bag")
    params = model_lib.init_params(MODEL, jax.random.PRNGKey(0), N)
    controller = Controller(MODEL, params, PLANNER, p.bounds, COST)
    return p, controller


class FailingObserver:
    """The simulator's particles, except on the chosen calls: ``"raise"`` (a camera with no
    depth: PerceptionError), ``"empty"`` / ``"tiny"`` (the SOI hidden: no or 3 points),
    ``"nan"``, ``"jump"`` (half the loop missing, the other half repeated)."""

    def __init__(self, fail: dict):
        self.fail, self.calls = fail, 0

    def __call__(self, plant):
        mode, self.calls = self.fail.get(self.calls), self.calls + 1
        p = np.asarray(plant.particles(N), np.float32)
        if mode == "raise":
            raise PerceptionError("none of the 4 views has any valid depth")
        if mode == "empty":
            return np.zeros((0, 3), np.float32)
        if mode == "tiny":
            return p[:3]
        if mode == "nan":
            return np.where(np.arange(N)[:, None] == 5, np.nan, p)
        if mode == "jump":
            return np.concatenate([p[: N // 2], p[: N // 2]])
        return p


def _episode(loop_setup, fail, steps, **kw):
    p, controller = loop_setup
    plant = HostLoop(p.loop, p.sim)
    grip0 = plant.gripper_pose()
    target = plant.particles(N) + np.array([0.02, 0.0, 0.0])
    observe = FailingObserver(fail)
    log = run_episode(plant, controller, target, steps, N, seed=1, observe=observe, **kw)
    assert observe.calls == steps + 1
    assert np.all(np.isfinite(log.actions)) and is_feasible(p.bounds, grip0, log.actions)
    return log


def test_refused_observations_plan_on_the_model_prediction_then_hold(loop_setup):
    p, controller = loop_setup
    fail = {1: "raise", 2: "empty", 3: "tiny", 4: "nan"}
    log = _episode(loop_setup, fail, 6)
    assert log.perception_ok.tolist() == [True, False, False, False, False, True, True]
    assert log.perception_failures == 4
    r = log.perception_reason
    assert r[0] == "" and "perception failed: none of the 4 views" in r[1] and "no points" in r[2]
    assert "3 points perceived, 16 needed" in r[3] and "NaN" in r[4] and r[5] == r[6] == ""
    # 1 and 2 refusals in a row: planned on the prediction; from the third (hold_after=3): held still
    assert log.held.tolist() == [False, False, False, True, True, False]
    assert np.all(log.actions[3:5] == 0) and np.all(np.abs(log.actions[[0, 1, 2, 5]]).sum(1) > 0)
    assert np.isnan(log.plan_cost[3:5]).all() and np.isfinite(log.plan_cost[[0, 1, 2, 5]]).all()
    # what the planner got after the first refusal: the GNN's step from what it was given before
    # under the executed action (the model's own prediction), computed here independently
    state0 = model_lib.DynState(log.observed[0][None], log.grippers[0].astype(np.float32))
    pred = model_lib.step(MODEL, controller.params, state0, log.actions[0])
    np.testing.assert_allclose(log.observed[1], np.asarray(pred.particles[-1]), atol=1e-6)
    state1 = model_lib.DynState(log.observed[1][None], log.grippers[1].astype(np.float32))
    pred = model_lib.step(MODEL, controller.params, state1, log.actions[1])
    np.testing.assert_allclose(log.observed[2], np.asarray(pred.particles[-1]), atol=1e-6)
    np.testing.assert_array_equal(log.observed[5], log.particles[5].astype(np.float32))  # recovered: observed again
    assert np.all(np.isfinite(log.observed))


def test_a_failed_first_observation_and_an_implausible_jump(loop_setup):
    log = _episode(loop_setup, {0: "raise", 2: "jump"}, 3, check=ObservationCheck(hold_after=1))
    assert log.perception_ok.tolist() == [False, True, False, True]
    assert "Hausdorff" in log.perception_reason[2]
    # nothing to predict from before the first good observation: held; hold_after=1: held at once
    assert log.held.tolist() == [True, False, True]
    assert np.isnan(log.observed[0]).all() and np.all(log.actions[[0, 2]] == 0)


def test_a_trial_that_never_recovers_and_a_model_free_controller(loop_setup):
    class Fixed:
        """A model-free controller (no model to predict with) that always asks for one action."""

        planner, traces, history, horizon = PLANNER, 0, 1, 1

        def __init__(self, bounds):
            self.bounds, self.calls = bounds, 0

        def initial_memory(self):
            return np.zeros(1)

        def act(self, obs, target, key, memory):
            self.calls += 1
            assert np.all(np.isfinite(np.asarray(obs.particles)))  # never asked to plan on garbage
            a = np.full(8, np.nan if self.calls == 2 else 0.001, np.float32)  # its second solve fails
            return SimpleNamespace(actions=a[None], cost=0.0), memory

    p, _ = loop_setup
    fixed = Fixed(p.bounds)
    log = _episode((p, fixed), {2: "raise", 3: "raise"}, 4)
    assert log.perception_ok.tolist() == [True, True, False, False, True]
    # step 1's solve returned NaN: the zero action instead; steps 2, 3: no model, held at once
    assert log.held.tolist() == [False, True, True, True] and fixed.calls == 2
    log = _episode(loop_setup, {2: "empty", 3: "empty"}, 3)
    assert log.perception_ok.tolist() == [True, True, False, False]
    assert E.perception_record(log.perception_ok, log.perception_reason, log.held)["perception_recovered"] is False


def test_evaluate_records_perception_failures(loop_setup, tmp_path, monkeypatch):
    """`soijax evaluate --eval.perception gps` with a perception that fails on chosen frames:
    the trial records say which and why, and the run goes on."""
    import soijax.perception

    fails = {0: {1: "raise"}, 1: {1: "tiny", 2: "tiny"}}
    made = []

    def fake_observer(config, method, seed):
        made.append(seed)
        return FailingObserver(fails.get(len(made) - 1, {}))

    monkeypatch.setattr(soijax.perception, "observer", fake_observer)
    model = _model(tmp_path / "bag.msgpack")
    cfg = dataclasses.replace(_eval_config(model, tmp_path / "p.jsonl"), trials=2, perception="gps")
    res = E.evaluate(cfg, progress=False, echo=lambda *a: None, controller=loop_setup[1])
    a, b = res.records
    assert a["perception_failures"] == 1 and a["perception_failed"][0][0] == 1
    assert "valid depth" in a["perception_failed"][0][1] and a["held_steps"] == []
    assert a["perception_recovered"] is True
    assert b["perception_failures"] == 2 and [t for t, _ in b["perception_failed"]] == [1, 2]
    assert b["perception_recovered"] is False  # its last observation was refused
    for r in res.records:
        assert np.all(np.isfinite(r["actions"])) and is_feasible(
            preset("bag").bounds, np.asarray(r["start_grippers"]), r["actions"]
        )


def test_a_camera_without_depth_makes_the_real_pipeline_raise(loop_setup):
    """The rendering observer itself: depth all zero or all NaN in every view is a
    PerceptionError, which the guard records; the same observer on good frames passes the check."""
    from soijax.perception import observer
    from soijax.sim.cameras import CameraConfig

    p, controller = loop_setup
    plant = HostLoop(p.loop, p.sim)
    for blank in (0.0, np.nan):
        obs = observer(cameras=CameraConfig(width=160, height=120), n_particles=N, seed=1)
        frames = obs.frames
        obs.frames = lambda plant: [f._replace(depth=np.full_like(f.depth, blank)) for f in frames(plant)]
        with pytest.raises(PerceptionError, match="valid depth"):
            obs(plant)
        guard = ObservationGuard(N, ObservationCheck(), model_predictor(controller))
        assert guard.look(obs, plant) is None and guard.hold()
        assert not guard.ok[0] and "valid depth" in guard.reasons[0]
    # good frames pass: against the simulator's particles, and one step later against the last
    eps = p.bounds.eps
    obs = observer(cameras=CameraConfig(width=160, height=120), n_particles=N, seed=1)
    assert check_observation(obs(plant), N, plant.particles(N), 2.5 * eps) == ""
    guard = ObservationGuard(N, ObservationCheck(), None, eps)
    a = np.array([0.6 * eps, 0, 0, 0, -0.6 * eps, 0, 0, 0], np.float32)  # the grippers apart, near the bound
    for _ in range(2):
        assert guard.look(obs, plant) is not None, guard.reasons
        guard.executed(None, a)
        plant.step(a)
    assert guard.look(obs, plant) is not None and guard.ok == [True] * 3, guard.reasons


def test_observation_check_validates():
    with pytest.raises(ValueError, match="ObservationCheck.max_jump_eps"):
        ObservationCheck(max_jump_eps=0)
    with pytest.raises(ValueError, match="ObservationCheck.hold_after"):
        ObservationCheck(hold_after=-1)


# ----------------------------------------------------------------------------- kill: evaluate (last: its
# subprocess traces the planner, the longest start-up, while the tests above run)


def _same_records(a, b):
    drop = ("solve_ms",)  # wall times; every other field is the same
    return [{k: v for k, v in r.items() if k not in drop} for r in a] == [
        {k: v for k, v in r.items() if k not in drop} for r in b
    ]


def test_evaluate_killed_at_a_random_point_resumes_to_the_same_records(kills, loop_setup, tmp_path):
    model, out, killer = kills["evaluate"]
    controller = loop_setup[1]  # the planner, cost and bounds of the run's configuration
    full = E.evaluate(
        _eval_config(model, tmp_path / "full.jsonl"), progress=False, echo=lambda *a: None, controller=controller
    )
    point, n = killer.result()
    k, torn = (n, False) if point == "evaluate.chunk" else (n - 3, True)  # torn: killed appending chunk k
    print(
        f"evaluate killed at {point}:{n}: {k} of {EVAL_CHUNKS} trial chunks on disk"
        + (", the next one's last line torn" * torn)
    )
    killed = out.read_bytes()
    assert killed.endswith(b"\n") != torn, (point, n, killed[-200:])
    kept = killed[: killed.rfind(b"\n") + 1]  # whole lines; a torn tail is the kill's
    n_before = len(E.read_log(out)["trials"])
    assert 2 * k + torn == n_before < EVAL_TRIALS, (point, n)  # torn: the chunk's first line whole, its last torn

    again = E.evaluate(_eval_config(model, out), progress=False, echo=lambda *a: None, controller=controller)
    assert again.ran == EVAL_TRIALS - n_before  # nothing redone, nothing skipped
    final = out.read_bytes()
    assert final.startswith(kept)  # nothing written before the kill changed
    log = E.read_log(out)
    assert len(log["runs"]) == 2 and sorted(log["trials"]) == list(range(EVAL_TRIALS))
    assert len(final.splitlines()) == 1 + 2 + EVAL_TRIALS  # no trial twice, no torn line left
    assert _same_records([log["trials"][i] for i in range(EVAL_TRIALS)], full.records)
