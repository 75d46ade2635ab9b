"""One training job's configuration: the train command's four config dataclasses, the rules between them, and the
named recipes of flags.

    job = configs(cli.given(parser(), argv))  # a Job: env, train, perception and run configs, checked together

Each config checks its own fields (``validate()``); `Job.validate` runs those and adds the rules that span
configs (and the device count), so that every entry point that builds configs from flags (the train command,
the learner benchmarks' `bench_configs`, bench/long_run.py, the experiment scripts, which run the train
command, and play's baselines) refuses the same inputs with the same one line. On that path a message names the
flags the user typed (``--num-envs``), not the fields (``num_envs``): `named_flags`. The checks that read the
filesystem or a checkpoint (--logdir, --resume, --init-from) stay in train.command.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import re
import textwrap
from typing import NamedTuple, Optional

import jax

from mjx_declutter import cli, config, env as env_lib, render, replay, sharding, variants
from mjx_declutter.config import EnvConfig, option
from mjx_declutter.ddpg_her import TrainConfig
from mjx_declutter.perception import PerceptionConfig, check_count_source

PROG = "mjx_declutter.train"
DESCRIPTION = "The ``train`` command: DDPG + HER (+ NoisyNet) on a DeclutterEnv task (thesis Algorithm 3, §7.1)."
DEFAULT_PRESET = "single"  # the preset (task declutter) trained when neither --preset nor --task is given
ENV_CHOICES = {"task": config.TASKS, "preset": config.PRESETS, "reward": config.REWARDS,
               "obs_goal": (1, 2, 3), "impl": config.IMPLS,
               "goal_side": config.GOAL_SIDES, "shapes": config.SHAPES, "randomize": config.RANDOMIZE}


class Recipe(NamedTuple):
    """Tuned flags under one name: field values that ``--recipe`` applies under the explicit flags."""
    note: str  # what it is for and where its numbers come from
    values: dict


_CLONE = dict(preset="multi", ray_count=60, reward="exp1", obs_time=True, perceive=False, demo_envs=8,
              bc_weight=10.0, action_l2=0.0, bc_q_filter=False, demo_fraction=0.25, dagger=True)
RECIPES = {
    # README "Using it"; bench/RESULTS.md "Push to 0.9 on the H100" (the reference's epoch in GPU units,
    # docs/design.md "The learner's cadence")
    "push": Recipe("FetchPush semantics: 0.93 success in 1.25M env steps on one H100, bench/RESULTS.md",
                   dict(task="push", num_envs=192, n_cycles=10, n_batches=200, target_every=40, batch_size=4096)),
    # README "Using it": clone the scripted sweep with DAgger labels on ray-cast counts (docs/perception.md)
    "clone": Recipe("clone the scripted sweep with DAgger labels, on ray-cast counts: docs/perception.md", _CLONE),
    # README "Using it": the fine-tuning stage of a clone run, with --init-from it
    "finetune": Recipe("with --init-from a clone run: its fine-tuning stage, Q-filter back on, weight 1",
                       {**_CLONE, "bc_weight": 1.0, "bc_q_filter": True, "epochs": 100}),
    # README "Set-up": the README's job (single, HED perception each epoch) cut to a short first epoch on a 2-core
    # CPU, where the default epoch (64 envs x 50 cycles) takes about half an hour; docs/usage.md "On a CPU"
    "cpu-first-look": Recipe("the README's job with 16 envs x 10 cycles an epoch: a first epoch in minutes on 2 "
                             "CPU cores (docs/usage.md)", dict(num_envs=16, n_cycles=10, epochs=10)),
    # bench/gpu/declutter_gpu.sh, bench/RESULTS.md "GPU run": 512 envs x 10 cycles = 256k env steps and 400
    # updates an epoch, then the perception loop's 2 measured episodes per env slot
    "declutter-gpu": Recipe("bench/gpu/declutter_gpu.sh's epoch on one GPU: 256k env steps, 400 updates",
                            dict(preset="multi", impl="jax", num_envs=512, n_cycles=10, perceived_episodes=2)),
}


def recipes_help() -> str:
    """The recipes as --help lists them, below the flags: each one's flags, then what it is for."""
    lines = ["recipes (--recipe NAME: these flags, under the explicit ones; job.RECIPES):"]
    for name, r in RECIPES.items():
        each = [cli.as_flags({k: v}).replace(" ", "\0") for k, v in r.values.items()]  # a flag and its value
        flags = [line.replace("\0", " ") for line in textwrap.wrap(" ".join(each), 96, break_on_hyphens=False)]
        lines += [f"  {name:<15} {flags[0]}", *(" " * 18 + f for f in flags[1:]), " " * 18 + f"({r.note})"]
    return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Where a run writes and how it reports."""
    recipe: Optional[str] = option(None, "a named set of flags (the recipes below), applied under the "
                                         "explicit flags, which win")
    logdir: str = option("runs/{task}-seed{seed}", "output directory ({task} and {seed} are filled in)")
    resume: bool = option(False, "continue from the latest checkpoint in logdir, with identical behaviour")
    keep_checkpoints: int = option(3, "checkpoints kept in logdir/checkpoints (one per epoch)")
    keep_policies: int = option(0, "policies kept in logdir/policy, one per epoch (0: all; 0.6 "
                                "MB each on multi), so any epoch's policy can be evaluated "
                                "later (--epoch of play, objects_revealed.py and clone_gap.py)")
    progress: bool = option(True, "show a progress bar over epochs")
    max_minutes: Optional[float] = option(None, "stop after the epoch ending past this wall-clock (compile excluded)")
    cycles_per_call: int = option(1, "cycles per compiled call, rounded down to a divisor of --n-cycles + "
                                     "--n-test; Ctrl-C and SIGTERM are honoured between calls (more: fewer "
                                     "dispatches, a later stop)")
    seeds: int = option(1, "independent learners trained in one compiled program, of seeds --seed .. --seed + "
                           "K − 1, each in LOGDIR/seed<N> with its own metrics.jsonl, TensorBoard and "
                           "checkpoints (a one-run logdir each)")
    init_from: Optional[str] = option(None, "a fine-tuning stage: start this new logdir from the latest "
                                      "checkpoint of that run (networks, optimisers, normaliser, "
                                      "replay, counters; with --seeds K, run i from that program's "
                                      "seed<N> of the same seed); of the learner flags only --bc-*, "
                                      "--demo-*, --action-l2, --noise-eps and --random-eps may differ")
    compile_only: bool = option(False, "compile the training epoch into JAX's persistent cache and exit, writing "
                                "no logdir: a later run of these flags, or a fine-tuning stage of them "
                                "(--init-from), starts from the cache (the epoch-end perception loop "
                                "compiles at its first call)")
    vary: Optional[str] = option(None, "FIELD=V1,V2,...: one program trains --seeds learners of each value of "
                                 f"one field ({', '.join(variants.FIELDS)}; those change no shape), each "
                                 "value's runs in LOGDIR/<value>/seed<N>")

    def validate(self) -> "RunConfig":
        """Raise ValueError with a one-line message for values the run cannot use. Returns self."""
        config.check_finite(self)
        if self.keep_checkpoints < 1:
            raise ValueError(f"keep_checkpoints must be >= 1, got {self.keep_checkpoints}")
        if self.seeds < 1:
            raise ValueError(f"seeds must be >= 1, got {self.seeds}")
        if self.vary is not None:
            variants.parse(self.vary, VARY_CHOICES)
            if self.init_from:
                raise ValueError("--vary starts new runs: --init-from takes one run's checkpoint")
        if self.compile_only and (self.resume or self.init_from):
            raise ValueError(f"--compile-only compiles a new run's program: drop "
                             f"{'--resume' if self.resume else '--init-from'} (a fine-tuning stage compiles the "
                             "program of its flags alone)")
        if self.cycles_per_call < 1:
            raise ValueError(f"cycles_per_call must be >= 1, got {self.cycles_per_call}")
        if self.keep_policies < 0:
            raise ValueError(f"keep_policies must be >= 0 (0 keeps all), got {self.keep_policies}")
        if self.max_minutes is not None and not self.max_minutes > 0:
            raise ValueError(f"max_minutes must be > 0 (or none), got {self.max_minutes}")
        return self


VARY_CHOICES = {"her": replay.STRATEGIES, "reward": config.REWARDS}  # --vary's fields with named values


class Program(NamedTuple):
    """The runs of one training program: ``seeds`` learners of each value of --vary (of the one config without),
    variant by variant. Run i's configs are ``env[i]`` and ``train[i]`` (its seed included)."""
    labels: tuple  # each value's name, its runs' folder under the logdir; () without --vary
    env: tuple
    train: tuple
    seeds: int

    @property
    def runs(self) -> int:
        return len(self.train)

    @property
    def varied(self) -> tuple[tuple, tuple]:
        """(env, train) configs of each run where --vary sets them, else ((), ()): make_env's, make_train's and
        PerceptionLoop's ``run_cfgs``, which a one-value program leaves out so that it compiles as before."""
        return (self.env, self.train) if self.labels else ((), ())


