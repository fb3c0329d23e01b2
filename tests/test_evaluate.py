"""``soijax evaluate``: batched trials equal to one-by-one closed loops, a JSONL log that
survives SIGKILL and resumes to the same table, refusals of wrong models and logs."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import eval_argv

from soijax.control import Controller, run_episode, run_episodes
from soijax.costs import CostConfig
from soijax.models import GNN, ModelConfig, save_model
from soijax.models.gnn import init_params
from soijax.planning import PlannerConfig
from soijax.scene import SceneSpec
from soijax.sim.host import HostLoop
from soijax.sim.objects import preset
from soijax.tasks import evaluation as E
from soijax.tasks import trials as T

N = 16
PLANNER = PlannerConfig(horizon=2, samples=8, refine=1, lbfgs_steps=1)
COST = CostConfig(sinkhorn_iterations=5)
STEPS = 2


def _model(path: Path, obj: str = "bag") -> Path:
    p = preset(obj)
    mcfg = ModelConfig(hidden=16, propagation_steps=1)
    params = init_params(mcfg, jax.random.PRNGKey(0), N)
    scene = SceneSpec(loop=p.loop, sim=p.sim, bounds=p.bounds, n_particles=N, object=obj)
    save_model(path, GNN(mcfg, N), params, scene=scene, cost=COST)
    return path


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("evaluate")
    model = _model(d / "bag.msgpack")
    from soijax.models import load_model

    ckpt = load_model(model)
    controller = Controller(ckpt.model.config, ckpt.params, PLANNER, preset("bag").bounds, COST)
    cfg = E.EvaluateConfig(
        task="servo:LO-SO",
        object="bag",
        trials=3,
        steps=STEPS,
        model=str(model),
        out=str(d / "full.jsonl"),
        batch=2,
        backend="mujoco",
        planner=PLANNER,
        solver="batch",
    )
    full = E.evaluate(cfg, progress=False, controller=controller, echo=lambda *a: None)
    return d, model, ckpt, controller, cfg, full


# A batched solve and an unbatched one fuse differently, so float32 rounds differently and
# L-BFGS amplifies it: measured for the same kind of comparison (chunked against one vmap,
# benchmarks/tolerance_chunked.py, 24 draws, one and two threads alike) at up to 3.0e-4 ε in
# the action norm, with an f32 floor of about 1e-3 ε under ulp-sized noise. The bound is
# tests/test_closed_loop.py's, 3e-3 ε; a distance moves by at most that per executed step.
ACTIONS_EPS = 3e-3


def _close_actions(got, want):
    b = preset("bag").bounds
    w = np.asarray(b.weights)
    np.testing.assert_allclose(
        np.asarray(got, np.float64) * w / b.eps, np.asarray(want, np.float64) * w / b.eps, rtol=0, atol=ACTIONS_EPS
    )


def _table(records):
    return [(r["index"], r["actions"], r["distance_cm"], r["success"]) for r in records]


def test_log_records(setup):
    d, model, ckpt, controller, cfg, full = setup
    assert full.ran == 3 and [r["index"] for r in full.records] == [0, 1, 2]
    log = E.read_log(full.path)
    assert log["header"]["config"]["task"] == "servo:LO-SO" and log["header"]["model"]["sha256"]
    assert len(log["runs"]) == 1 and log["runs"][0]["compile_s"] >= 0
    for r in full.records:
        assert np.shape(r["actions"]) == (STEPS, 8) and len(r["distance_cm"]) == STEPS + 1
        assert r["initial_cm"] >= 6.0 and r["success"] == (r["final_cm"] < 5.0)
        assert r["batch"] == 2 and len(r["solve_ms"]) == STEPS
    s = full.summary
    assert s["trials"] == 3 and 0 <= s["success_rate"] <= 100
    assert s["median_initial_cm"] == pytest.approx(np.median([r["initial_cm"] for r in full.records]))


def test_batched_equals_one_by_one(setup):
    """Each trial of the batch takes the actions it takes alone in run_episode."""
    d, model, ckpt, controller, cfg, full = setup
    task = cfg.task_spec
    p = preset("bag")
    for rec in full.records[:2]:
        trial = T.draw_trial(task, "bag", rec["index"], cfg.seed, N)
        plant = HostLoop(p.loop, p.sim)
        plant.set_state(trial.start_state)
        log = run_episode(plant, controller, trial.target_particles, STEPS, N, seed=trial.key % 2**31)
        _close_actions(rec["actions"], log.actions)
        np.testing.assert_allclose(
            np.asarray(rec["distance_cm"]), 100 * log.distance, atol=100 * STEPS * ACTIONS_EPS * p.bounds.eps
        )


def test_each_solver_takes_the_batch_actions(setup):
    """The CPU's default, one solve per trial in turn, takes the actions of the batched solve."""
    from soijax.sim.batch import HostBatch

    d, model, ckpt, controller, cfg, full = setup
    p = preset("bag")
    chunk = [T.draw_trial(cfg.task_spec, "bag", i, cfg.seed, N) for i in (0, 1)]
    res = run_episodes(
        controller,
        HostBatch(p.loop, p.sim, 2),
        np.stack([t.target_particles for t in chunk]),
        [t.key for t in chunk],
        STEPS,
        N,
        starts=np.stack([t.start_state for t in chunk]),
        solver="each",
    )
    for j in (0, 1):
        _close_actions(res.actions[j], full.records[j]["actions"])


