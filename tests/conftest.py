"""Shared test setup: CPU JAX, headless EGL, and JAX's persistent compilation cache.

Compiling MJX steps on two CPU cores dominates the suite's time, so compiled executables are cached
on disk (MJX_DECLUTTER_JAX_CACHE, default ~/.cache/mjx_declutter/jax) and reused across runs.
"""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402

_cache = os.environ.get(
    "MJX_DECLUTTER_JAX_CACHE", os.path.expanduser("~/.cache/mjx_declutter/jax"))
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