def labels(run_cfg) -> tuple:
    """The name of each --vary value (its runs' folder under the logdir); () without --vary."""
    vary = getattr(run_cfg, "vary", None)
    return () if vary is None else _labels(variants.parse(vary, VARY_CHOICES)[1])


def _labels(values: tuple) -> tuple:
    return tuple(map(variants.label, values))


def program(env_cfg: EnvConfig, train_cfg: TrainConfig, run_cfg) -> Program:
    """The runs that ``run_cfg``'s --seeds and --vary ask of one program (None: one run); ValueError with one
    line for a --vary value that its config refuses."""
    seeds = getattr(run_cfg, "seeds", 1)
    vary = getattr(run_cfg, "vary", None)
    field, values = (None, (None,)) if vary is None else variants.parse(vary, VARY_CHOICES)
    envs, trains = [], []
    for value in values:
        env_v, train_v = env_cfg, train_cfg
        if field in variants.ENV_FIELDS:
            env_v = dataclasses.replace(env_cfg, **{field: value}).validate()
        elif field is not None:
            train_v = dataclasses.replace(train_cfg, **{field: value}).validate()
        envs += [env_v] * seeds
        trains += [dataclasses.replace(train_v, seed=train_cfg.seed + s) for s in range(seeds)]
    variants.check(envs)
    return Program(() if field is None else _labels(values), tuple(envs), tuple(trains), seeds)