def test_resume_after_sigkill_gives_the_same_table(setup):
    d, model, ckpt, controller, cfg, full = setup
    out = d / "killed.jsonl"
    cmd = [sys.executable, "-m", "soijax.cli", "--quiet", "evaluate", *eval_argv(str(model), str(out), task=cfg.task)]
    # killed halfway through the append of the second chunk (header, run record, chunk 0, chunk 1):
    # trials 0 and 1 on disk, trial 2's line torn
    env = dict(
        os.environ,
        SOIJAX_JAX_CACHE=os.environ.get("SOIJAX_TEST_CACHE", "/tmp/soijax_jax_cache"),
        SOIJAX_KILL_AT="evaluate.append:4",
    )
    proc = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=600)  # hang guard
    assert proc.returncode == -signal.SIGKILL, proc.stdout.decode()[-2000:]
    killed = E.read_log(out)
    assert sorted(killed["trials"]) == [0, 1], "killed after the first chunk"
    torn = out.read_bytes()
    assert not torn.endswith(b"\n") and torn[torn.rfind(b"\n") + 1 :].startswith(b'{"kind":"trial","index":2,')
    # the line torn by the kill is ignored and ended by the next append
    resumed = E.evaluate(
        E.EvaluateConfig(**{**cfg.__dict__, "out": str(out)}),
        progress=False,
        controller=controller,
        echo=lambda *a: None,
    )
    assert resumed.ran == 1
    assert _table(resumed.records) == _table(full.records)
    timing = ("solve_ms", "scenes_per_s")  # wall times differ between runs; every other number is the same
    same = lambda s: json.dumps({k: v for k, v in s.items() if k not in timing}, sort_keys=True)  # noqa: E731
    assert same(resumed.summary) == same(full.summary)
    again = E.evaluate(
        E.EvaluateConfig(**{**cfg.__dict__, "out": str(out)}),
        progress=False,
        controller=controller,
        echo=lambda *a: None,
    )
    assert again.ran == 0 and _table(again.records) == _table(full.records)


def test_refusals(setup, tmp_path):
    d, model, ckpt, controller, cfg, full = setup
    with pytest.raises(ValueError, match="trained on bag.*not on the collar"):
        E.evaluate(
            E.EvaluateConfig(
                task="servo:SO-RO", object="collar", trials=1, model=str(model), out=str(tmp_path / "c.jsonl")
            ),
            progress=False,
        )
    other = E.EvaluateConfig(**{**cfg.__dict__, "seed": 1})
    with pytest.raises(ValueError, match="log of another run"):
        E.evaluate(other, progress=False)
    with pytest.raises(ValueError, match="EvaluateConfig.trials"):
        E.EvaluateConfig(trials=0)
    with pytest.raises(ValueError, match="unknown task"):
        E.EvaluateConfig(task="servo:XX")
    with pytest.raises(ValueError, match="unknown object"):
        E.EvaluateConfig(object="sock")
    with pytest.raises(ValueError, match="EvaluateConfig.perception"):
        E.EvaluateConfig(perception="lidar")
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"kind": "header"}\nnot json\n{"kind": "trial", "index": 0}\n')
    with pytest.raises(ValueError, match="line 2 is not JSON"):
        E.read_log(bad)


