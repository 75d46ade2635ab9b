"""Shared test setup: CPU JAX, headless EGL, JAX's persistent compilation cache, and load_bench.

Compiling MJX steps on two CPU cores dominates the suite's time, so compiled executables are cached
on disk (MJX_DECLUTTER_JAX_CACHE, default ~/.cache/mjx_declutter/jax) and reused across runs.
"""
import gc
import importlib.util
import os
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import pytest  # noqa: E402

from mjx_declutter import cli  # noqa: E402

cli.compile_cache(min_compile_secs=0.5)  # the commands' cache (MJX_DECLUTTER_JAX_CACHE), kept for shorter compiles
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture(autouse=True, scope="module")
def _free_compiled(request):
    """Each module's compiled programs are freed when it ends (the disk cache still serves them). A worker runs
    many modules, and JAX keeps each executable while its jitted function lives (module fixtures' envs and
    trainers are gone, the caches are not). MJX_DECLUTTER_RSS_LOG=FILE appends each module's resident
    memory before and after the release."""
    yield
    before = _rss_gb()
    jax.clear_caches()
    gc.collect()
    log = os.environ.get("MJX_DECLUTTER_RSS_LOG")
    if log:
        with open(log, "a") as f:
            f.write(f"{os.environ.get('PYTEST_XDIST_WORKER', 'main')} {request.module.__name__} "
                    f"{before:.2f} {_rss_gb():.2f}\n")


def _rss_gb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**30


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
