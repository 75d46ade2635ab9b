"""Shared test setup: CPU JAX, headless EGL, JAX's persistent compilation cache, and load_bench.

Compiling MJX steps on two CPU cores dominates the suite's time, so compiled executables are cached
on disk (MJX_DECLUTTER_JAX_CACHE, default ~/.cache/mjx_declutter/jax) and reused across runs.
"""
import importlib.util
import os
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402

_cache = os.environ.get(
    "MJX_DECLUTTER_JAX_CACHE", os.path.expanduser("~/.cache/mjx_declutter/jax"))
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench")


def load_bench(name):
    """Import bench/<name>.py as a module (bench/ is scripts, not a package)."""
    sys.path.insert(0, BENCH)  # bench scripts import their siblings (scaling -> train_throughput, ... -> kill_resume)
    try:
        spec = importlib.util.spec_from_file_location(f"bench_{name}", os.path.join(BENCH, f"{name}.py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # dataclasses resolve their string annotations through it
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(BENCH)
