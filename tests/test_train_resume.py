"""A killed training run resumes to the weights of an uninterrupted run (same seed).

The run under test is a separate process (a small driver script written here) that
calls :func:`soijax.models.train`; ``SOIJAX_KILL_AT=train.epoch:N`` (:mod:`soijax.faults`)
SIGKILLs it once epoch N - 1's state is on disk, between epochs, as a user's kill would land.
"""

import dataclasses
import json
import os
import signal
import subprocess
import sys

import jax
import numpy as np
import pytest

from soijax.data import GenerateConfig, generate, load_dataset
from soijax.fileio import write_msgpack
from soijax.models import FITTING, GNN, ModelConfig, TrainConfig, load_model, train
from soijax.models.msm import MassSpring, MSMConfig
from soijax.models.resume import TRAIN_STATE_FORMAT, TRAIN_STATE_VERSION, read_resume, resume_path

DATA = GenerateConfig(n_episodes=6, actions_per_episode=4, batch_size=6, backend="mujoco", n_particles=16, seed=5)
MODEL = ModelConfig(hidden=16, propagation_steps=1)
TRAIN = TrainConfig(
    epochs=4, batch_size=4, eval_batch=8, seed=2, cost=dataclasses.replace(TrainConfig().cost, sinkhorn_iterations=10)
)

DRIVER = '''
"""Train MODEL with TRAIN on a dataset."""
import json, os, sys

import jax

jax.config.update("jax_compilation_cache_dir", os.environ.get("SOIJAX_JAX_CACHE", "/tmp/soijax_jax_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

from soijax.config import from_dict
from soijax.data import load_dataset
from soijax.models import GNN, ModelConfig, TrainConfig, train

data, out, model, config = sys.argv[1:5]
ds = load_dataset(data)
model = GNN(from_dict(ModelConfig, json.loads(model)), 16)
train(model, *ds.action_frames(), from_dict(TrainConfig, json.loads(config)),
      checkpoint=out, progress=False, scene=ds.scene)
'''


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("resume") / "data"
    generate(DATA, str(d), progress=False)
    return d


def _run(data, out, cwd, kill_at=None):
    """The driver in a subprocess, training MODEL with TRAIN on ``data`` into ``out``; killed at
    ``kill_at`` (``SOIJAX_KILL_AT``) if given."""
    driver = cwd / "driver.py"
    driver.write_text(DRIVER)
    env = {k: v for k, v in os.environ.items() if k != "SOIJAX_KILL_AT"}
    env.setdefault("SOIJAX_JAX_CACHE", "/tmp/soijax_jax_cache")
    if kill_at is not None:
        env["SOIJAX_KILL_AT"] = kill_at
    log = open(os.path.join(cwd, "stderr.log"), "ab")
    args = [str(data), str(out), json.dumps(dataclasses.asdict(MODEL)), json.dumps(dataclasses.asdict(TRAIN))]
    return subprocess.Popen(
        [sys.executable, str(driver), *args], cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=log
    )


