"""Test-session settings: a persistent XLA cache, so each function compiles once per machine."""

import os

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ.get("SOIJAX_JAX_CACHE", "/tmp/soijax_jax_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
