"""The ``train`` command: DDPG + HER (+ NoisyNet) on a DeclutterEnv task (thesis Algorithm 3, §7.1).

    python -m mjx_declutter.train --num-envs 64
    python -m mjx_declutter.train --task reach --epochs 5 --logdir runs/reach
    python -m mjx_declutter.train --logdir runs/reach --resume --epochs 10
    python -m mjx_declutter.train --logdir runs/reach-ft --init-from runs/reach --epochs 20 --action-l2 0.1

The flags are generated from ``EnvConfig`` (config.py), ``TrainConfig`` (ddpg_her.py) and ``RunConfig``
(here); ``--help`` lists them. ``--preset`` picks the EnvConfig preset and the other environment flags
override it; with neither ``--preset`` nor ``--task`` the task is ``DEFAULT_PRESET``.

Each epoch is one compiled call that ends with the deterministic test rollouts; between epochs the host logs
one JSONL line and TensorBoard scalars, saves an orbax checkpoint (the whole training state, replay buffer
included, so that a resumed run behaves identically) and advances the progress bar.

``--task declutter`` (the default, preset ``single``) runs the perception loop of perception.py at every epoch
end (render → HED → contours → ``env.set_contours``, measured episodes into the HER buffer; docs/perception.md);
``--no-perceive`` trains with the counts of a fresh reset (zero) instead.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
import time
from typing import Any, Callable, Optional, Sequence

import jax
import numpy as np

from mjx_declutter import cli, config, sharding
from mjx_declutter.config import EnvConfig
from mjx_declutter.ddpg_her import PolicyState, TrainConfig, TrainingState, make_train
from mjx_declutter.perception import PerceptionConfig, check_count_source

PROG = "mjx_declutter.train"
DEFAULT_PRESET = "single"  # the preset (task declutter) trained when neither --preset nor --task is given
# may differ on --resume (hed_batch: images per HED call, memory, not behaviour)
RESUMABLE = ("epochs", "logdir", "resume", "progress", "keep_checkpoints", "keep_policies", "hed_batch")
# may also differ on --init-from (a fine-tuning stage in a new logdir): the loss terms and what the rollouts play,
# none of which changes the shape of the training state
FINETUNABLE = RESUMABLE + ("init_from", "bc_weight", "bc_q_filter", "demo_fraction", "demo_envs", "action_l2",
                           "noise_eps", "random_eps")
ENV_CHOICES = {"task": config.TASKS, "preset": config.PRESETS, "reward": config.REWARDS,
               "obs_goal": (1, 2, 3), "impl": config.IMPLS,
               "goal_side": config.GOAL_SIDES, "shapes": config.SHAPES}


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Where a run writes and how it reports."""
    logdir: str = "runs/{task}-seed{seed}"  # output directory ({task} and {seed} are filled in)
    resume: bool = False  # continue from the latest checkpoint in logdir, with identical behaviour
    keep_checkpoints: int = 3  # checkpoints kept in logdir/checkpoints (one per epoch)
    keep_policies: int = 0  # policies kept in logdir/policy, one per epoch (0: all; 0.6 MB each on multi), so any
    # epoch's policy can be evaluated later (--epoch of play, objects_revealed.py and clone_gap.py)
    progress: bool = True  # show a progress bar over epochs
    max_minutes: Optional[float] = None  # stop after the epoch ending past this wall-clock (compile excluded)
    init_from: Optional[str] = None  # a fine-tuning stage: start this new logdir from the latest checkpoint of that
    # run (networks, optimisers, normaliser, replay, counters); of the learner flags only --bc-*, --demo-*,
    # --action-l2, --noise-eps and --random-eps may differ


def parser() -> cli.ArgumentParser:
    """The CLI, generated from EnvConfig, TrainConfig and RunConfig."""
    return cli.build_parser(PROG, (__doc__ or "").split("\n\n")[0], [
        ("environment (EnvConfig; --preset first, the other flags override it)", EnvConfig, ENV_CHOICES,
         {"task": f"the preset's ({DEFAULT_PRESET})",
          "preset": f"--task if it names a preset, 'single' for declutter, else {DEFAULT_PRESET}"},
         {"preset": "EnvConfig preset to start from (config.py); the other environment flags override it"}),
        ("learner (TrainConfig)", TrainConfig),
        ("perception (PerceptionConfig; declutter task, docs/perception.md)", PerceptionConfig),
        ("run", RunConfig),
    ])


