"""job.py: the rules between configs, checked once for every entry point, in messages that name flags; and the
named recipes of flags. Fast: nothing is built or compiled (runner.run is replaced where a command would train)."""
import json
import os

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp
import pytest

from conftest import load_bench
from mjx_declutter import cli, job, runner, train


def _bench_error(capsys, argv) -> str:
    """bench_configs' one line for argv (push_to_success's Bench), after exit status 2."""
    with pytest.raises(SystemExit) as e:
        job.bench_configs("b", "d", load_bench("push_to_success").Bench, argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and err.startswith("b: error: "), err
    return err


def _train_error(capsys, argv) -> str:
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        train.command(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and err.startswith("mjx_declutter.train: error: "), err
    assert "Traceback" not in err
    return err


# rules that need a learner and an env only: refused alike by the train command and the benchmarks
SHARED_RULES = [
    ("--task push --batch-size 512 --buffer-size 256", "--batch-size 512 exceeds --buffer-size 256 (transitions)"),
    ("--task push --demo-envs 1", "--demo-envs 1 plays the declutter sweep: it needs --task declutter"),
    ("--task push --dagger --bc-weight 1", "--dagger plays the declutter sweep: it needs --task declutter"),
    ("--task declutter --bc-weight 1",
     "--bc-weight 1.0 reads demonstrations: it needs --demo-envs >= 1, or --demo-episodes >= 1"),
    ("--task declutter --demo-fraction 0.25", "--demo-fraction 0.25 reads demonstrations"),
]
# rules on the perception loop or the run, which only the train command has
TRAIN_RULES = [
    ("--ray-count 60 --count-source visible",
     "--count-source visible and --ray-count 60 both set the rewarded count; pick one"),
    ("--renderer mjx --impl jax", "--renderer 'mjx' needs the Warp backend (--impl warp), got --impl 'jax'"),
    ("--keep-checkpoints 0", "--keep-checkpoints must be >= 1, got 0"),
    ("--keep-policies -1", "--keep-policies must be >= 0 (0 keeps all), got -1"),
    ("--max-minutes 0", "--max-minutes must be > 0 (or none), got 0.0"),
    ("--recipe clone --demo-envs 0", "--demo-fraction 0.25 reads demonstrations"),  # the recipe's values are checked
]


@pytest.mark.parametrize("argv, message", SHARED_RULES)
def test_shared_rules_through_bench_configs_and_train(capsys, tmp_path, argv, message):
    assert message in _bench_error(capsys, argv.split())
    assert message in _train_error(capsys, [*argv.split(), "--logdir", str(tmp_path / "run")])
    assert not os.path.exists(tmp_path / "run")


@pytest.mark.parametrize("argv, message", TRAIN_RULES)
def test_train_rules(capsys, tmp_path, argv, message):
    assert message in _train_error(capsys, [*argv.split(), "--logdir", str(tmp_path / "run")])


def test_the_loop_demos_satisfy_the_cloning_rule():
    """--demo-episodes feeds cloning only while the perception loop runs; the benchmarks run none."""
    flags = {"task": "declutter", "bc_weight": 1.0, "demo_episodes": 1}
    assert job.configs(flags).train.bc_weight == 1.0
    with pytest.raises(ValueError, match="--bc-weight 1.0 reads demonstrations"):
        job.Job(job.configs(flags).env, job.configs(flags).train).validate()  # no perception loop


def test_devices_rule(capsys, tmp_path, monkeypatch):
    """num_envs and batch_size split over the devices: Job.validate(devices), bench_configs and train.command,
    which count them with jax.device_count (here pretended to be 4)."""
    flags = {"task": "push", "num_envs": 6}
    with pytest.raises(ValueError, match=r"^--num-envs 6 must be divisible by the device count 4"):
        job.configs(flags, devices=4)
    assert job.configs(flags).train.num_envs == 6  # no device count: not checked
    monkeypatch.setattr(jax, "device_count", lambda *a: 4)
    message = "--batch-size 30 must be divisible by the device count 4"
    assert message in _bench_error(capsys, ["--batch-size", "30"])
    assert message in _train_error(capsys, ["--task", "push", "--batch-size", "30", "--logdir", str(tmp_path / "r")])
    # scaling's sizes are per device (weak scaling), split by its own check: not refused here
    job.bench_configs("scaling", "d", load_bench("scaling").Scaling, ["--batch-size", "30"], sharded=False)


def test_flag_names():
    assert job.flag_names("num_envs must be > 0, got 0") == "--num-envs must be > 0, got 0"
    assert job.flag_names("task 'reach' needs n_objects == 0") == "--task 'reach' needs --n-objects == 0"
    assert job.flag_names("use --impl jax, got impl 'seed'") == "use --impl jax, got --impl 'seed'"  # values kept
    assert job.flag_names("the run's seed, not the seeded ones") == "the run's --seed, not the seeded ones"


# ------------------------------------------------------------------ recipes
def test_recipes_set_values_and_explicit_flags_win():
    configs = job.configs(cli.given(job.parser(), ["--recipe", "push"]))
    assert (configs.env.task, configs.env.preset) == ("push", "push")
    t = configs.train
    assert (t.num_envs, t.n_cycles, t.n_batches, t.target_every, t.batch_size) == (192, 10, 200, 40, 4096)
    configs = job.configs(cli.given(job.parser(), ["--recipe", "push", "--num-envs", "64", "--seed", "2"]))
    assert configs.train.num_envs == 64 and configs.train.n_batches == 200 and configs.run.logdir == "runs/push-seed2"
    clone = job.configs(cli.given(job.parser(), ["--recipe", "clone", "--demo-envs", "16"]))
    assert clone.env.preset == "multi" and clone.env.ray_count == 60 and clone.env.obs_time
    assert not clone.perception.perceive and clone.train.demo_envs == 16 and not clone.train.bc_q_filter
    tune = job.configs(cli.given(job.parser(), ["--recipe", "finetune"])).train
    assert (tune.bc_weight, tune.bc_q_filter, tune.epochs, tune.dagger) == (1.0, True, 100, True)
    first = job.configs(cli.given(job.parser(), ["--recipe", "cpu-first-look"]))
    assert (first.env.preset, first.train.num_envs, first.train.n_cycles, first.perception.perceive) == (
        "single", 16, 10, True)  # the README's job, shorter
    gpu = job.configs(cli.given(job.parser(), ["--recipe", "declutter-gpu"]))
    assert (gpu.env.preset, gpu.train.num_envs, gpu.train.n_cycles, gpu.perception.perceived_episodes) == (
        "multi", 512, 10, 2)


@pytest.mark.parametrize("name", list(job.RECIPES))
def test_a_recipe_is_the_flags_its_help_lists(name):
    """--help shows each recipe as flags; those flags parse back to exactly the recipe's values."""
    values = job.RECIPES[name].values
    flags = cli.as_flags(values)
    assert cli.given(job.parser(), flags.split()) == values
    help_text = "".join(job.parser().format_help().split())  # the lines as wrapped
    assert "".join(f"{name} {flags} (".split()) in help_text


def test_an_unknown_recipe_is_one_line(capsys):
    err = _train_error(capsys, ["--recipe", "fetch"])
    assert "argument --recipe: invalid choice: 'fetch'" in err
    with pytest.raises(ValueError, match=r"^--recipe must be one of push, clone, finetune, cpu-first-look, "
                                         r"declutter-gpu, got 'x'$"):
        job.configs({"recipe": "x"})


def _checkpoint(logdir, configs, step=3):
    """A checkpoint that holds configs alone: what --resume and --init-from read before anything is built."""
    saved = {"env": configs.env.__dict__, "train": configs.train.__dict__, "perception": configs.perception.__dict__}
    with ocp.CheckpointManager(os.path.join(logdir, "checkpoints")) as mngr:
        mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave({"x": jnp.zeros(2)}),
                                                config=ocp.args.JsonSave(json.loads(json.dumps(saved)))))


