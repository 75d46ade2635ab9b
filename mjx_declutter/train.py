"""The ``train`` command: DDPG + HER (+ NoisyNet) on a GoalEnv task (thesis Algorithm 3, §7.1).

    python -m mjx_declutter.train --num-envs 64
    python -m mjx_declutter.train --task reach --epochs 5 --logdir runs/reach
    python -m mjx_declutter.train --logdir runs/reach --resume --epochs 10
    python -m mjx_declutter.train --logdir runs/reach-ft --init-from runs/reach --epochs 20 --action-l2 0.1

The flags are generated from ``EnvConfig`` (config.py), ``TrainConfig`` (ddpg_her.py), ``PerceptionConfig``
(perception.py) and ``RunConfig`` (job.py, with the rules between them and the ``--recipe`` presets); ``--help``
lists them. ``--preset`` picks the EnvConfig preset and the other environment flags override it; with neither
``--preset`` nor ``--task`` the task is ``job.DEFAULT_PRESET``.

Each epoch is one compiled call that ends with the deterministic test rollouts; between epochs the host logs
one JSONL line and TensorBoard scalars, saves an orbax checkpoint (the whole training state, replay buffer
included, so that a resumed run behaves identically) and advances the progress bar.

``--task declutter`` (the default, preset ``single``) runs the perception loop of perception.py at every epoch
end (render → HED → contours → ``env.set_contours``, measured episodes into the HER buffer; docs/perception.md);
``--no-perceive`` trains with the counts of a fresh reset (zero) instead.
"""
from __future__ import annotations

from mjx_declutter import cli

if __name__ == "__main__":  # a signal while the modules below load (seconds) is one line too
    cli.exit_on_signals("mjx_declutter.train")

import dataclasses
import glob
import os
import sys
from typing import Sequence

import jax

from mjx_declutter import env as env_lib, hed_flax, runner, sharding, variants
from mjx_declutter.checkpoint import (CheckpointError, DamagedCheckpoint, empty_trash, latest_epoch, logged_epoch,
                                      move_aside, saved_configs)
from mjx_declutter.config import EnvConfig
from mjx_declutter.ddpg_her import TrainConfig
from mjx_declutter.job import PROG, VARY_CHOICES, Job, build, labels, named_flags, parser, program, with_recipe
from mjx_declutter.perception import PerceptionConfig, PerceptionLoop, make_device_measure

# may differ on --resume (hed_batch: images per HED call, memory, not behaviour)
RESUMABLE = ("epochs", "logdir", "resume", "progress", "keep_checkpoints", "keep_policies", "hed_batch")
# may also differ on --init-from (a fine-tuning stage in a new logdir): the loss terms and what the rollouts play,
# none of which changes the shape of the training state
FINETUNABLE = RESUMABLE + ("init_from", "bc_weight", "bc_q_filter", "demo_fraction", "demo_envs", "action_l2",
                           "noise_eps", "random_eps")


def resume_configs(flags: dict, logdir: str, allowed: Sequence[str] = RESUMABLE,
                   verb: str = "--resume") -> tuple[EnvConfig, TrainConfig, PerceptionConfig]:
    """The checkpointed run's configs; explicit flags may only change what ``allowed`` lists (RESUMABLE, or
    FINETUNABLE for --init-from). Perception fields an old checkpoint did not save come from the flags."""
    env_cfg, train_cfg, perception = saved_configs(logdir, with_perception=True)
    saved = {**dataclasses.asdict(env_cfg), **dataclasses.asdict(train_cfg), **perception}
    for name, value in flags.items():
        if name not in allowed and name in saved and saved[name] != value:
            raise ValueError(f"--{name.replace('_', '-')} {value} differs from the checkpointed run's "
                             f"{saved[name]}; only {', '.join('--' + r.replace('_', '-') for r in allowed)} "
                             f"may change on {verb}")
    changed = {k: v for k, v in cli.split(flags, TrainConfig).items() if k in allowed}
    new_cfg = dataclasses.replace(train_cfg, **changed).validate()
    if new_cfg.flags_demos != train_cfg.flags_demos:  # the replay buffer's per-transition info gains or loses a key
        raise ValueError(f"{verb} {logdir}: its replay buffer {'stores' if train_cfg.flags_demos else 'has no'} "
                         "demo flags, so --bc-weight, --demo-fraction and --demo-envs must "
                         f"{'keep one' if train_cfg.flags_demos else 'all stay'} "
                         f"{'above 0' if train_cfg.flags_demos else 'at 0'}")
    # every flag that reaches here either equals the saved value, is allowed to change, or was not saved
    return env_cfg, new_cfg, PerceptionConfig(**{**perception, **cli.split(flags, PerceptionConfig)}).validate()


