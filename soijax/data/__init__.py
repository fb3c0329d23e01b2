"""Data collection: the random feasible policy, episodes on either simulator, the dataset on disk.

:func:`generate` (resumable) writes what :class:`GenerateConfig` names in the format of
:mod:`~soijax.data.format`; :func:`load_dataset` reads it back.
"""

from soijax.data.config import GenerateConfig, config_from_dict, config_to_dict
from soijax.data.format import ARRAY_NAMES, CHUNK_PATTERN, FORMAT_NAME, FORMAT_VERSION, META_FILE, OBS_ARRAY_NAMES
from soijax.data.mjx_gen import generate_episode, make_batch_fn, rest_data
from soijax.data.policy import PolicyConfig, episode_keys, feasible_mask, random_action, sample_ball
from soijax.data.reader import Dataset, load_dataset, render_observations
from soijax.data.splits import split_episodes, windows
from soijax.data.writer import generate

__all__ = [
    "ARRAY_NAMES",
    "CHUNK_PATTERN",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "META_FILE",
    "Dataset",
    "GenerateConfig",
    "PolicyConfig",
    "config_from_dict",
    "config_to_dict",
    "episode_keys",
    "feasible_mask",
    "generate",
    "generate_episode",
    "load_dataset",
    "make_batch_fn",
    "OBS_ARRAY_NAMES",
    "render_observations",
    "random_action",
    "rest_data",
    "sample_ball",
    "split_episodes",
    "windows",
]
