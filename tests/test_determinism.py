"""The same command with the same seed takes the same actions, bit for bit, on the CPU.

`soijax demo` and `soijax evaluate` are run twice each through the command line's own
entry point (``soijax.cli.main``, the code path of the ``soijax`` command); each run
builds its controller anew, so its solve is traced and compiled (or loaded from the
compile cache) again. What is compared: the demo's executed actions, planner costs and
distances (captured from ``run_demo``'s result), and evaluate's trial records (every
field but the wall times, and ``actions_sha256``, the float32 actions' bytes).
"""

import json

import jax
import numpy as np
import pytest
from conftest import eval_argv

from soijax import cli
from soijax.costs import CostConfig
from soijax.models import GNN, ModelConfig, save_model
from soijax.models.gnn import init_params
from soijax.scene import SceneSpec
from soijax.sim.objects import preset
from soijax.tasks import evaluation as E
from soijax.tasks import servoing


def _demo(tmp_path, monkeypatch, name, seed=3, steps=4):
    results = []
    real = servoing.run_demo

    def capture(*args, **kwargs):
        results.append(real(*args, **kwargs))
        return results[-1]

    monkeypatch.setattr(servoing, "run_demo", capture)
    # the default planner (its compile is cached by the other demo tests); only fewer steps
    assert (
        cli.main(
            [
                "--quiet",
                "demo",
                "--demo.steps",
                str(steps),
                "--demo.backend",
                "mujoco",
                "--demo.seed",
                str(seed),
                "--demo.out",
                str(tmp_path / f"{name}.png"),
            ]
        )
        == 0
    )
    return results[-1].log


def test_demo_twice_takes_the_same_actions_bit_for_bit(tmp_path, monkeypatch, capsys, readme_demo):
    a = _demo(tmp_path, monkeypatch, "a")
    b = _demo(tmp_path, monkeypatch, "b")
    assert a.actions.shape == (4, 8) and np.abs(a.actions).sum() > 0
    for field in ("actions", "plan_cost", "distance", "particles", "grippers", "observed"):
        x, y = np.asarray(getattr(a, field)), np.asarray(getattr(b, field))
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), field
    # another seed plans otherwise, so the check can fail: the README's demo (conftest.py's
    # readme_demo, run once for the suite) starts from the same rest pose towards the same
    # target, with seed 0
    c = readme_demo[3].log
    assert c.actions[0].tobytes() != a.actions[0].tobytes()


N = 16


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    """tests/test_evaluate.py's model: an untrained small GNN on the bag (its compile is cached)."""
    path = tmp_path_factory.mktemp("determinism") / "bag.msgpack"
    p = preset("bag")
    mcfg = ModelConfig(hidden=16, propagation_steps=1)
    scene = SceneSpec(loop=p.loop, sim=p.sim, bounds=p.bounds, n_particles=N, object="bag")
    save_model(
        path,
        GNN(mcfg, N),
        init_params(mcfg, jax.random.PRNGKey(0), N),
        scene=scene,
        cost=CostConfig(sinkhorn_iterations=5),
    )
    return path


def _evaluate(model, out, seed=0):
    # the CPU's default solver ("each": one solve per trial in turn), tests/test_evaluate.py's planner
    assert cli.main(["--quiet", "evaluate", *eval_argv(str(model), str(out), seed=seed, solver=None)]) == 0
    log = E.read_log(out)
    return [log["trials"][i] for i in sorted(log["trials"])]


def test_evaluate_twice_gives_the_same_records(model, tmp_path, capsys):
    a = _evaluate(model, tmp_path / "a.jsonl")
    b = _evaluate(model, tmp_path / "b.jsonl")
    assert len(a) == 3 and all(len(r["actions_sha256"]) == 64 for r in a)

    def strip(recs):
        return [json.dumps({k: v for k, v in r.items() if k != "solve_ms"}, sort_keys=True) for r in recs]

    assert strip(a) == strip(b)
    assert len({r["actions_sha256"] for r in a}) == 3  # three trials, three different action sequences
