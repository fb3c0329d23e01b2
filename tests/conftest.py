"""Test-session settings: a persistent XLA cache, so each function compiles once per machine."""

import os

import pytest

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ.get("SOIJAX_JAX_CACHE", "/tmp/soijax_jax_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def generate_bag(directory, n_episodes: int, n_particles: int = 16, seed: int = 5, actions: int = 4):
    """A small dataset of the bag preset from C MuJoCo in ``directory``, for the models' fitting tests."""
    from soijax.data import GenerateConfig, generate
    from soijax.sim.objects import preset

    p = preset("bag")
    cfg = GenerateConfig(n_episodes=n_episodes, actions_per_episode=actions, batch_size=n_episodes,
                         backend="mujoco", n_particles=n_particles, seed=seed, loop=p.loop, sim=p.sim,
                         bounds=p.bounds, object="bag")
    generate(cfg, str(directory), progress=False)
    return directory


@pytest.fixture(scope="session")
def bag16_dir(tmp_path_factory):
    """6 episodes of 4 actions, 16 particles: shared by the tests that fit a model to data."""
    return generate_bag(tmp_path_factory.mktemp("bag16") / "ds", 6)


@pytest.fixture(scope="session")
def make_bag_dataset():
    """:func:`generate_bag`, for a test module that needs another size."""
    return generate_bag