def perception_config(flags: dict) -> PerceptionConfig:
    """The perception loop's config from explicit flags; raises ValueError with a one-line message."""
    return PerceptionConfig(**cli.split(flags, PerceptionConfig)).validate()


def env_config(flags: dict) -> EnvConfig:
    """The preset named by --preset (or by --task, or DEFAULT_PRESET) with the other env flags applied."""
    overrides = cli.split(flags, EnvConfig)
    name = overrides.pop("preset", None)
    task = overrides.get("task")
    if name is None:
        name = task if task in config.PRESETS else ("single" if task == "declutter" else DEFAULT_PRESET)
    return config.preset(name, **overrides)


def bench_configs(prog: str, description: str, bench_cls: type, argv=None, title: str = "benchmark", check=None):
    """Parse a learner benchmark's flags: every EnvConfig / TrainConfig flag of the train command (task push
    unless given) and ``bench_cls``'s fields. Returns (env_cfg, train_cfg, bench), or exits 2 with one line.
    ``check(env_cfg, train_cfg, bench)`` may raise ValueError for the benchmark's own constraints."""
    p = cli.build_parser(prog, description, [
        ("environment", EnvConfig, ENV_CHOICES, {"task": "push"}), ("learner", TrainConfig), (title, bench_cls)])
    flags = cli.given(p, argv)
    flags.setdefault("task", "push")
    try:
        env_cfg = env_config(flags)
        train_cfg = TrainConfig(**cli.split(flags, TrainConfig)).validate()
        bench = bench_cls(**cli.split(flags, bench_cls))
        if check is not None:
            check(env_cfg, train_cfg, bench)
    except ValueError as e:
        cli.fail(p.prog, e)
    return env_cfg, train_cfg, bench


def configs(flags: dict) -> tuple[EnvConfig, TrainConfig, RunConfig]:
    """Validated configs from explicit flags; raises ValueError with a one-line message."""
    env_cfg = env_config(flags)
    train_cfg = TrainConfig(**cli.split(flags, TrainConfig)).validate()
    run_cfg = RunConfig(**cli.split(flags, RunConfig))
    if run_cfg.keep_checkpoints < 1:
        raise ValueError(f"keep_checkpoints must be >= 1, got {run_cfg.keep_checkpoints}")
    if run_cfg.keep_policies < 0:
        raise ValueError(f"keep_policies must be >= 0 (0 keeps all), got {run_cfg.keep_policies}")
    if run_cfg.max_minutes is not None and not run_cfg.max_minutes > 0:
        raise ValueError(f"max_minutes must be > 0 (or none), got {run_cfg.max_minutes}")
    if train_cfg.batch_size > train_cfg.buffer_size:
        raise ValueError(f"batch_size {train_cfg.batch_size} exceeds buffer_size {train_cfg.buffer_size} (transitions)")
    logdir = run_cfg.logdir.format(task=env_cfg.task, seed=train_cfg.seed)
    return env_cfg, train_cfg, dataclasses.replace(run_cfg, logdir=logdir)


# ------------------------------------------------------------------ checkpoints
TRASH = "deleted"  # checkpoints/deleted: old steps are renamed here (atomic), then removed (docs/reliability.md)


class CheckpointError(ValueError):
    """A checkpoint that this code cannot restore (another version or config, or damaged); one-line message."""


POLICY = "policy"  # logdir/policy: each epoch's PolicyState and configs alone (play.load_checkpoint)


def _manager(logdir: str, keep: Optional[int], read_only: bool = False, sub: str = "checkpoints"):
    """Orbax writes each step into ``<step>.orbax-checkpoint-tmp`` and renames it when complete, so a killed save
    leaves no step behind; cleanup_tmp_directories removes such leftovers. Old steps are renamed into TRASH
    rather than deleted file by file, so a kill during the deletion never leaves a half-deleted step either."""
    import orbax.checkpoint as ocp
    if read_only:  # the options orbax would otherwise reset, a warning each
        mode = {"read_only": True, "max_to_keep": None, "save_interval_steps": 0, "create": False}
    else:
        mode = {"max_to_keep": keep, "cleanup_tmp_directories": True, "todelete_subdir": TRASH}
    options = ocp.CheckpointManagerOptions(enable_async_checkpointing=False, **mode)
    with _quiet_absl("Given directory is read only"):
        return ocp.CheckpointManager(os.path.abspath(os.path.join(logdir, sub)), options=options)


