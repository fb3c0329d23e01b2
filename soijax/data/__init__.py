"""Data collection: the random feasible policy and the episode dataset on disk."""

from soijax.data.dataset import (
    ARRAY_NAMES,
    OBS_ARRAY_NAMES,
    CHUNK_PATTERN,
    FORMAT_NAME,
    FORMAT_VERSION,
    META_FILE,
    Dataset,
    GenerateConfig,
    cholesky_safe_width,
    config_from_dict,
    config_to_dict,
    episode_keys,
    generate,
    generate_episode,
    load_dataset,
    make_batch_fn,
    render_observations,
    rest_data,
    split_episodes,
)
from soijax.data.policy import PolicyConfig, feasible_mask, random_action, sample_ball

__all__ = [
    "ARRAY_NAMES", "CHUNK_PATTERN", "FORMAT_NAME", "FORMAT_VERSION", "META_FILE", "Dataset",
    "GenerateConfig", "cholesky_safe_width", "PolicyConfig", "config_from_dict", "config_to_dict", "episode_keys",
    "feasible_mask", "generate", "generate_episode", "load_dataset", "make_batch_fn",
    "OBS_ARRAY_NAMES", "render_observations",
    "random_action", "rest_data", "sample_ball", "split_episodes",
]
