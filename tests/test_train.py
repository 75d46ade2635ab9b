"""The train command: generated CLI, one-line user errors, logs, checkpoints, resume, and end-to-end reach on the
real DeclutterEnv.

The end-to-end runs share one compiled epoch: they use the same configuration, so that after the first
compile the others hit JAX's persistent compilation cache (tests/conftest.py) and only re-trace.
"""
import dataclasses
import json
import os
import subprocess
import sys

import jax.numpy as jnp
import orbax.checkpoint as ocp
import pytest

from mjx_declutter import checkpoint, cli, job, train
from mjx_declutter.config import EnvConfig
from mjx_declutter.ddpg_her import TrainConfig
from mjx_declutter.perception import PerceptionConfig

# Small enough for two CPU cores: one env (batched MJX steps are slow on CPU), 25-step episodes, 20 training
# and 10 test episodes per epoch. Measured on CPU: test success 0.9-1.0 from about 1000 training env steps.
REACH_CYCLES, REACH_T = 20, 25
REACH = (f"--task reach --episode-length {REACH_T} --num-envs 1 --n-cycles {REACH_CYCLES} --n-batches 40 "
         "--n-test 10 --keep-checkpoints 2 --no-progress").split()
REACH_EPOCHS = 4
TIMING = ("env_steps_per_s", "updates_per_s", "epoch_s", "compile_s")


def _exit_2(capsys, argv):
    capsys.readouterr()  # drop what earlier runs in the same test printed (compile status lines)
    with pytest.raises(SystemExit) as e:
        train.main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert err.count("\n") == 1 and err.startswith("mjx_declutter.train: error: "), err
    assert "Traceback" not in err
    return err


# ------------------------------------------------------------------ CLI (no env is built)
def test_every_field_is_a_flag_once():
    text = job.parser().format_help()
    for cls in (EnvConfig, TrainConfig, PerceptionConfig, job.RunConfig):
        for f in dataclasses.fields(cls):
            flag = "--" + f.name.replace("_", "-")
            assert f" {flag} " in text.replace("\n", " ") or f"{flag}," in text or f"[{flag}" in text, flag
    for flag in ("--task", "--preset", "--epochs", "--seed", "--reward", "--obs-goal", "--her", "--replay-k",
                 "--noise", "--num-envs", "--logdir", "--resume"):
        assert flag in text
    assert "target ← polyak·target" in text           # the field's help metadata is the help text
    assert "preset to start from" in text              # the command's own help for --preset
    assert "{future,episode,random,final}" in text     # Literal fields become choices


def test_duplicate_field_names_are_refused():
    @dataclasses.dataclass(frozen=True)
    class Other:
        seed: int = 1  # clashes with TrainConfig.seed
    with pytest.raises(TypeError, match="declared once"):
        cli.build_parser("p", "", [("a", TrainConfig), ("b", Other)])


def test_configs_from_flags():
    configs = job.configs(cli.given(job.parser(), []))
    env_cfg, train_cfg, run_cfg = configs.env, configs.train, configs.run
    assert (env_cfg.task, env_cfg.preset) == ("declutter", job.DEFAULT_PRESET) and train_cfg == TrainConfig()
    assert run_cfg.logdir == "runs/declutter-seed0"
    flags = cli.given(job.parser(), "--task reach --seed 3 --gamma none --noise noisy-factorised "
                                    "--noisy-critic --her final --replay-k 2".split())
    configs = job.configs(flags)
    env_cfg, train_cfg, run_cfg = configs.env, configs.train, configs.run
    assert env_cfg.task == "reach" and env_cfg.n_objects == 0 and run_cfg.logdir == "runs/reach-seed3"
    assert train_cfg.gamma is None and train_cfg.noisy_critic and train_cfg.her == "final"
    assert train_cfg.replay_k == 2
    flags = cli.given(job.parser(), "--preset single --reward exp3 --obs-goal 2 --shapes box sphere".split())
    env_cfg = job.configs(flags).env
    assert (env_cfg.task, env_cfg.reward, env_cfg.obs_goal, env_cfg.shapes) == ("declutter", "exp3", 2,
                                                                                ("box", "sphere"))
    assert job.configs(cli.given(job.parser(), ["--task", "declutter"])).env.preset == "single"


@pytest.mark.parametrize("argv,message", [
    ("--num-envs abc", "invalid int value"),
    ("--bogus 1", "unrecognized arguments"),
    ("--noise loud", "invalid choice"),
    ("--her past", "invalid choice"),
    ("--reward exp9", "invalid choice"),
    ("--obs-goal 4", "invalid choice"),
    ("--num-envs 0", "--num-envs must be > 0"),
    ("--polyak 1.5", "--polyak"),
    ("--task reach --n-objects 2", "--n-objects == 0"),
    ("--noisy-critic", "--noisy-critic needs --noise noisy-independent"),
    ("--keep-checkpoints 0", "--keep-checkpoints"),
    ("--max-minutes 0", "--max-minutes must be > 0"),
])
def test_user_errors_are_one_line_exit_2(capsys, argv, message):
    assert message in _exit_2(capsys, argv.split())


