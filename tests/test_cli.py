"""The generated CLI's help text comes from each field's metadata (config.option), never from the source layout."""
import dataclasses

import pytest

from conftest import load_bench
from mjx_declutter import cli
from mjx_declutter.config import EnvConfig, option
from mjx_declutter.ddpg_her import TrainConfig
from mjx_declutter.perception import PerceptionConfig


def _config_classes():
    from mjx_declutter import job
    benches = [load_bench("push_to_success").Bench, load_bench("train_throughput").Bench,
               load_bench("scaling").Scaling]
    return [EnvConfig, TrainConfig, PerceptionConfig, job.RunConfig, *benches]


def test_every_config_field_has_help_metadata():
    for cls in _config_classes():
        for f in dataclasses.fields(cls):
            assert isinstance(f.metadata.get("help"), str) and f.metadata["help"].strip(), (cls.__name__, f.name)


def test_help_comes_from_the_metadata():
    """A copy of TrainConfig whose replay_k says something else: --help says that, whatever the source says."""
    fields = [(f.name, f.type, option(f.default, "NEW HELP for replay_k") if f.name == "replay_k" else f)
              for f in dataclasses.fields(TrainConfig)]
    Copy = dataclasses.make_dataclass("Copy", fields, frozen=True, namespace={"__module__": TrainConfig.__module__})
    text = " ".join(cli.build_parser("p", "", [("learner", Copy)]).format_help().split())
    assert "--replay-k REPLAY_K NEW HELP for replay_k (default: 4)" in text
    original = " ".join(cli.build_parser("p", "", [("learner", TrainConfig)]).format_help().split())
    assert "NEW HELP" not in original and "relabelled : original goals" in original


def test_a_field_without_help_is_refused():
    @dataclasses.dataclass(frozen=True)
    class Bare:
        documented: int = option(1, "has help")
        bare: int = 2  # a comment is not help
    with pytest.raises(TypeError, match="field 'bare' of Bare has no help"):
        cli.build_parser("p", "", [("bare", Bare)])


@pytest.mark.parametrize("setting", ["folder", "off", "jax's own"])
def test_commands_cache_their_compiles_on_disk(tmp_path, setting):
    """cli.compile_cache (train's and play's main): MJX_DECLUTTER_JAX_CACHE names the folder that a fresh process's
    compiles land in; `off` writes none; JAX_COMPILATION_CACHE_DIR, where given, is the one used."""
    import os
    import subprocess
    import sys
    ours, jaxs = tmp_path / "ours", tmp_path / "jaxs"
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION")}
    env[cli.CACHE_ENV] = "off" if setting == "off" else str(ours)
    if setting == "jax's own":
        env["JAX_COMPILATION_CACHE_DIR"] = str(jaxs)
    code = ("import jax, jax.numpy as jnp; from mjx_declutter import cli; print(cli.compile_cache(0));"
            "jax.config.update('jax_persistent_cache_min_entry_size_bytes', 0);"
            "jax.jit(lambda x: jnp.sin(x) @ x.T)(jnp.ones((8, 8))).block_until_ready()")
    out = subprocess.run([sys.executable, "-c", code], env={**env, "JAX_PLATFORMS": "cpu"}, capture_output=True,
                         text=True, check=True).stdout.strip()
    want = {"folder": ours, "off": None, "jax's own": jaxs}[setting]
    assert out == str(want)
    assert (ours.is_dir() and any(ours.iterdir())) == (setting == "folder")
    assert (jaxs.is_dir() and any(jaxs.iterdir())) == (setting == "jax's own")