@contextlib.contextmanager
def _quiet_absl(prefix: str):
    """Drop absl log records that start with ``prefix`` (orbax warns on every read-only manager it opens)."""
    import logging
    logger = logging.getLogger("absl")
    drop = lambda record: not str(record.msg).startswith(prefix)  # noqa: E731
    logger.addFilter(drop)
    try:
        yield
    finally:
        logger.removeFilter(drop)


def _empty_trash(logdir: str) -> None:
    import shutil
    for sub in ("checkpoints", POLICY):
        shutil.rmtree(os.path.join(logdir, sub, TRASH), ignore_errors=True)


def release_host_memory() -> None:
    """Return freed heap pages to the OS (glibc ``malloc_trim``; a no-op without glibc).

    Each orbax save allocates and frees host buffers from tensorstore's threads; glibc keeps the freed pages,
    so host RSS rose about 1 MB per epoch on the CPU long run. Trimming after each save takes ~190 MB off the
    level and halves the rise (bench/RESULTS.md, "Long run, CPU stand-in").
    """
    import ctypes
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (AttributeError, OSError):
        pass


def _whole_records(path: str):
    """(line, record) for each whole JSONL line of ``path``, up to the first torn one (only the last can be: a kill
    inside the write); nothing where the file is absent."""
    if not os.path.exists(path):
        return
    with open(path) as f:
        for line in f:
            try:
                rec = json.loads(line)
            except ValueError:
                return
            if not line.endswith("\n"):
                return
            yield line, rec


def trim_log(path: str, epoch: int) -> None:
    """Keep the JSONL lines of epochs 1..``epoch`` (the restored checkpoint's) and drop the rest.

    A line is written before its epoch's checkpoint, so a kill between the two leaves one line too many, and a
    kill inside the write a torn last line; both are dropped here and written again by the resumed run.
    """
    if not os.path.exists(path):
        return
    kept = []
    for line, rec in _whole_records(path):
        if rec.get("epoch", epoch + 1) > epoch:
            break
        kept.append(line)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.writelines(kept)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def export_policy(logdir: str, epoch: int, abstract, out: str) -> str:
    """Copies one full checkpoint's policy (`PolicyState`) and config into ``out``/policy/<epoch>, the layout
    `play.load_checkpoint` reads alone; ``abstract`` is the run's TrainState shape. Returns that folder.
    For an epoch whose policy step was rotated out or never written (runs before --keep-policies)."""
    import orbax.checkpoint as ocp
    from mjx_declutter.ddpg_her import PolicyState
    if epoch in saved_epochs(out, POLICY):
        raise ValueError(f"{out}/{POLICY} already holds epoch {epoch}; choose another folder")
    with _manager(logdir, 1, read_only=True) as src:
        saved = src.restore(epoch, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                           config=ocp.args.JsonRestore()))
    with _manager(out, None, sub=POLICY) as dst:
        dst.save(epoch, args=ocp.args.Composite(state=ocp.args.StandardSave(PolicyState.of(saved["state"])),
                                                config=ocp.args.JsonSave(saved["config"])))
        dst.wait_until_finished()
    return os.path.join(out, POLICY, str(epoch))


def logged_epoch(logdir: str) -> int:
    """The epoch of the last whole record in logdir's metrics.jsonl (as trim_log reads it); 0 where it holds none."""
    last = 0
    for _, rec in _whole_records(os.path.join(logdir, "metrics.jsonl")):
        last = rec.get("epoch", last)
    return last


def latest_epoch(logdir: str, sub: str = "checkpoints") -> Optional[int]:
    """The epoch of the newest checkpoint in logdir/``sub``, or None."""
    epochs = saved_epochs(logdir, sub)
    return epochs[-1] if epochs else None


