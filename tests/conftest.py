"""CPU-only test settings: a persistent compilation cache, so each program compiles once, and
absl (orbax's logger) at errors only, so a passing run prints only pytest's own lines."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
from absl import logging  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ.get("JAX_COMPILATION_CACHE_DIR", ".cache/jax"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
logging.set_verbosity(logging.ERROR)
