"""The host loop of a train run: compiled epochs, and between them the epoch-end hook, logs and checkpoints.

    records = run(env_cfg, train_cfg, run_cfg)                       # or with on_epoch_end=PerceptionLoop(...)

Each epoch is one compiled call (ddpg_her.Trainer.epoch) that ends with the deterministic test rollouts; between
epochs the host runs ``on_epoch_end`` (the perception loop), writes one JSONL line and TensorBoard scalars,
saves an orbax checkpoint (the whole training state, replay buffer included, so that a resumed run behaves
identically) and advances the progress bar. NOT a jittable module (Brax's "NOT a pure jittable method").
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import sys
import threading
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import tqdm
from tensorboardX import SummaryWriter

from mjx_declutter import checkpoint, rollout, sharding
from mjx_declutter.cli import Interrupted
from mjx_declutter.config import EnvConfig
from mjx_declutter.ddpg_her import (PolicyState, TrainConfig, TrainingState, chunk_size, init_keys, make_train,
                                    run_state, stack_runs)
from mjx_declutter.env import make_env
from mjx_declutter.job import PROG, Program, program

LOSSES = ("q_mean", "target_mean", "actor_loss", "critic_loss")
BC_LOSSES = ("bc_loss", "bc_share")  # with --bc-weight only


class _Signals:
    """For the length of a run, SIGINT and SIGTERM ask the host loop to stop at its next boundary (``check``); a
    second one exits at once (status 128 + signal), the checkpoints on disk being whole. ``saved`` names this
    logdir's newest checkpoint ("epoch N"), None before the first. Installed only in the main thread; the previous
    handlers come back on exit."""

    def __init__(self, logdir: str, saved: str | None, flags: str = ""):
        self.logdir, self.saved, self.flags, self.signum, self._old = logdir, saved, flags, None, {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)

    def _handle(self, signum, frame):
        name = signal.Signals(signum).name
        if self.signum is not None:
            _say(f"{name} again: exiting now")
            os._exit(128 + signum)  # the checkpoints on disk are whole: saves are atomic renames
        self.signum = signum
        _say(f"{name}: stopping at the next cycle boundary ({name} again to exit at once)")

    def check(self, where: str) -> None:
        """Interrupted, saying ``where`` it stopped and how to go on, if a signal came."""
        if self.signum is None:
            return
        then = (f"{self.saved} is checkpointed; resume with: python -m {PROG} --logdir {self.logdir}{self.flags} "
                "--resume"
                if self.saved else "nothing is checkpointed yet: run the command again to start over")
        raise Interrupted(f"{signal.Signals(self.signum).name} {where}; {then}", self.signum)


class TooLarge(ValueError):
    """A training state and env batch that cannot fit the devices' memory: refused in one line before anything is
    allocated or compiled."""


def check_memory(trainer, cfg: TrainConfig, runs: int = 1) -> int:
    """The bytes the training state (replay buffer, networks, optimisers) and one cycle's env states and episodes
    take, from their shapes alone; TooLarge if they exceed the memory of the devices (on a CPU, the host's
    available memory)."""
    nbytes = lambda tree: sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))
    shapes = jax.eval_shape(trainer.init, init_keys(0, runs))  # every run's, on a leading axis for several
    state = nbytes(shapes)
    envs = runs * nbytes(jax.eval_shape(trainer.reset, jax.random.PRNGKey(0)))
    episodes = nbytes(shapes.replay.episodes) * cfg.num_envs // max(trainer.capacity, 1)  # a rollout's, all runs
    need = state + envs * 2 + episodes  # the envs' states before and after a step, and one rollout's episodes
    limit, where = _memory_limit()
    if need > limit:
        raise TooLarge(f"--num-envs {cfg.num_envs} with --buffer-size {cfg.buffer_size}"
                       f"{f' and --seeds {runs}' if runs > 1 else ''} needs {need / 2**30:.1f} GiB (training "
                       f"state {state / 2**30:.1f} GiB, env states {2 * envs / 2**30:.1f} GiB), more than the "
                       f"{limit / 2**30:.1f} GiB of {where}: lower --num-envs or --buffer-size")
    return need


def _memory_limit() -> tuple[int, str]:
    """(bytes, what they are): the devices' memory, or on a CPU the host's available memory."""
    devices = jax.local_devices()
    stats = devices[0].memory_stats() if devices[0].platform != "cpu" else None
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"]) * len(devices), f"{len(devices)} {devices[0].device_kind} device(s)"
    try:
        with open("/proc/meminfo") as f:
            info = dict(line.split(":", 1) for line in f)
        return int(info["MemAvailable"].split()[0]) * 1024, "the host's available memory"
    except (OSError, KeyError, ValueError):
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "the host's memory"


class NonFinite(RuntimeError):
    """An epoch whose losses, Q values or parameters are not finite: the run stopped before its checkpoint, so
    every checkpoint on disk is finite. One-line message: the epoch, what was not finite, the last good step."""


# one jitted reduction over the parameter trees, run on the device after each epoch: a bool comes to the host
_all_finite = jax.jit(lambda tree: jnp.all(jnp.stack([jnp.isfinite(x).all() for x in jax.tree.leaves(tree)])))


def _say(text: str) -> None:
    if sharding.is_main():
        tqdm.tqdm.write(f"{PROG}: {text}", sys.stderr)  # under the progress bar, if one is shown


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


@dataclasses.dataclass
class _Outputs:
    """Where one run of the program writes: its logdir, the config saved with its checkpoints, its checkpoint
    managers, and (process 0) its metrics.jsonl and TensorBoard writer."""
    logdir: str
    config: dict
    mngr: object = None
    policy_mngr: object = None
    log: object = None
    writer: object = None


def run_dirs(logdir: str, seed: int, seeds: int = 1, labels: tuple = ()) -> list[str]:
    """The logdir of each run of a program: ``logdir`` itself for one run, else logdir/seed<N> for the seeds
    seed..seed+seeds−1, and logdir/<label>/seed<N> for each of a --vary program's ``labels`` (its values), seeds
    one too. Each is a one-run logdir: play, objects_revealed.py and --resume read it alone."""
    if labels:
        return [os.path.join(logdir, label, f"seed{seed + i}") for label in labels for i in range(seeds)]
    return [logdir] if seeds == 1 else [os.path.join(logdir, f"seed{seed + i}") for i in range(seeds)]


def run(env_cfg: EnvConfig, cfg: TrainConfig, run_cfg, on_epoch_end: Callable | None = None, env=None,
        mesh=None, perception_cfg=None, measure: Callable | None = None) -> list[dict]:
    """Train (or resume) and return the epoch records. NOT a pure jittable function: the host loop.

    ``run_cfg`` is a RunConfig (logdir, resume, init_from, keep_*, progress, max_minutes, seeds). ``mesh``
    (default: all devices) is the data mesh of sharding.py. With several processes every one runs this loop and
    takes part in the checkpoints; only process 0 writes the logs (JSONL, TensorBoard, progress).

    ``run_cfg.seeds`` K > 1 trains K learners of seeds cfg.seed.. in one compiled program (make_train's runs),
    each with its own logs and checkpoints in ``run_dirs``; the records are then those of every run, epoch by
    epoch (each has its ``seed``). ``run_cfg.vary`` trains K learners of each of its values in the program
    (job.program; the env must then be built with make_env's ``run_cfgs``, as ``env=None`` is).

    ``on_epoch_end(env, ts) -> ts`` or ``-> (ts, metrics)`` runs on the host after each epoch and its test
    rollouts (the perception loop); its metrics and its share of the epoch's time (``epoch_end_share``) are
    logged with the epoch. It takes one run's state: in a program of several runs it runs for each in turn.
    ``measure`` (perception.make_device_measure) measures every episode inside the compiled epoch instead.
    """
    prog = program(env_cfg, cfg, run_cfg)
    runs = prog.runs
    env_runs, train_runs = prog.varied
    if env is None:
        env = make_env(env_cfg, num_envs=cfg.num_envs, run_cfgs=env_runs)
    trainer = make_train(env, cfg, mesh, demo_policy=rollout.demo_policy(env, cfg), runs=runs, measure=measure,
                         run_cfgs=train_runs)
    check_memory(trainer, cfg, runs)  # before anything is allocated, written or compiled
    if run_cfg.compile_only:  # into the persistent cache (cli.compile_cache); nothing written
        with _Signals(run_cfg.logdir, None) as signals:
            _compile(trainer, trainer.init(init_keys(cfg.seed, prog.seeds, len(prog.labels) or 1)), env_cfg, cfg,
                     run_cfg, signals)
        return []
    outs = []
    for i, logdir in enumerate(run_dirs(run_cfg.logdir, cfg.seed, prog.seeds, prog.labels)):
        os.makedirs(logdir, exist_ok=True)
        # replay_shards: the device count the buffer's episode arrays are laid out for (replay.Layout)
        saved = {"env": dataclasses.asdict(prog.env[i]), "train": dataclasses.asdict(prog.train[i]),
                 "replay_shards": trainer.layout.shards}
        if perception_cfg is not None:  # the perception loop's config, restored on --resume (resume_configs)
            saved["perception"] = dataclasses.asdict(perception_cfg)
        if runs > 1:
            saved["program"] = {"runs": runs, "run": i, **({"vary": run_cfg.vary} if prog.labels else {})}
        outs.append(_Outputs(logdir, saved))
    if run_cfg.resume and runs > 1:
        _align_runs(outs)
    with contextlib.ExitStack() as stack:
        # first, so that a Ctrl-C while restoring is one line too
        again = (f" --seeds {prog.seeds}" if prog.seeds > 1 else "") + (f" --vary {run_cfg.vary}" if prog.labels
                                                                          else "")
        signals = stack.enter_context(_Signals(run_cfg.logdir, "the restored epoch" if run_cfg.resume else None,
                                               again))
        for out in outs:
            out.mngr = stack.enter_context(checkpoint.manager(out.logdir, run_cfg.keep_checkpoints))
            out.policy_mngr = stack.enter_context(checkpoint.manager(out.logdir, run_cfg.keep_policies or None,
                                                                     sub=checkpoint.POLICY))
        ts = trainer.init(init_keys(cfg.seed, prog.seeds, len(prog.labels) or 1))
        if run_cfg.resume or run_cfg.init_from:
            ts = _restore(trainer, ts, run_cfg, outs, stack, cfg.seed)
        first = outs[0].config.get("init_from", [{"epoch": 0}])[-1]["epoch"] + 1  # a stage logs from its source's next
        epoch, env_steps = _counter(ts.epoch), _counter(ts.env_steps)
        if sharding.is_main():
            for out in outs:
                out.log, out.writer = _open_logs(stack, out.logdir, epoch, env_steps, run_cfg.resume, first)
        if run_cfg.resume:
            signals.saved = f"epoch {epoch}"
        epoch_fn, compile_s = _compile(trainer, ts, env_cfg, cfg, run_cfg, signals)
        records = _epochs(epoch_fn, ts, env, env_cfg.task, prog, run_cfg, on_epoch_end, compile_s, outs, signals)
        for out in outs:
            out.mngr.wait_until_finished()
            out.policy_mngr.wait_until_finished()
    return records


def _align_runs(outs: list[_Outputs]) -> None:
    """Before --resume of several runs: a kill between their saves leaves some a step ahead; their steps after
    the newest one all of them hold are set aside (checkpoint.ASIDE, nothing deleted), so that all resume from it."""
    latest = [checkpoint.latest_epoch(out.logdir) for out in outs]
    if None in latest:
        missing = outs[latest.index(None)].logdir
        raise ValueError(f"--resume: no checkpoint in {missing}/checkpoints")
    common = min(latest)
    for out, step in zip(outs, latest):
        if step > common and checkpoint.set_aside(out.logdir, common):
            _say(f"{out.logdir}: its steps after epoch {common}, the newest all {len(outs)} runs checkpointed, "
                 f"are set aside in {os.path.join(out.logdir, checkpoint.ASIDE)}")


def _restore(trainer, ts, run_cfg, outs: list[_Outputs], stack, seed: int):
    """The state of --resume (each run's latest checkpoint) or --init-from (another run's: with several runs of
    seeds seed.., the source program's run of the same seed), on this run's shardings and laid out for its
    devices; a fine-tuning stage is recorded in each run's saved config."""
    states, shards = [], 1
    for i, out in enumerate(outs):
        target = ts if trainer.runs == 1 else run_state(ts, i)
        source = out.logdir if run_cfg.resume else run_dirs(run_cfg.init_from, seed, len(outs))[i]
        src = out.mngr if run_cfg.resume else stack.enter_context(checkpoint.manager(source, 1, read_only=True))
        step = src.latest_step()  # a tree or shapes of another version, or a damaged step: one line
        saved = checkpoint.restore(src, source, "checkpoints", step, ocp.args.Composite(
            state=ocp.args.StandardRestore(sharding.abstract(target)), config=ocp.args.JsonRestore()),
            into=" into this run's training state")
        states.append(saved["state"])
        shards = saved["config"].get("replay_shards", 1)
        # the fine-tuning stages this run started from, kept with every checkpoint it writes
        stages = saved["config"].get("init_from", [])
        if run_cfg.init_from:
            stages = stages + [{"logdir": os.path.abspath(source), "epoch": int(step)}]
        if stages:
            out.config["init_from"] = stages
    return trainer.relayout(_restack(states, ts), shards)


def _open_logs(stack, logdir: str, epoch: int, env_steps: int, resume: bool, first: int):
    """metrics.jsonl (trimmed to the restored ``epoch``: no duplicates, the other lines set aside, a gap reported)
    and the TensorBoard writer. ``first``: the first epoch this logdir logs (after the source of a fine-tuning
    stage)."""
    log_path = os.path.join(logdir, "metrics.jsonl")
    for line in checkpoint.trim_log(log_path, epoch, first).messages():
        _say(line)
    log = stack.enter_context(open(log_path, "a"))
    # TensorBoard hides the events logged after the checkpoint (steps are env steps)
    purge = env_steps + 1 if resume and epoch else None
    return log, stack.enter_context(SummaryWriter(os.path.join(logdir, "tb"), purge_step=purge))


def _compile(trainer, ts, env_cfg: EnvConfig, cfg: TrainConfig, run_cfg, signals: _Signals):
    """The epoch as a host function of compiled calls of ``--cycles-per-call`` cycles (rounded down to a divisor of
    the epoch's cycles), and its compile time.

    The compile (minutes on a CPU, so it says so) runs in a thread while this one waits for signals. The epoch
    keeps one chunk queued behind the running one and checks for a signal between them; its wait polls, so that a
    second signal is handled at once (a blocking wait would defer Python's handler to the cycle's end)."""
    k = chunk_size(trainer.cycles, run_cfg.cycles_per_call)
    starts = range(0, trainer.cycles, k)
    _say(f"compiling the training epoch ({env_cfg.task}, num_envs {cfg.num_envs}, "
         f"{jax.device_count()} {jax.devices()[0].platform} device(s))")
    t0 = time.perf_counter()
    jax.block_until_ready(ts)  # nothing of this process runs on the device while another thread compiles
    lowered = _waiting(lambda: trainer.chunk.lower(ts, 0, k), signals, "while compiling")  # tracing: seconds
    chunk = _waiting(lowered.compile, signals, "while compiling")
    outs = jax.tree.map(lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh), lowered.out_info[1],
                        chunk.output_shardings[1])
    finish = trainer.finish.lower(ts, [outs] * len(starts)).compile()
    compile_s = time.perf_counter() - t0
    _say(f"compiled in {compile_s:.0f} s; " + ("nothing written (--compile-only)" if run_cfg.compile_only else
                                                f"logs in {run_cfg.logdir}"))

    def epoch(ts, ran: Callable[[int], None] = lambda cycles: None):
        """The epoch's training and test rollouts; ``ran(k)`` after each call's k cycles have run (progress)."""
        outs, epoch = [], _counter(ts.epoch) + 1
        for start in starts:
            if outs:  # a cycle boundary: the chunk before the running one has finished
                signals.check(f"in epoch {epoch}, {start} of its {trainer.cycles} cycles in (the epoch is dropped)")
            ts, out = chunk(ts, start)
            if outs:
                _wait_ready(outs[-1])
                ran(k)
            outs.append(out)
        _wait_ready(outs[-1])
        ran(k)
        return finish(ts, outs)

    return epoch, compile_s


def _counter(x) -> int:
    """A state's epoch or env-step counter, the same in every run of a program."""
    return int(np.ravel(sharding.fetch(x))[0])


def _waiting(fn, signals: _Signals, where: str):
    """fn() in a thread, this one checking for signals meanwhile (a C++ call would defer Python's handler)."""
    box = {}
    thread = threading.Thread(target=lambda: box.update(out=_outcome(fn)), daemon=True)
    thread.start()
    while thread.is_alive():
        thread.join(0.05)
        signals.check(where)
    ok, value = box["out"]
    if not ok:
        raise value
    return value


def _outcome(fn):
    try:
        return True, fn()
    except BaseException as e:  # noqa: BLE001 - re-raised in the caller's thread
        return False, e


def _wait_ready(tree) -> None:
    """Until every array of ``tree`` is computed: a poll from 0.1 ms backing off to 5 ms, so that a cycle of
    milliseconds is not kept waiting and a long one costs few wake-ups."""
    delay = 1e-4
    while not all(x.is_ready() for x in jax.tree.leaves(tree)):
        time.sleep(delay)
        delay = min(2 * delay, 5e-3)


def _epochs(epoch_fn, ts, env, task: str, prog: Program, run_cfg, on_epoch_end, compile_s: float,
            outs: list[_Outputs], signals: _Signals) -> list[dict]:
    """The epochs from the state's own to cfg.epochs (or to --max-minutes): each compiled, then its epoch-end
    hook, and for each run (``outs``) its log line and finite check, then the checkpoints. NonFinite stops the
    program before the checkpoints of an epoch that is not finite in any run."""
    main, runs, records, cfg = sharding.is_main(), len(outs), [], prog.train[0]
    start = _counter(ts.epoch)
    # each run's newest checkpoint, all finite: the restored one (of --init-from's run for a fine-tuning stage)
    good = [f"epoch {start} in {run_cfg.init_from or out.logdir}/checkpoints" if start else None for out in outs]
    started = time.perf_counter()
    # progress in env steps of every run (training cycles, then the test rollouts), a cycle at a time: an epoch
    # on a CPU takes minutes
    per_cycle = runs * cfg.num_envs * env.episode_length
    with tqdm.tqdm(total=(cfg.epochs - start) * (cfg.n_cycles + cfg.n_test) * per_cycle, desc=f"train {task}",
                   unit=" env steps",
                   unit_scale=True, disable=not (run_cfg.progress and main), file=sys.stderr,
                   postfix=f"epoch {start + 1} of {cfg.epochs}") as bar:
        def ran(cycles: int) -> None:
            bar.update(cycles * per_cycle)
            if not paced and not bar.disable:  # the first call's pace, said once when an epoch takes minutes
                paced.append(_pace((time.perf_counter() - t0) / cycles, cfg, start))
                if paced[0]:
                    tqdm.tqdm.write(paced[0], sys.stderr)

        paced = []
        for _ in range(start, cfg.epochs):
            t0 = time.perf_counter()
            ts, metrics = epoch_fn(ts, ran)  # n_cycles of training, then the epoch's test rollouts
            metrics = sharding.fetch(metrics)  # blocks until the epoch is done
            seconds = time.perf_counter() - t0
            ts, extras = _epoch_end(on_epoch_end, env, ts, seconds, runs)
            states = [ts] if runs == 1 else [run_state(ts, i) for i in range(runs)]
            recs = []
            for i, (out, ts_i, extra) in enumerate(zip(outs, states, extras)):
                m_i = metrics if runs == 1 else {k: v[i] for k, v in metrics.items()}
                rec = {**epoch_record(ts_i, m_i, seconds, cfg, env.episode_length), **extra}
                if runs > 1:  # the program's time is every run's: its env steps/s is runs × each run's
                    rec.update(seed=prog.train[i].seed, runs=runs)
                if not records and (start == 0 or run_cfg.init_from):
                    rec["compile_s"] = compile_s
                if main:  # the line goes first: a kill before the checkpoint completes leaves a line trim_log moves
                    _log(out.log, out.writer, rec)
                recs.append(rec)
            for out, ts_i, rec, ok in zip(outs, states, recs, good):
                _check_finite(ts_i, rec, ok, out.logdir)  # the lines stay, as evidence; no checkpoint
            for i, (out, ts_i, rec) in enumerate(zip(outs, states, recs)):
                _save(out, rec["epoch"], ts_i)
                good[i] = f"epoch {rec['epoch']} in {out.logdir}/checkpoints"
            epoch = recs[0]["epoch"]
            signals.saved = f"epoch {epoch}"
            if epoch < cfg.epochs:  # a signal during the epoch's end: it is logged and checkpointed first
                signals.check(f"after epoch {epoch} of {cfg.epochs}")
            mean = lambda k: np.mean([r[k] for r in recs])
            bar.set_postfix_str(f"epoch {min(epoch + 1, cfg.epochs)} of {cfg.epochs}, last: success "
                                f"{mean('success_rate'):.2f}, return {mean('return'):.1f}")
            for rec in recs:
                _warn_overflow(rec, env, main)
            records += recs
            if run_cfg.max_minutes is not None and time.perf_counter() - started > 60 * run_cfg.max_minutes:
                if main and epoch < cfg.epochs:
                    tqdm.tqdm.write(f"{PROG}: --max-minutes {run_cfg.max_minutes:g} reached after epoch "
                                    f"{epoch} of {cfg.epochs}; --resume continues", sys.stderr)
                break
    if main:
        _iteration_limits(records)
    return records


def _pace(cycle_s: float, cfg: TrainConfig, start: int) -> str | None:
    """A note of how long an epoch and the run will take at the first cycle's pace, if an epoch takes more than 5
    minutes (the README's job on a 2-core CPU: about half an hour), and what shrinks it; else None."""
    epoch_min = cycle_s * (cfg.n_cycles + cfg.n_test) / 60
    if epoch_min <= 5:
        return None
    hours = epoch_min * (cfg.epochs - start) / 60
    return (f"note: at this pace an epoch ({cfg.n_cycles} cycles) takes about {epoch_min:.0f} min and the run's "
            f"{cfg.epochs - start} epochs about {hours:.1f} h on this {jax.devices()[0].platform}; fewer --n-cycles "
            "or --num-envs shrink an epoch, --recipe cpu-first-look logs a first epoch within minutes on 2 cores, "
            "and a GPU runs the job far faster (docs/usage.md)")


def _iteration_limits(records: list[dict]) -> None:
    """One line for the run, where MuJoCo Warp's solver or line search hit its iteration limit (the env counts
    them per step, train/env/solver_limit and ls_limit; its kernels no longer print them): such a step ends on an
    unconverged solve, as MuJoCo C does at its cap."""
    share = lambda k: [r.get(f"train/env/{k}", 0.0) for r in records]
    solver, ls = share("solver_limit"), share("ls_limit")
    if records and (max(solver) > 0 or max(ls) > 0):
        tqdm.tqdm.write(f"note: MuJoCo Warp's solver hit its iteration limit in {np.mean(solver):.2%} of training "
                        f"env steps and a line search in {np.mean(ls):.2%} (epochs {records[0]['epoch']}-"
                        f"{records[-1]['epoch']}; --solver-iterations / --ls-iterations raise them)", sys.stderr)


def _check_finite(ts, rec: dict, good, logdir: str) -> None:
    """NonFinite unless the epoch's losses and Q values (``rec``) and the actor and critic parameters (one jitted
    reduction) are all finite; ``good`` names the newest checkpoint (all finite), None where there is none."""
    bad = [k for k in LOSSES + BC_LOSSES if k in rec and not np.isfinite(rec[k])]
    if not bool(sharding.fetch(_all_finite((ts.actor_params, ts.critic_params)))):
        bad.append("the actor or critic parameters")
    if bad:
        last = f"the last good checkpoint is {good}" if good else f"{logdir}/checkpoints holds no earlier one"
        raise NonFinite(f"epoch {rec['epoch']} is not finite ({', '.join(bad)}): stopped without its checkpoint; "
                        f"{last}")


def _warn_overflow(rec: dict, env, main: bool) -> None:
    overflow = max(rec.get("train/env/overflow", 0.0), rec.get("test/env/overflow", 0.0))
    if overflow > 0 and main:  # Warp dropped contacts or rows; those episodes never reached the buffer
        tqdm.tqdm.write(f"warning: {overflow:.2%} of env steps overflowed MuJoCo Warp's budget (nconmax "
                        f"{env.nconmax}, njmax {env.njmax} per env): raise --nconmax / --njmax", sys.stderr)


def _restack(states: list, like):
    """The program's state of its runs' one-run ``states``, laid out as ``like`` (the program's state) is."""
    if len(states) == 1:
        return states[0]
    return jax.device_put(stack_runs(states), jax.tree.map(lambda x: x.sharding, like))


def _epoch_end(on_epoch_end, env, ts, seconds: float, runs: int = 1):
    """(ts, [metrics of each run]) after the epoch-end hook, which takes one run's state: each run of a program in
    turn, or the program's state where the hook has that many ``runs`` (then it returns every run's metrics). Its
    time and share of the epoch (all runs' hooks) are among the metrics."""
    if on_epoch_end is None:
        return ts, [{}] * runs
    t1 = time.perf_counter()
    if runs > 1 and getattr(on_epoch_end, "runs", 1) == runs:  # a hook of the whole program (PerceptionLoop's)
        ts, extras = on_epoch_end(env, ts)
    else:
        states, extras = [], []
        for i in range(runs):
            out = on_epoch_end(env, ts if runs == 1 else run_state(ts, i))
            ts_i, extra = out if isinstance(out, tuple) else (out, {})  # (ts, metrics to log)
            states.append(ts_i)
            extras.append(extra)
        ts = _restack(states, ts)
    hook_s = time.perf_counter() - t1
    return ts, [{**extra, "epoch_end_s": hook_s, "epoch_end_share": hook_s / (seconds + hook_s)} for extra in extras]


def _log(log, writer, rec: dict) -> None:
    log.write(json.dumps(rec) + "\n")
    log.flush()
    os.fsync(log.fileno())
    for k, v in rec.items():
        if k != "epoch" and np.isfinite(v):
            writer.add_scalar(k, v, rec["env_steps"])


def _save(out: _Outputs, epoch: int, ts) -> None:
    """A run's full checkpoint, then its policy alone: a kill between the two leaves the policy one epoch behind,
    never ahead."""
    out.mngr.save(epoch, args=ocp.args.Composite(state=ocp.args.StandardSave(ts),
                                                 config=ocp.args.JsonSave(out.config)))
    out.policy_mngr.save(epoch, args=ocp.args.Composite(state=ocp.args.StandardSave(PolicyState.of(ts)),
                                                        config=ocp.args.JsonSave(out.config)))
    checkpoint.release_host_memory()
    if sharding.is_main():
        checkpoint.empty_trash(out.logdir)