CONFIGS = (EnvConfig, TrainConfig, PerceptionConfig, RunConfig)
_FIELDS = sorted({f.name for cls in CONFIGS for f in dataclasses.fields(cls)}, key=len, reverse=True)
# a field name as a whole word (not part of a flag or a name), or a quoted value, which is left alone
_NAMES = re.compile(r"'[^'\s]*'|(?<![\w-])(" + "|".join(_FIELDS) + r")(?![\w-])")


def flag_names(message: str) -> str:
    """``message`` with every config field's name written as the flag that sets it: num_envs -> --num-envs."""
    return _NAMES.sub(lambda m: cli.flag(m[1]) if m[1] else m[0], message)


@contextlib.contextmanager
def named_flags():
    """Re-raise a ValueError from the configs' checks with `flag_names` applied to its message."""
    try:
        yield
    except ValueError as e:
        raise ValueError(flag_names(str(e))) from None


@dataclasses.dataclass(frozen=True)
class Job:
    """The configs of one training job. ``perception`` None: no perception loop runs (the learner benchmarks);
    ``run`` None: nothing is written (bench_configs)."""
    env: EnvConfig
    train: TrainConfig
    perception: Optional[PerceptionConfig] = None
    run: Optional[RunConfig] = None

    @property
    def perceives(self) -> bool:
        """Whether the perception loop runs at every epoch end."""
        return self.env.task == "declutter" and self.perception is not None and self.perception.perceive

    def validate(self, devices: Optional[int] = None) -> "Job":
        """Each config's own checks, then the rules between them; with ``devices``, also that num_envs and
        batch_size split over that many devices. Raises ValueError with one line that names flags. Returns self."""
        env, train, perception = self.env, self.train, self.perception
        with named_flags():
            for cfg in (env, train, perception, self.run):
                if cfg is not None:
                    cfg.validate()
            program(env, train, self.run)  # each --vary value's configs
            if devices is not None:
                sharding.check_divisible(train.num_envs, train.batch_size, devices)
                if self.perceives and perception.count_every == "episode" and devices > 1:
                    raise ValueError(f"--count-every episode measures on one device for now, not {devices}")
            if env.task == "declutter" and perception is not None:
                check_count_source(env, perception)
            if train.plays_demo and env.task != "declutter":
                flag = "--dagger" if train.dagger else f"--demo-envs {train.demo_envs}"
                raise ValueError(f"{flag} plays the declutter sweep: it needs --task declutter")
            loop_demos = self.perceives and perception.demo_episodes > 0
            clones = train.bc_weight > 0 and not train.dagger  # DAgger labels every transition: no demos needed
            if (train.demo_fraction > 0 or clones) and not (loop_demos or train.demo_envs):
                flag = f"--bc-weight {train.bc_weight}" if clones else f"--demo-fraction {train.demo_fraction}"
                raise ValueError(f"{flag} reads demonstrations: it needs --demo-envs >= 1, or --demo-episodes >= 1 "
                                 "(task declutter, perception on)")
            impl = env_lib.resolve_impl(env.impl)
            if self.perceives and render.resolve_renderer(perception.renderer, impl) == "mjx":
                render.check_mjx_renderer(impl)
        return self


