"""XLA settings that must be in place before JAX starts its CPU backend.

XLA's CPU runtime can wedge for good (every thread asleep, the result never
ready) on the vmapped while-loops that MJX and the planner compile into: seen here
on 2-core machines with jax 0.10, and reported upstream for vmap graphs. Running
Eigen single-threaded inside an op avoids it (XLA still runs independent ops in
parallel); set ``SOIJAX_KEEP_XLA_FLAGS=1`` to leave XLA_FLAGS alone.
"""

import os

_FLAGS = ("--xla_cpu_multi_thread_eigen=false",)


def configure() -> None:
    if os.environ.get("SOIJAX_KEEP_XLA_FLAGS"):
        return
    flags = os.environ.get("XLA_FLAGS", "")
    for f in _FLAGS:
        name = f.split("=")[0]
        if name not in flags:
            flags = f"{flags} {f}".strip()
    os.environ["XLA_FLAGS"] = flags