def test_summary_counts_only_successes():
    recs = [
        {
            "task": "t",
            "object": "bag",
            "success": s,
            "error_cm": e,
            "initial_cm": 8.0,
            "final_cm": e,
            "ratio": e / 8,
            "solve_ms": [10.0, 20.0],
            "batch": 2,
        }
        for s, e in [(True, 1.0), (True, 3.0), (False, 9.0)]
    ]
    s = E.summarize(recs)
    assert s["success_rate"] == pytest.approx(200 / 3) and s["mean_cm"] == 2.0 and s["std_cm"] == 1.0
    assert s["median_final_cm"] == 3.0 and s["scenes_per_s"] == pytest.approx(2e3 / 15)
    assert "2/3 succeeded (66.7 %)" in E.format_summary(s)


# a committed log of the manipulation tables (format 1, before PlannerConfig.hoist): the shipped
# small bag GNN, the CPU preset's planner, 4 trials on C MuJoCo, one solve per trial
OLD_LOG = (
    Path(__file__).resolve().parents[1] / "experiments/results/manipulation/cpu_trials4/logs/gnn/bag_servo_LO-SO.jsonl"
)
OLD_RUN = {
    "trials": 4,
    "steps": 20,
    "batch": 4,
    "solver": "each",
    "planner.horizon": 4,
    "planner.samples": 32,
    "planner.refine": 2,
    "planner.lbfgs_steps": 3,
    "planner.hoist": "false",  # the program before the hoist
}


def test_an_old_header_resumes_as_the_same_run(tmp_path, capsys):
    """`soijax evaluate` with the configuration that wrote a format-1 log resumes it (every trial
    there, nothing run or written); another seed, or the hoisted planner, is another run."""
    from soijax import cli

    log = tmp_path / "old.jsonl"
    log.write_bytes(OLD_LOG.read_bytes())
    assert E.read_log(log)["header"]["format"] == 1 and "hoist" not in E.read_log(log)["header"]["config"]["planner"]
    model = str(E.MODELS / "bag-small.msgpack")
    assert cli.main(["--quiet", "evaluate", *eval_argv(model, str(log), **OLD_RUN)]) == 0
    assert "(0 trials run now, 4 in all)" in capsys.readouterr().out
    assert log.read_bytes() == OLD_LOG.read_bytes()
    for changed in ({"seed": 1}, {"planner.hoist": "true"}, {"planner.samples": 33}):
        assert cli.main(["--quiet", "evaluate", *eval_argv(model, str(log), **{**OLD_RUN, **changed})]) == 2
        assert f"is the log of another run (it differs from this one in config.{next(iter(changed))});" in (
            capsys.readouterr().err
        )
    assert log.read_bytes() == OLD_LOG.read_bytes()


def test_run_identity_reads_both_header_formats():
    """A format-1 header (defaults left out, no planner.hoist) and the format-2 header of the same
    run are one run; JSON's lists and the writer's tuples compare equal."""
    from soijax.sim.objects import FABRIC_RANGES

    planner = dataclasses.asdict(PlannerConfig.preset("cpu"))
    ranges = dataclasses.asdict(FABRIC_RANGES)
    new = {
        "config": {"task": "servo:LO-SO", "planner": {**planner, "hoist": False}, "cost": CostConfig().to_dict()},
        "model": {"sha256": "ab", "kind": "gnn"},
    }
    new["config"].update(controller="mpc", physics="train", physics_ranges=ranges)
    old = json.loads(json.dumps(new))
    del old["config"]["controller"], old["config"]["planner"]["hoist"], old["model"]["kind"]
    assert E.run_identity(old) == E.run_identity(new)
    assert any(isinstance(v, tuple) for v in ranges.values())  # the writer's header holds tuples
    for field, value in (("hoist", True), ("samples", 33)):
        other = {**new, "config": {**new["config"], "planner": {**planner, "hoist": False, field: value}}}
        assert E.run_identity(other) != E.run_identity(old)
    assert E.run_identity({**new, "model": {"sha256": "ab", "kind": "msm"}}) != E.run_identity(old)
    del old["config"]["physics"]  # format 1 left fixed physics out
    assert E.run_identity(old)["config"]["physics"] == "fixed"