def saved_epochs(logdir: str, sub: str = "checkpoints") -> list[int]:
    """The epochs of the checkpoints in logdir/``sub``, oldest first."""
    if not os.path.isdir(os.path.join(logdir, sub)):
        return []
    with _manager(logdir, 1, read_only=True, sub=sub) as mngr:
        return sorted(mngr.all_steps())


# EnvConfig fields added after runs were written with them absent, and what those runs did: goal_side came in
# 2026-12; earlier checkpoints put the registered objects in the achieved goal. off_table_penalty came later;
# earlier runs had no such reward term (and, at 0, store the per-transition info their replay buffers hold).
LEGACY_ENV_DEFAULTS = {"goal_side": "registered", "off_table_penalty": 0.0}


# PerceptionConfig fields added after runs were written with them absent, and what those runs did. Checkpoints
# from before 2026-12-13 hold no perception section at all: their perception flags come from the command line
# on --resume, as they always did, except these.
LEGACY_PERCEPTION_DEFAULTS = {"count_source": "contours"}


def _config_from(cls, values: dict):
    """``cls`` rebuilt from a checkpoint's JSON values; ValueError for a field this version lacks, which
    from_dict would silently drop."""
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s) {', '.join(unknown)}")
    return cli.from_dict(cls, values).validate()


def saved_configs(logdir: str, with_perception: bool = False, sub: str = "checkpoints",
                  epoch: Optional[int] = None):
    """The configs of the newest checkpoint in logdir/``sub`` (or of ``epoch``'s), (EnvConfig, TrainConfig);
    CheckpointError if this version cannot read or accept them. ``with_perception`` adds a third item, the saved
    PerceptionConfig values as a dict: LEGACY_PERCEPTION_DEFAULTS alone where the checkpoint predates saving them."""
    import orbax.checkpoint as ocp
    with _manager(logdir, 1, read_only=True, sub=sub) as mngr:
        step = mngr.latest_step() if epoch is None else epoch
        try:
            saved = mngr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]
            configs = (_config_from(EnvConfig, {**LEGACY_ENV_DEFAULTS, **saved["env"]}),
                       _config_from(TrainConfig, saved["train"]))
            if not with_perception:
                return configs
            perception = (dataclasses.asdict(_config_from(PerceptionConfig,
                                                          {**LEGACY_PERCEPTION_DEFAULTS, **saved["perception"]}))
                          if "perception" in saved else dict(LEGACY_PERCEPTION_DEFAULTS))
            return (*configs, perception)
        except Exception as e:  # whatever orbax or the dataclasses raise: one line, no traceback
            raise CheckpointError(f"checkpoint {step} in {logdir}/{sub} has a config this version cannot use "
                                  f"({type(e).__name__}: {e}); resume it with the version that wrote it or "
                                  "choose another --logdir") from None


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


# ------------------------------------------------------------------ the loop
LOSSES = ("q_mean", "target_mean", "actor_loss", "critic_loss")
BC_LOSSES = ("bc_loss", "bc_share")  # with --bc-weight only


def epoch_record(ts: TrainingState, metrics: dict, seconds: float, cfg: TrainConfig, horizon: int) -> dict:
    """One JSONL line: test success/return, losses, throughput, and the train/ and test/ env metrics.

    env_steps_per_s counts the training env steps per second of the whole compiled epoch, so the updates and
    the test rollouts are included in the time.
    """
    steps = cfg.n_cycles * cfg.num_envs * horizon
    rec = {"epoch": int(sharding.fetch(ts.epoch)), "env_steps": int(sharding.fetch(ts.env_steps)),
           "success_rate": float(metrics["success_rate"]), "return": float(metrics["return"]),
           **{k: float(metrics[k]) for k in LOSSES + BC_LOSSES if k in metrics},
           "env_steps_per_s": steps / seconds, "updates_per_s": cfg.n_cycles * cfg.n_batches / seconds,
           "epoch_s": seconds}
    for k, v in metrics.items():
        if k not in rec:
            rec[k if k.startswith("train/") else f"test/{k}"] = float(v)
    return rec