def command(argv: Sequence[str] | None = None) -> list[dict]:
    """Parse and check the flags, then train; returns the epoch records. User errors exit with status 2, a run
    stopped by a non-finite epoch with status 1 (docs/reliability.md)."""
    p = parser()
    flags = cli.given(p, argv)
    sharding.initialize()  # jax.distributed, when launched as one of several processes
    try:
        job = checked_job(flags)
    except ValueError as e:
        cli.fail(p.prog, _advice(e))
    env_cfg, train_cfg, perception_cfg, run_cfg = job.env, job.train, job.perception, job.run
    if run_cfg.compile_only and not jax.config.jax_compilation_cache_dir:
        cli.fail(p.prog, f"--compile-only fills JAX's persistent compilation cache, which is off here "
                         f"(${cli.CACHE_ENV}=off)")
    dirs = runner.run_dirs(run_cfg.logdir, train_cfg.seed, run_cfg.seeds, labels(run_cfg))
    if run_cfg.resume and (latest := min(map(latest_epoch, dirs))) >= train_cfg.epochs:  # before any compile
        if sharding.is_main():
            for d in dirs:  # a retired step whose removal a kill cut short (checkpoint.TRASH)
                empty_trash(d)
            print(f"{PROG}: {run_cfg.logdir} is already at epoch {latest} of {train_cfg.epochs}: nothing to train "
                  f"(pass --epochs above {latest} to continue)", file=sys.stderr)
        return []
    if env_cfg.task != "declutter" or not perception_cfg.perceive:
        return _run_or_fail(p.prog, env_cfg, train_cfg, run_cfg)
    try:  # before the env is built: a missing, corrupt or unverifiable weight cache fails in one line, at once
        params = hed_flax.load_params()
    except hed_flax.WeightsError as e:
        cli.fail(p.prog, e)
    prog = program(env_cfg, train_cfg, run_cfg)
    env_runs, train_runs = prog.varied
    env = env_lib.make_env(env_cfg, num_envs=train_cfg.num_envs, run_cfgs=env_runs)
    if perception_cfg.count_every == "episode":  # every episode measured inside the compiled epoch
        loop = make_device_measure(env, perception_cfg, params)
        hook = {"measure": loop.measure}
    else:
        loop = PerceptionLoop(env, train_cfg, perception_cfg, params=params, runs=prog.runs, run_cfgs=train_runs)
        hook = {"on_epoch_end": loop}
    try:
        return _run_or_fail(p.prog, env_cfg, train_cfg, run_cfg, env=env, perception_cfg=perception_cfg, **hook)
    finally:
        loop.close()


def checked_job(flags: dict) -> Job:
    """The Job the flags ask for, checked: each config's values and the rules between them (for a new run, before
    the filesystem is read), then --logdir, --resume and --init-from. ValueError with one line."""
    if "vary" in flags:  # the value the program's runs vary, given once (a --recipe's value is overridden)
        with named_flags():
            field = variants.parse(flags["vary"], VARY_CHOICES)[0]
        if field in flags:
            raise ValueError(f"{cli.flag(field)} and --vary {flags['vary']} both set it: pass one")
    flags = with_recipe(flags)  # what --resume and --init-from compare with the checkpointed run
    new = build(flags)
    run_cfg = new.run
    if not run_cfg.resume and not run_cfg.init_from:  # config errors before filesystem errors
        new.validate(jax.device_count())
    cli.check_logdir(run_cfg.logdir)
    dirs = runner.run_dirs(run_cfg.logdir, new.train.seed, run_cfg.seeds, labels(run_cfg))
    latest = _latest(dirs, run_cfg) if run_cfg.resume else next(
        (e for e in map(latest_epoch, dirs) if e is not None), None)
    if run_cfg.resume and run_cfg.init_from:
        raise ValueError("--resume continues the run in --logdir and --init-from starts a new one from another "
                         "run: pass one of them")
    if run_cfg.init_from and os.path.abspath(run_cfg.init_from) == os.path.abspath(run_cfg.logdir):
        raise ValueError(f"--init-from {run_cfg.init_from} is --logdir itself: pass --resume to continue it")
    sources = runner.run_dirs(run_cfg.init_from, new.train.seed, run_cfg.seeds) if run_cfg.init_from else []
    source_epoch = _source_epoch(sources, run_cfg) if sources else None
    if run_cfg.resume:
        if latest is None:
            raise ValueError(f"--resume: no checkpoint in {run_cfg.logdir}/checkpoints{_held(run_cfg.logdir)}")
        env_cfg, train_cfg, perception_cfg = resume_configs(flags, dirs[0])
    elif latest is not None:
        raise ValueError(f"{run_cfg.logdir} already holds checkpoints (latest epoch {latest}); pass --resume "
                         "to continue that run or choose another --logdir")
    elif logged := next(((d, n) for d in dirs if (n := logged_epoch(d)) > 1), None):  # 1: killed before a save
        raise ValueError(f"{logged[0]}/metrics.jsonl holds {logged[1]} epochs but no checkpoint: a new run "
                         "would overwrite them; choose another --logdir or move the file away")
    elif run_cfg.init_from:
        env_cfg, train_cfg, perception_cfg = resume_configs(flags, sources[0], FINETUNABLE, "--init-from")
        if train_cfg.epochs <= source_epoch:
            raise ValueError(f"--epochs {train_cfg.epochs} counts from the start of {run_cfg.init_from}, which "
                             f"ended at epoch {source_epoch}: pass --epochs above {source_epoch}")
    else:
        env_cfg, train_cfg, perception_cfg = new.env, new.train, new.perception
    return Job(env_cfg, train_cfg, perception_cfg, run_cfg).validate(jax.device_count())  # the rules between configs


