"""Data collection: the random feasible policy and the episode dataset on disk.

One concept per module: :mod:`~soijax.data.policy` (the random feasible policy),
:mod:`~soijax.data.config` (:class:`GenerateConfig`), :mod:`~soijax.data.format` (the
files, documented there), :mod:`~soijax.data.mjx_gen` and :mod:`~soijax.data.sharded`
(episodes in JAX, on one device or several), :mod:`~soijax.data.host` (episodes in C
MuJoCo), :mod:`~soijax.data.writer` (:func:`generate`, resumable),
:mod:`~soijax.data.reader` (:func:`load_dataset`), :mod:`~soijax.data.splits`
(train / val / test by episode, and training windows).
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
