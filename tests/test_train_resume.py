"""A killed ``soijax train`` resumes to the weights of an uninterrupted run (same seed)."""

import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
from flax import serialization

from soijax.data import GenerateConfig, generate, load_dataset
from soijax.dynamics import ModelConfig, TrainConfig, load_checkpoint, train
from soijax.dynamics.training import resume_path

DATA = GenerateConfig(n_episodes=6, actions_per_episode=4, batch_size=6, backend="mujoco", n_particles=16, seed=5)
MODEL = ModelConfig(hidden=16, propagation_steps=1)
TRAIN = TrainConfig(epochs=4, batch_size=4, sinkhorn_iterations=10, eval_batch=8, seed=2)
OPTS = ["--model.hidden", "16", "--model.propagation_steps", "1", "--train.epochs", "4", "--train.batch_size", "4",
        "--train.sinkhorn_iterations", "10", "--train.eval_batch", "8", "--train.seed", "2"]


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("resume") / "data"
    generate(DATA, str(d), progress=False)
    return d


def _cli(data, out, cwd, sleep=None, extra=()):
    env = {k: v for k, v in os.environ.items() if k != "SOIJAX_TRAIN_SLEEP"}
    env.setdefault("SOIJAX_JAX_CACHE", "/tmp/soijax_jax_cache")
    if sleep is not None:
        env["SOIJAX_TRAIN_SLEEP"] = str(sleep)
    log = open(os.path.join(cwd, "stderr.log"), "ab")
    return subprocess.Popen([sys.executable, "-m", "soijax.cli", "--quiet", "train", str(data), "--out", str(out),
                             *OPTS, *extra], cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=log)


def test_killed_training_resumes_to_the_uninterrupted_result(dataset_dir, tmp_path):
    out = tmp_path / "model.msgpack"
    state = resume_path(out)
    proc = _cli(dataset_dir, out, tmp_path, sleep=60)
    deadline = time.monotonic() + 180
    while not state.exists():  # the first epoch is done and saved
        assert proc.poll() is None, (tmp_path / "stderr.log").read_text()
        assert time.monotonic() < deadline, "no training state written in 180 s"
        time.sleep(0.05)
    time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert state.exists()
    assert serialization.msgpack_restore(state.read_bytes())["epoch"] == 0  # killed after epoch 0 of 4

    assert _cli(dataset_dir, out, tmp_path).wait(timeout=300) == 0, (tmp_path / "stderr.log").read_text()
    assert not state.exists()  # a completed run leaves no resumable state
    resumed = load_checkpoint(out)
    assert [h["epoch"] for h in resumed.extra["history"]][0] == 0  # one history across the two processes

    ds = load_dataset(str(dataset_dir))
    ref = train(*ds.action_frames(), MODEL, TRAIN, checkpoint=tmp_path / "ref.msgpack", progress=False)
    assert resumed.extra["epoch"] == ref.best_epoch
    for a, b in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(ref.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    ref_hist = [(h["epoch"], h["train"], h["val"]) for h in ref.history[: ref.best_epoch + 1]]
    got_hist = [(h["epoch"], h["train"], h["val"]) for h in resumed.extra["history"]]
    assert got_hist == ref_hist


def test_resume_refuses_another_configuration(dataset_dir, tmp_path):
    out = tmp_path / "model.msgpack"
    proc = _cli(dataset_dir, out, tmp_path, sleep=60)
    deadline = time.monotonic() + 180
    while not resume_path(out).exists():
        assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "stderr.log").read_text()
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    ds = load_dataset(str(dataset_dir))
    other = TrainConfig(**{**json.loads(json.dumps(TRAIN.__dict__)), "split": TRAIN.split, "learning_rate": 1e-3})
    with pytest.raises(ValueError, match="another run"):
        train(*ds.action_frames(), MODEL, other, checkpoint=out, progress=False)
