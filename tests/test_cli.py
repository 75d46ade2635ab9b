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