def test_a_recipe_run_resumes_and_fine_tunes_without_its_recipe(tmp_path, monkeypatch, capsys):
    """The checkpoint holds the recipe's resolved values: --resume needs no --recipe (and takes the same one),
    --recipe finetune starts a stage from a clone run, and another recipe on --resume is refused."""
    calls = []
    monkeypatch.setattr(runner, "run", lambda *args, **kw: calls.append(args) or [])
    clone_dir, tune_dir = str(tmp_path / "clone"), str(tmp_path / "tune")
    clone = job.configs(cli.given(job.parser(), ["--recipe", "clone"]))
    _checkpoint(clone_dir, clone)
    for extra in ([], ["--recipe", "clone"]):
        train.command(["--logdir", clone_dir, "--resume", "--epochs", "60", *extra])
        env_cfg, train_cfg, run_cfg = calls.pop()
        assert env_cfg == clone.env and train_cfg.epochs == 60 and train_cfg.bc_weight == 10.0 and run_cfg.resume
    train.command(["--recipe", "finetune", "--init-from", clone_dir, "--logdir", tune_dir])
    _, train_cfg, run_cfg = calls.pop()
    assert (train_cfg.bc_weight, train_cfg.bc_q_filter, train_cfg.epochs) == (1.0, True, 100)
    assert run_cfg.init_from == clone_dir
    err = _train_error(capsys, ["--logdir", clone_dir, "--resume", "--recipe", "push"])
    assert "differs from the checkpointed run's" in err and not calls