def _latest(dirs: list[str], run_cfg) -> int | None:
    """The newest checkpoint of the first run to resume; ValueError naming a run that has none (and, for several,
    the seeds the logdir does hold)."""
    for d in dirs:
        if latest_epoch(d) is None:
            if len(dirs) == 1:
                return None
            held = sorted(n for n in os.listdir(run_cfg.logdir) if n.startswith("seed")) if os.path.isdir(
                run_cfg.logdir) else []
            raise ValueError(f"--resume --seeds {len(dirs)}: no checkpoint in {d}/checkpoints"
                             + (f" ({run_cfg.logdir} holds {', '.join(held)}: --seed names the first)" if held else ""))
    return latest_epoch(dirs[0])


def _source_epoch(sources: list[str], run_cfg) -> int:
    """The epoch every run of an --init-from source holds as its newest checkpoint; ValueError naming a run with none,
    or saying that they differ (a program stopped between its runs' saves: --resume it first)."""
    epochs = []
    for d in sources:
        if (epoch := latest_epoch(d)) is None:
            raise ValueError(f"--init-from {run_cfg.init_from}: no checkpoint in {d}/checkpoints{_held(d)}")
        epochs.append(epoch)
    if len(set(epochs)) > 1:
        raise ValueError(f"--init-from {run_cfg.init_from}: its runs' newest checkpoints are of epochs "
                         f"{min(epochs)}-{max(epochs)}; --resume it to one epoch first")
    return epochs[0]


def _held(logdir: str) -> str:
    """Where a logdir holds a many-run program's runs instead, the flags that name them; else ''."""
    runs = lambda *parts: glob.glob(os.path.join(glob.escape(logdir), *parts, "checkpoints"))
    vary = sorted({p.split(os.sep)[-3] for p in runs("*", "seed*")})
    if vary:
        return f" (it holds the runs of a --vary program, of values {', '.join(vary)}: pass its --vary and --seeds)"
    if runs("seed*"):
        return " (it holds the runs of a --seeds program: pass its --seed and --seeds)"
    return ""


def _advice(e: ValueError) -> str:
    """The message, and for a checkpoint that does not restore, how to go on from the newest one that does."""
    if not isinstance(e, DamagedCheckpoint):
        return str(e)
    if e.intact is None:
        return f"{e}: start a new run in another --logdir"
    return f"{e}: set the steps after it aside ({move_aside(e.logdir, e.intact)}) and run this command again"


def _run_or_fail(prog: str, *args, **kwargs) -> list[dict]:
    try:
        return runner.run(*args, **kwargs)
    except CheckpointError as e:
        cli.fail(prog, _advice(e))
    except runner.TooLarge as e:  # a refused input: status 2, nothing written
        cli.fail(prog, e)
    except runner.NonFinite as e:  # the run started and stopped: status 1, not a refused input's 2
        cli.fail(prog, e, status=1)


def main(argv: Sequence[str] | None = None) -> None:
    """Console entry point (``mjx-declutter-train``, ``python -m mjx_declutter.train``). SIGINT or SIGTERM ends
    the run in one line and status 130 or 143: before the epochs start at once, then at the next cycle boundary
    with the last whole epoch logged and checkpointed (runner.py; docs/reliability.md)."""
    cli.exit_on_signals(PROG)  # until the runner installs its own handlers, and after they are gone
    cli.compile_cache()
    try:
        command(argv)
    except cli.Interrupted as e:
        print(f"{PROG}: {e}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(e.status)  # not sys.exit: a compile thread may still run, and nothing is left to clean up


def console() -> None:
    """The ``mjx-declutter-train`` console script: ``main``, then the program's end as ``python -m`` ends it."""
    main()
    cli.ignore_signals_at_exit()


if __name__ == "__main__":
    console()
