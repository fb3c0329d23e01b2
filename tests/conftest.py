"""Test-session settings: a persistent XLA cache, so each function compiles once per machine."""

import os

import jax  # noqa: E402
import pytest

jax.config.update("jax_compilation_cache_dir", os.environ.get("SOIJAX_JAX_CACHE", "/tmp/soijax_jax_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def generate_bag(directory, n_episodes: int, n_particles: int = 16, seed: int = 5, actions: int = 4):
    """A small dataset of the bag preset from C MuJoCo in ``directory``, for the models' fitting tests."""
    from soijax.data import GenerateConfig, generate
    from soijax.sim.objects import preset

    p = preset("bag")
    cfg = GenerateConfig(
        n_episodes=n_episodes,
        actions_per_episode=actions,
        batch_size=n_episodes,
        backend="mujoco",
        n_particles=n_particles,
        seed=seed,
        loop=p.loop,
        sim=p.sim,
        bounds=p.bounds,
        object="bag",
    )
    generate(cfg, str(directory), progress=False)
    return directory


@pytest.fixture(scope="session")
def bag16_dir(tmp_path_factory):
    """6 episodes of 4 actions, 16 particles: shared by the tests that fit a model to data."""
    return generate_bag(tmp_path_factory.mktemp("bag16") / "ds", 6)


@pytest.fixture(scope="session")
def readme_demo(tmp_path_factory):
    """``soijax demo --strict`` exactly as the README runs it, once for the suite: (exit code,
    stdout, the figure's path, ``run_demo``'s result). tests/test_readme.py checks its numbers;
    tests/test_determinism.py compares another seed's run with it."""
    import contextlib
    import io

    from soijax import cli
    from soijax.tasks import servoing

    results, real = [], servoing.run_demo

    def capture(*args, **kwargs):
        results.append(real(*args, **kwargs))
        return results[-1]

    png, out = tmp_path_factory.mktemp("readme_demo") / "demo.png", io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out):
        mp.setattr(servoing, "run_demo", capture)
        code = cli.main(["--quiet", "demo", "--demo.out", str(png), "--strict"])
    return code, out.getvalue(), png, results[-1]


# the small evaluation the CLI tests run (tests/test_evaluate.py's planner), as `--eval.*` options;
# a value of None leaves its option out (e.g. solver=None: the device's)
EVAL_OPTIONS = {
    "task": "servo:LO-SO",
    "object": "bag",
    "trials": 3,
    "steps": 2,
    "model": None,
    "out": None,
    "batch": 2,
    "backend": "mujoco",
    "seed": None,
    "solver": "batch",
    "planner.horizon": 2,
    "planner.samples": 8,
    "planner.refine": 1,
    "planner.lbfgs_steps": 1,
}


def eval_argv(model, out, **overrides) -> list:
    """``--eval.FIELD VALUE`` for ``soijax evaluate``: :data:`EVAL_OPTIONS` with ``model``, ``out``
    and ``overrides`` (``**{"planner.hoist": "false"}`` for a dotted one; new ones go last)."""
    options = {**EVAL_OPTIONS, "model": model, "out": out, **overrides}
    return [s for k, v in options.items() if v is not None for s in (f"--eval.{k}", str(v))]


@pytest.fixture(scope="session")
def make_bag_dataset():
    """:func:`generate_bag`, for a test module that needs another size."""
    return generate_bag


# The slow part of the suite (over about 10 s a test or a module's shared set-up on two CPU
# cores, measured by .ci/run's --durations): `pytest -m "not slow"` leaves it out for a
# quick check. One list, so the marker is set in one place.
SLOW_MODULES = {
    "test_batch_plant",
    "test_closed_loop",
    "test_determinism",
    "test_distributed",
    "test_evaluate",
    "test_faults",
    "test_fem",
    "test_gdoom",
    "test_interface",
    "test_manipulation_tables",
    "test_msm",
    "test_sim",
    "test_soak",
    "test_train_resume",
    "test_data",
    "test_linesearch",
    "test_planner",
    "test_viewer",
}
SLOW_TESTS = {
    "test_demo_runs_an_objects_task_with_its_shipped_model",
    "test_step_ball_sampling_keeps_the_policy_and_planner_streams",
    "test_train_writes_checkpoint_and_curve",
    "test_step_frames_ends_where_step_does",
    "test_the_default_demo_prints_the_readmes_numbers",
}


# Cheap tests of slow modules (no shared set-up, well under a second): the quick check keeps
# them, so it touches every module it can.
QUICK_IN_SLOW_MODULES = {
    "test_batch_plant::test_make_batch",
    "test_closed_loop::test_the_planning_cost_is_the_one_cost_definition",
    "test_data::test_split_episodes",
    "test_distributed::test_one_device_mesh_and_helpers",
    "test_distributed::test_bad_device_counts",
    "test_evaluate::test_summary_counts_only_successes",
    "test_faults::test_observation_check_validates",
    "test_fem::test_is_a_planning_model_and_validates",
    "test_gdoom::test_is_a_planning_model_and_validates",
    "test_interface::test_fit_config_validates",
    "test_interface::test_models_satisfy_the_protocol",
    "test_linesearch::test_parallel_search_refuses_bad_settings",
    "test_msm::test_config_names_the_bad_field",
    "test_planner::test_invalid_planner_config_raises",
    "test_soak::test_statistics_against_numpy",
    "test_viewer::test_episode_round_trip_is_exact_and_plain_numpy",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.module.__name__.rpartition(".")[2]
        slow_module = module in SLOW_MODULES and f"{module}::{item.originalname}" not in QUICK_IN_SLOW_MODULES
        if slow_module or item.originalname in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)