def parser() -> cli.ArgumentParser:
    """The train command's CLI, generated from EnvConfig, TrainConfig, PerceptionConfig and RunConfig; the
    recipes close its --help."""
    p = cli.build_parser(PROG, DESCRIPTION, [
        ("environment (EnvConfig; --preset first, the other flags override it)", EnvConfig, ENV_CHOICES,
         {"task": f"the preset's ({DEFAULT_PRESET})",
          "preset": f"--task if it names a preset, 'single' for declutter, else {DEFAULT_PRESET}"},
         {"preset": "EnvConfig preset to start from (config.py); the other environment flags override it"}),
        ("learner (TrainConfig)", TrainConfig),
        ("perception (PerceptionConfig; declutter task, docs/perception.md)", PerceptionConfig),
        ("run", RunConfig, {"recipe": tuple(RECIPES)}),
    ])
    p.epilog, p.formatter_class = recipes_help(), argparse.RawDescriptionHelpFormatter  # the recipes' lines as written
    return p


def with_recipe(flags: dict) -> dict:
    """Explicit flags over the values of the recipe they name (--recipe), if any; ValueError for an unknown one."""
    name = flags.get("recipe")
    if name is None:
        return dict(flags)
    if name not in RECIPES:
        raise ValueError(f"--recipe must be one of {', '.join(RECIPES)}, got {name!r}")
    return {**RECIPES[name].values, **flags}


def env_config(flags: dict) -> EnvConfig:
    """The preset named by --preset (or by --task, or DEFAULT_PRESET) with the other env flags applied."""
    overrides = cli.split(flags, EnvConfig)
    name = overrides.pop("preset", None)
    task = overrides.get("task")
    if name is None:
        name = task if task in config.PRESETS else ("single" if task == "declutter" else DEFAULT_PRESET)
    return config.preset(name, **overrides)


def build(flags: dict) -> Job:
    """The configs that explicit flags (over their --recipe) give, each checked alone, the logdir filled in.
    `Job.validate` checks them together; train.command runs it once --resume or --init-from has replaced them."""
    flags = with_recipe(flags)
    with named_flags():
        env_cfg = env_config(flags)
        train_cfg = TrainConfig(**cli.split(flags, TrainConfig)).validate()
        perception_cfg = PerceptionConfig(**cli.split(flags, PerceptionConfig)).validate()
        run_cfg = RunConfig(**cli.split(flags, RunConfig)).validate()
    # "auto" resolved to what runs here, so that the saved configs say it and a resume elsewhere keeps it; several
    # runs in one program step under JAX (Warp's buffers hold one run's envs)
    with named_flags():
        impl = "jax" if run_cfg.seeds > 1 and env_cfg.impl == "auto" else env_lib.resolve_impl(env_cfg.impl)
        env_cfg = dataclasses.replace(env_cfg, impl=impl)
        perception_cfg = dataclasses.replace(perception_cfg,
                                             renderer=render.resolve_renderer(perception_cfg.renderer, impl))
    template = run_cfg.logdir
    if run_cfg.seeds > 1 and template == RunConfig.logdir:  # the default names the seeds it holds
        template = f"runs/{{task}}-seeds{{seed}}-{train_cfg.seed + run_cfg.seeds - 1}"
    if run_cfg.vary is not None and run_cfg.logdir == RunConfig.logdir:  # and the field it varies
        field = variants.parse(run_cfg.vary, VARY_CHOICES)[0].replace("_", "-")
        template = template.replace("{task}-", f"{{task}}-{field}-")
    logdir = template.format(task=env_cfg.task, seed=train_cfg.seed)
    return Job(env_cfg, train_cfg, perception_cfg, dataclasses.replace(run_cfg, logdir=logdir))


def configs(flags: dict, devices: Optional[int] = None) -> Job:
    """The checked Job of a new run from explicit flags; raises ValueError with a one-line message."""
    return build(flags).validate(devices)


def bench_configs(prog: str, description: str, bench_cls: type, argv=None, title: str = "benchmark", check=None,
                  sharded: bool = True):
    """Parse a learner benchmark's flags: every EnvConfig / TrainConfig flag of the train command (task push
    unless given) and ``bench_cls``'s fields. Returns (env_cfg, train_cfg, bench), or exits 2 with one line.

    The configs pass `Job.validate` with no perception loop and, with ``sharded``, num_envs and batch_size split
    over every device (make_train's default mesh). ``check(env_cfg, train_cfg, bench)`` may raise ValueError for
    the benchmark's own constraints."""
    p = cli.build_parser(prog, description, [
        ("environment", EnvConfig, ENV_CHOICES, {"task": "push"}), ("learner", TrainConfig), (title, bench_cls)])
    flags = cli.given(p, argv)
    flags.setdefault("task", "push")
    try:
        job = dataclasses.replace(build(flags), perception=None, run=None)
        job.validate(jax.device_count() if sharded else None)
        bench = bench_cls(**cli.split(flags, bench_cls))
        if check is not None:
            check(job.env, job.train, bench)
    except ValueError as e:
        cli.fail(p.prog, e)
    return job.env, job.train, bench