def test_user_error_in_a_subprocess_has_no_traceback(tmp_path):
    out = subprocess.run([sys.executable, "-m", "mjx_declutter.train", "--her", "sideways"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": os.path.dirname(os.path.dirname(__file__))})
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith("mjx_declutter.train: error: argument --her")


def test_refuses_to_overwrite_and_to_resume_nothing(tmp_path, capsys):
    logdir = str(tmp_path / "run")
    assert "no checkpoint" in _exit_2(capsys, ["--logdir", logdir, "--resume"])
    with ocp.CheckpointManager(os.path.join(logdir, "checkpoints")) as mngr:
        mngr.save(7, args=ocp.args.Composite(state=ocp.args.StandardSave({"x": jnp.zeros(2)})))
    err = _exit_2(capsys, ["--logdir", logdir])
    assert "already holds checkpoints (latest epoch 7)" in err and "--resume" in err


# ------------------------------------------------------------------ end to end on the real env
@pytest.fixture(scope="module")
def reach_run(tmp_path_factory):
    logdir = str(tmp_path_factory.mktemp("reach"))
    records = train.command([*REACH, "--epochs", str(REACH_EPOCHS), "--logdir", logdir])
    return logdir, records


@pytest.mark.slow
def test_reach_reaches_095(reach_run):
    _, records = reach_run
    assert len(records) == REACH_EPOCHS
    assert records[0]["train/success_rate"] < 0.5  # exploring from scratch rarely succeeds: not trivial
    assert max(r["success_rate"] for r in records) >= 0.95, [r["success_rate"] for r in records]


@pytest.mark.slow
def test_logs_and_checkpoints(reach_run):
    logdir, records = reach_run
    with open(os.path.join(logdir, "metrics.jsonl")) as f:
        lines = [json.loads(line) for line in f]
    assert lines == records
    for key in ("epoch", "env_steps", "success_rate", "return", "q_mean", "actor_loss", "critic_loss",
                "env_steps_per_s", "updates_per_s", "train/env/is_success", "train/success_rate",
                "test/env/is_success", "test/blowup_rate"):
        assert key in lines[-1], key
    assert [r["epoch"] for r in lines] == list(range(1, REACH_EPOCHS + 1))
    assert all(r["test/env/is_success"] <= 1.0 and r["train/blowup_rate"] == 0.0 for r in lines)
    assert lines[-1]["env_steps"] == REACH_EPOCHS * REACH_CYCLES * 1 * REACH_T
    assert any(name.startswith("events.out.tfevents") for name in os.listdir(os.path.join(logdir, "tb")))
    assert checkpoint.latest_epoch(logdir) == REACH_EPOCHS
    steps = sorted(int(d) for d in os.listdir(os.path.join(logdir, "checkpoints")) if d.isdigit())
    assert steps == [REACH_EPOCHS - 1, REACH_EPOCHS]  # --keep-checkpoints 2: older ones are deleted
    env_cfg, train_cfg = checkpoint.saved_configs(logdir)
    assert env_cfg.task == "reach" and env_cfg.episode_length == REACH_T and train_cfg.n_test == 10


@pytest.mark.slow
def test_resume_reproduces_the_next_epoch(reach_run, tmp_path, capsys):
    _, reference = reach_run
    logdir = str(tmp_path / "resumed")
    # --max-minutes stops after the first epoch of two (any epoch outlasts a microsecond); --resume goes on
    first = train.command([*REACH, "--epochs", "2", "--max-minutes", "1e-8", "--logdir", logdir])
    assert len(first) == 1 and checkpoint.latest_epoch(logdir) == 1
    # a flag that would change the run is refused on --resume
    assert "differs from the checkpointed run" in _exit_2(capsys, ["--logdir", logdir, "--resume", "--seed", "5"])
    second = train.command(["--logdir", logdir, "--resume", "--epochs", "2", "--no-progress"])
    strip = lambda r: {k: v for k, v in r.items() if k not in TIMING}
    assert strip(first[0]) == strip(reference[0])
    assert len(second) == 1 and strip(second[0]) == strip(reference[1])


def test_warp_iteration_limits_are_one_line_for_the_run(capsys):
    """The env counts Warp's solver and line-search limits per step; the run reports their share once, at its end,
    and says nothing where none was hit (the JAX backend's are always 0)."""
    from mjx_declutter import runner
    runner._iteration_limits([{"epoch": 1, "train/env/solver_limit": 0.0, "train/env/ls_limit": 0.0}])
    assert capsys.readouterr().err == ""
    runner._iteration_limits([{"epoch": 2, "train/env/solver_limit": 0.1, "train/env/ls_limit": 0.0},
                              {"epoch": 3, "train/env/solver_limit": 0.3, "train/env/ls_limit": 0.02}])
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "20.00% of training env steps" in err and "line search in 1.00%" in err
    assert "(epochs 2-3;" in err