# ------------------------------------------------------------------ the fast path by default
def test_auto_picks_what_runs_here(monkeypatch):
    """--impl auto and --renderer auto (the defaults) resolve to jax and egl on this CPU when the job is built, so
    that the saved configs name what ran; several runs in one program step under JAX wherever they are (Warp's
    buffers hold one run's envs), and an explicit --impl warp is not changed."""
    from mjx_declutter import config, env as env_lib, render
    new = job.configs(cli.given(job.parser(), []))
    assert (new.env.impl, new.perception.renderer) == ("jax", "egl")
    assert env_lib.resolve_impl("auto") == "jax" and render.resolve_renderer("auto", "jax") == "egl"
    assert job.build(cli.given(job.parser(), ["--seeds", "3"])).env.impl == "jax"
    assert render.resolve_renderer("egl", "warp") == "egl" and render.resolve_renderer("mjx", "jax") == "mjx"
    monkeypatch.setattr(config, "warp_installed", lambda: True)
    assert job.build(cli.given(job.parser(), ["--seeds", "3", "--impl", "warp"])).env.impl == "warp"
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")  # a GPU with Warp: the batched ray tracer
    assert render.resolve_renderer("auto", "warp") == "mjx" and render.resolve_renderer("auto", "jax") == "egl"
    with pytest.raises(ValueError, match=r"^renderer must be one of \('auto', 'egl', 'mjx'\), got 'gl'$"):
        render.resolve_renderer("gl", "jax")


def test_the_pace_note_says_how_long_an_epoch_and_the_run_take():
    """After an epoch's first cycle: nothing when an epoch takes 5 minutes or less, else its length, the run's,
    and what shrinks it (the README's job on a 2-core CPU: about 35 s a cycle of 64 envs)."""
    cfg = job.configs(cli.given(job.parser(), [])).train  # 50 cycles + 1 test rollout an epoch, 50 epochs
    assert runner._pace(5 * 60 / 51, cfg, start=0) is None
    note = runner._pace(35.0, cfg, start=10)
    assert note.startswith("note: at this pace an epoch (50 cycles) takes about 30 min and the run's 40 epochs "
                           "about 19.8 h on this cpu;"), note
    assert "--recipe cpu-first-look" in note and "\n" not in note