def run(env_cfg: EnvConfig, cfg: TrainConfig, run_cfg: RunConfig,
        on_epoch_end: Callable[[Any, TrainingState], TrainingState] | None = None,
        env=None, mesh=None, perception_cfg: PerceptionConfig | None = None) -> list[dict]:
    """Train (or resume) and return the epoch records. NOT a pure jittable function: the host loop.

    ``mesh`` (default: all devices) is the data mesh of sharding.py. With several processes every one runs this
    loop and takes part in the checkpoints; only process 0 writes the logs (JSONL, TensorBoard, progress).

    ``on_epoch_end(env, ts) -> ts`` or ``-> (ts, metrics)`` runs on the host after each epoch and its test
    rollouts (the perception loop); its metrics and its share of the epoch's time (``epoch_end_share``) are
    logged with the epoch.
    """
    import orbax.checkpoint as ocp
    import tqdm
    from tensorboardX import SummaryWriter

    if env is None:
        from mjx_declutter.env import DeclutterEnv
        env = DeclutterEnv(env_cfg, num_envs=cfg.num_envs)
    from mjx_declutter import play  # the scripted sweep, which --demo-envs and --dagger play in the compiled epoch
    trainer = make_train(env, cfg, mesh, demo_policy=play.demo_policy(env, cfg))
    logdir = run_cfg.logdir
    os.makedirs(logdir, exist_ok=True)
    # replay_shards: the device count the buffer's episode arrays are laid out for (replay.Layout)
    saved_config = {"env": dataclasses.asdict(env_cfg), "train": dataclasses.asdict(cfg),
                    "replay_shards": trainer.layout.shards}
    if perception_cfg is not None:  # the perception loop's config, restored on --resume (resume_configs)
        saved_config["perception"] = dataclasses.asdict(perception_cfg)
    records = []
    main = sharding.is_main()
    with contextlib.ExitStack() as stack:
        mngr = stack.enter_context(_manager(logdir, run_cfg.keep_checkpoints))
        policy_mngr = stack.enter_context(_manager(logdir, run_cfg.keep_policies or None, sub=POLICY))
        ts = trainer.init(jax.random.PRNGKey(cfg.seed))
        if run_cfg.resume or run_cfg.init_from:  # restored onto this run's shardings, laid out for its devices
            source = logdir if run_cfg.resume else run_cfg.init_from
            src = mngr if run_cfg.resume else stack.enter_context(_manager(source, 1, read_only=True))
            step = src.latest_step()
            try:
                saved = src.restore(step, args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(sharding.abstract(ts)), config=ocp.args.JsonRestore()))
            except Exception as e:  # a tree or shapes of another version, or a damaged step: one line
                raise CheckpointError(f"cannot restore checkpoint {step} in {source}/checkpoints into this run's "
                                      f"training state ({type(e).__name__}: {e})") from None
            ts = trainer.relayout(saved["state"], saved["config"].get("replay_shards", 1))
            # the fine-tuning stages this run started from, kept with every checkpoint it writes
            stages = saved["config"].get("init_from", [])
            if run_cfg.init_from:
                stages = stages + [{"logdir": os.path.abspath(source), "epoch": int(step)}]
            if stages:
                saved_config["init_from"] = stages
        start = int(ts.epoch)
        writer = log = None
        if main:  # the log restarts after the restored epoch: no gaps, no duplicates (trim_log)
            log_path = os.path.join(logdir, "metrics.jsonl")
            trim_log(log_path, start)
            log = stack.enter_context(open(log_path, "a"))
            # TensorBoard hides the events logged after the checkpoint (steps are env steps)
            purge = int(sharding.fetch(ts.env_steps)) + 1 if run_cfg.resume and start else None
            writer = stack.enter_context(SummaryWriter(os.path.join(logdir, "tb"), purge_step=purge))
        if main:  # the first compile takes minutes on a CPU; say so before the progress bar starts
            print(f"{PROG}: compiling the training epoch ({env_cfg.task}, num_envs {cfg.num_envs}, "
                  f"{jax.device_count()} {jax.devices()[0].platform} device(s))", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        epoch_fn = trainer.epoch.lower(ts).compile()  # compile once, outside the timed epochs
        compile_s = time.perf_counter() - t0
        if main:
            print(f"{PROG}: compiled in {compile_s:.0f} s; logs in {logdir}", file=sys.stderr, flush=True)
        bar = tqdm.tqdm(range(start, cfg.epochs), initial=start, total=cfg.epochs, desc=f"train {env_cfg.task}",
                        unit="epoch", disable=not (run_cfg.progress and main), file=sys.stderr)
        started = time.perf_counter()
        for _ in bar:
            t0 = time.perf_counter()
            ts, metrics = epoch_fn(ts)  # n_cycles of training, then the epoch's test rollouts
            metrics = sharding.fetch(metrics)  # blocks until the epoch is done
            seconds = time.perf_counter() - t0
            extra = {}
            if on_epoch_end is not None:
                t1 = time.perf_counter()
                ts = on_epoch_end(env, ts)
                if isinstance(ts, tuple):  # (ts, metrics to log)
                    ts, extra = ts
                hook_s = time.perf_counter() - t1
                extra = {**extra, "epoch_end_s": hook_s, "epoch_end_share": hook_s / (seconds + hook_s)}
            rec = {**epoch_record(ts, metrics, seconds, cfg, env.episode_length), **extra}
            if not records and (start == 0 or run_cfg.init_from):
                rec["compile_s"] = compile_s
            if main:  # the line goes first: a kill before the checkpoint completes leaves a line that trim_log drops
                log.write(json.dumps(rec) + "\n")
                log.flush()
                os.fsync(log.fileno())
                for k, v in rec.items():
                    if k != "epoch" and np.isfinite(v):
                        writer.add_scalar(k, v, rec["env_steps"])
            mngr.save(rec["epoch"], args=ocp.args.Composite(state=ocp.args.StandardSave(ts),
                                                            config=ocp.args.JsonSave(saved_config)))
            # after the full checkpoint: a kill between the two leaves the policy one epoch behind, never ahead
            policy_mngr.save(rec["epoch"], args=ocp.args.Composite(state=ocp.args.StandardSave(PolicyState.of(ts)),
                                                                   config=ocp.args.JsonSave(saved_config)))
            release_host_memory()
            if main:
                _empty_trash(logdir)
            bar.set_postfix(success=f"{rec['success_rate']:.2f}", ret=f"{rec['return']:.1f}")
            overflow = max(rec.get("train/env/overflow", 0.0), rec.get("test/env/overflow", 0.0))
            if overflow > 0 and main:  # Warp dropped contacts or rows; those episodes never reached the buffer
                tqdm.tqdm.write(f"warning: {overflow:.2%} of env steps overflowed MuJoCo Warp's budget (nconmax "
                                f"{env.nconmax}, njmax {env.njmax} per env): raise --nconmax / --njmax", sys.stderr)
            records.append(rec)
            if run_cfg.max_minutes is not None and time.perf_counter() - started > 60 * run_cfg.max_minutes:
                if main and rec["epoch"] < cfg.epochs:
                    tqdm.tqdm.write(f"{PROG}: --max-minutes {run_cfg.max_minutes:g} reached after epoch {rec['epoch']} "
                                    f"of {cfg.epochs}; --resume continues", sys.stderr)
                break
        mngr.wait_until_finished()
        policy_mngr.wait_until_finished()
    return records


def command(argv: Sequence[str] | None = None) -> list[dict]:
    """Parse and check the flags, then train; returns the epoch records. User errors exit with status 2."""
    p = parser()
    flags = cli.given(p, argv)
    sharding.initialize()  # jax.distributed, when launched as one of several processes
    try:
        env_cfg, train_cfg, run_cfg = configs(flags)
        cli.check_logdir(run_cfg.logdir)
        latest = latest_epoch(run_cfg.logdir)
        if run_cfg.resume and run_cfg.init_from:
            raise ValueError("--resume continues the run in --logdir and --init-from starts a new one from another "
                             "run: pass one of them")
        source_epoch = latest_epoch(run_cfg.init_from) if run_cfg.init_from else None
        if run_cfg.init_from:
            if os.path.abspath(run_cfg.init_from) == os.path.abspath(run_cfg.logdir):
                raise ValueError(f"--init-from {run_cfg.init_from} is --logdir itself: pass --resume to continue it")
            if source_epoch is None:
                raise ValueError(f"--init-from {run_cfg.init_from}: no checkpoint in {run_cfg.init_from}/checkpoints")
        if run_cfg.resume:
            if latest is None:
                raise ValueError(f"--resume: no checkpoint in {run_cfg.logdir}/checkpoints")
            env_cfg, train_cfg, perception_cfg = resume_configs(flags, run_cfg.logdir)
        elif latest is not None:
            raise ValueError(f"{run_cfg.logdir} already holds checkpoints (latest epoch {latest}); pass --resume "
                             "to continue that run or choose another --logdir")
        elif (logged := logged_epoch(run_cfg.logdir)) > 1:  # one line is a kill before the first checkpoint
            raise ValueError(f"{run_cfg.logdir}/metrics.jsonl holds {logged} epochs but no checkpoint: a new run "
                             "would overwrite them; choose another --logdir or move the file away")
        elif run_cfg.init_from:
            env_cfg, train_cfg, perception_cfg = resume_configs(flags, run_cfg.init_from, FINETUNABLE, "--init-from")
            if train_cfg.epochs <= source_epoch:
                raise ValueError(f"--epochs {train_cfg.epochs} counts from the start of {run_cfg.init_from}, which "
                                 f"ended at epoch {source_epoch}: pass --epochs above {source_epoch}")
        else:
            perception_cfg = perception_config(flags)
        sharding.check_divisible(train_cfg.num_envs, train_cfg.batch_size, jax.device_count())
        if env_cfg.task == "declutter":
            check_count_source(env_cfg, perception_cfg)
        if train_cfg.plays_demo and env_cfg.task != "declutter":
            flag = "--dagger" if train_cfg.dagger else f"--demo-envs {train_cfg.demo_envs}"
            raise ValueError(f"{flag} plays the declutter sweep: it needs --task declutter")
        loop_demos = env_cfg.task == "declutter" and perception_cfg.perceive and perception_cfg.demo_episodes > 0
        if (train_cfg.demo_fraction > 0 or (train_cfg.bc_weight > 0 and not train_cfg.dagger)) and not (
                loop_demos or train_cfg.demo_envs):
            flag = (f"--bc-weight {train_cfg.bc_weight}" if train_cfg.bc_weight > 0 and not train_cfg.dagger
                    else f"--demo-fraction {train_cfg.demo_fraction}")
            raise ValueError(f"{flag} reads demonstrations: it needs --demo-envs >= 1, or --demo-episodes >= 1 "
                             "(task declutter, perception on)")
        if env_cfg.task == "declutter" and perception_cfg.perceive and perception_cfg.renderer == "mjx":
            from mjx_declutter import env as env_lib, render  # the env's backend, before anything is built
            render.check_mjx_renderer(env_lib.resolve_impl(env_cfg.impl))
    except ValueError as e:
        cli.fail(p.prog, e)
    if env_cfg.task != "declutter" or not perception_cfg.perceive:
        return _run_or_fail(p.prog, env_cfg, train_cfg, run_cfg)
    from mjx_declutter import hed_flax
    from mjx_declutter.env import DeclutterEnv
    from mjx_declutter.perception import PerceptionLoop
    try:  # before the env is built: a missing, corrupt or unverifiable weight cache fails in one line, at once
        params = hed_flax.load_params()
    except hed_flax.WeightsError as e:
        cli.fail(p.prog, e)
    env = DeclutterEnv(env_cfg, num_envs=train_cfg.num_envs)
    loop = PerceptionLoop(env, train_cfg, perception_cfg, params=params)
    try:
        return _run_or_fail(p.prog, env_cfg, train_cfg, run_cfg, on_epoch_end=loop, env=env,
                            perception_cfg=perception_cfg)
    finally:
        loop.close()


def _run_or_fail(prog: str, *args, **kwargs) -> list[dict]:
    try:
        return run(*args, **kwargs)
    except CheckpointError as e:
        cli.fail(prog, e)


def main(argv: Sequence[str] | None = None) -> None:
    """Console entry point (``mjx-declutter-train``, ``python -m mjx_declutter.train``)."""
    command(argv)


if __name__ == "__main__":
    main()