def test_killed_training_resumes_to_the_uninterrupted_result(dataset_dir, tmp_path):
    out = tmp_path / "model.msgpack"
    state = resume_path(out)
    proc = _run(dataset_dir, out, tmp_path, kill_at="train.epoch:1")  # killed once epoch 0 is saved
    proc.wait(timeout=300)  # a hang guard only
    assert proc.returncode == -signal.SIGKILL, (tmp_path / "stderr.log").read_text()
    assert state.exists()
    assert read_resume(state)["epoch"] == 0  # killed after epoch 0 of 4

    assert _run(dataset_dir, out, tmp_path).wait(timeout=300) == 0, (tmp_path / "stderr.log").read_text()
    assert read_resume(state)["complete"]  # a completed run's state is kept, marked complete
    resumed = load_model(out)
    assert [h["epoch"] for h in resumed.extra["history"]][0] == 0  # one history across the two processes

    ds = load_dataset(str(dataset_dir))
    assert resumed.scene == ds.scene and resumed.cost == TRAIN.cost
    ref = train(
        GNN(MODEL, DATA.n_particles), *ds.action_frames(), TRAIN, checkpoint=tmp_path / "ref.msgpack", progress=False
    )
    assert resumed.extra["epoch"] == ref.best_epoch
    for a, b in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(ref.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    ref_hist = [(h["epoch"], h["train"], h["val"]) for h in ref.history[: ref.best_epoch + 1]]
    got_hist = [(h["epoch"], h["train"], h["val"]) for h in resumed.extra["history"]]
    assert got_hist == ref_hist


def test_resume_refuses_another_configuration(dataset_dir, tmp_path):
    out = tmp_path / "model.msgpack"
    proc = _run(dataset_dir, out, tmp_path, kill_at="train.epoch:1")
    proc.wait(timeout=300)  # a hang guard only
    assert proc.returncode == -signal.SIGKILL and resume_path(out).exists(), (tmp_path / "stderr.log").read_text()
    ds = load_dataset(str(dataset_dir))
    other = dataclasses.replace(TRAIN, learning_rate=1e-3)
    with pytest.raises(ValueError, match="another run"):
        train(GNN(MODEL, DATA.n_particles), *ds.action_frames(), other, checkpoint=out, progress=False)


def test_on_epoch_sees_every_epoch_after_its_state_is_saved(dataset_dir, tmp_path):
    ds = load_dataset(str(dataset_dir))
    out = tmp_path / "m.msgpack"
    seen = []

    def on_epoch(epoch, entry):
        seen.append((epoch, entry["epoch"], read_resume(resume_path(out))["epoch"]))
        entry["val"] = None  # the callback's copy: the run's history is not touched

    result = train(
        GNN(MODEL, DATA.n_particles),
        *ds.action_frames(),
        dataclasses.replace(TRAIN, epochs=2),
        checkpoint=out,
        progress=False,
        on_epoch=on_epoch,
    )
    assert seen == [(0, 0, 0), (1, 1, 1)]
    assert all(h["val"] is not None for h in result.history)


def test_damaged_training_state_is_refused_with_what_to_do(dataset_dir, tmp_path):
    ds = load_dataset(str(dataset_dir))
    out = tmp_path / "m.msgpack"
    resume_path(out).write_bytes(b"\x85\xa6format")  # truncated
    with pytest.raises(ValueError, match="not a readable training state.*delete it to start over"):
        train(GNN(MODEL, DATA.n_particles), *ds.action_frames(), TRAIN, checkpoint=out, progress=False)


class _Stop(Exception):
    pass


def test_a_state_recorded_before_cost_chamfer_resumes_as_the_squared_chamfer(dataset_dir, tmp_path):
    # resume states written before CostConfig.chamfer existed have no "chamfer" in their key's cost: such a
    # run trained with the squared Chamfer, so it resumes under chamfer="squared" and no other
    ds = load_dataset(str(dataset_dir))
    out = tmp_path / "m.msgpack"
    squared = dataclasses.replace(TRAIN, epochs=2, cost=dataclasses.replace(TRAIN.cost, chamfer="squared"))

    def stop(epoch, entry):
        raise _Stop

    with pytest.raises(_Stop):  # killed after epoch 0, its state on disk
        train(GNN(MODEL, DATA.n_particles), *ds.action_frames(), squared, checkpoint=out, progress=False, on_epoch=stop)
    state = read_resume(resume_path(out))
    key = json.loads(state["key"])
    assert key["train"]["cost"].pop("chamfer") == "squared"
    write_msgpack(resume_path(out), TRAIN_STATE_FORMAT, TRAIN_STATE_VERSION, dict(state, key=json.dumps(key)))

    euclidean = dataclasses.replace(squared, cost=dataclasses.replace(squared.cost, chamfer="euclidean"))
    with pytest.raises(ValueError, match="another run"):
        train(GNN(MODEL, DATA.n_particles), *ds.action_frames(), euclidean, checkpoint=out, progress=False)
    seen = []
    result = train(
        GNN(MODEL, DATA.n_particles),
        *ds.action_frames(),
        squared,
        checkpoint=out,
        progress=False,
        on_epoch=lambda epoch, entry: seen.append(epoch),
    )
    assert seen == [1] and [h["epoch"] for h in result.history] == [0, 1]  # resumed, not started over
    assert load_model(out).cost == squared.cost


def test_a_fitted_baseline_resumes_to_the_uninterrupted_result(dataset_dir, tmp_path):
    # one trainer for every kind: a mass-spring fit stopped after its first epoch goes on from it
    ds = load_dataset(str(dataset_dir))
    model = MassSpring(MSMConfig(), DATA.n_particles)
    fit = dataclasses.replace(FITTING, epochs=3, batch_size=4, eval_batch=8, cost=TRAIN.cost)
    out = tmp_path / "msm.msgpack"

    def stop(epoch, entry):
        raise _Stop

    with pytest.raises(_Stop):
        train(model, *ds.action_frames(), fit, checkpoint=out, progress=False, on_epoch=stop)
    assert read_resume(resume_path(out))["epoch"] == 1  # the first epoch is 1: epoch 0 is the initial guess
    seen = []
    got = train(model, *ds.action_frames(), fit, checkpoint=out, progress=False, on_epoch=lambda e, h: seen.append(e))
    ref = train(model, *ds.action_frames(), fit, progress=False)
    assert seen == [2, 3] and [h["epoch"] for h in got.history] == [1, 2, 3]
    assert got.best_epoch == ref.best_epoch and got.test == ref.test
    for a, b in zip(jax.tree.leaves(got.params), jax.tree.leaves(ref.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert load_model(out).model == model
