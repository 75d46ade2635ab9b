"""Checkpoint I/O of train runs: orbax managers, the saved configs, the policy-only copies, export and load.

A run's logdir holds ``checkpoints/<epoch>`` (the whole TrainingState, replay buffer included, and the configs,
so that ``--resume`` behaves identically) and ``policy/<epoch>`` (PolicyState and configs alone, 0.6 MB on
multi, what ``load_checkpoint`` needs to act). docs/reliability.md says how a kill at any point leaves both.
NOT a jittable module: host I/O between compiled epochs.
"""
from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import json
import logging
import os
import re
import shlex
import shutil
import sys
from typing import Any, NamedTuple, Optional

import jax
import orbax.checkpoint as ocp

from mjx_declutter import cli, rollout
from mjx_declutter.config import EnvConfig
from mjx_declutter.ddpg_her import PolicyState, TrainConfig, make_networks, make_train
from mjx_declutter.networks import Normaliser
from mjx_declutter.env import make_env
from mjx_declutter.perception import PerceptionConfig

ASIDE = "set-aside"  # logdir/set-aside: where `move_aside` tells the user to move the steps past a damaged one
TRASH = "deleted"  # checkpoints/deleted: old steps are renamed here (atomic), then removed (docs/reliability.md)


class CheckpointError(ValueError):
    """A checkpoint that this code cannot restore (another version or config, or damaged); one-line message."""


class DamagedCheckpoint(CheckpointError):
    """A step of logdir/``sub`` that does not restore (damaged files, or a tree this version cannot read);
    ``intact``: the newest older step there that restores the same way, None where none does."""

    def __init__(self, message: str, logdir: str, sub: str, step: int, intact: Optional[int]):
        super().__init__(message)
        self.logdir, self.sub, self.step, self.intact = logdir, sub, step, intact


POLICY = "policy"  # logdir/policy: each epoch's PolicyState and configs alone (load_checkpoint)


def manager(logdir: str, keep: Optional[int], read_only: bool = False, sub: str = "checkpoints"):
    """Orbax writes each step into ``<step>.orbax-checkpoint-tmp`` and renames it when complete, so a killed save
    leaves no step behind; cleanup_tmp_directories removes such leftovers. Old steps are renamed into TRASH
    rather than deleted file by file, so a kill during the deletion never leaves a half-deleted step either."""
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
    logger = logging.getLogger("absl")
    drop = lambda record: not str(record.msg).startswith(prefix)  # noqa: E731
    logger.addFilter(drop)
    try:
        yield
    finally:
        logger.removeFilter(drop)


def restore(mngr, logdir: str, sub: str, step: int, args, into: str = ""):
    """``mngr.restore(step, args=args)``, or DamagedCheckpoint with one line: the step, what it was restored
    ``into``, the cause, and the newest older step that restores with the same ``args``."""
    _drop_restore_noise()
    try:
        return mngr.restore(step, args=args)
    except Exception as e:  # noqa: BLE001 - whatever orbax or TensorStore raise: one line, no traceback
        reason = _reason(e)
    intact = next((s for s in sorted(mngr.all_steps(), reverse=True) if s < step and _restores(mngr, s, args)), None)
    found = f"the newest step that restores is {intact}" if intact is not None else "no older step restores either"
    raise DamagedCheckpoint(f"cannot restore checkpoint {step} in {logdir}/{sub}{into} ({reason}): damaged or "
                            f"written by another version; {found}", logdir, sub, step, intact)


def _restores(mngr, step: int, args) -> bool:
    try:
        mngr.restore(step, args=args)
        return True
    except Exception:  # noqa: BLE001 - any failure: not intact
        return False


def _reason(e: BaseException) -> str:
    """``Type: reading array 'NAME': cause`` in one short line. Orbax wraps TensorStore's error in one whose message
    ends with 1-2 kB of spec; the innermost exception names the array, and its last ``"...": `` part the root cause."""
    while e.__cause__ is not None or (e.__context__ is not None and not e.__suppress_context__):
        e = e.__cause__ or e.__context__
    text = " ".join(str(e).split(" [tensorstore_spec")[0].split(". See full TensorStore")[0].split())
    array = re.search(r'Error reading "([^"/]+)/', text)
    cause = text.split('": ')[-1]  # TensorStore chains 'context "path": cause'
    return f"{type(e).__name__}: {f'reading array {array[1]!r}: ' if array else ''}{cause}"[:200]


def _drop_restore_noise() -> None:
    """After a failed restore, TensorStore reads still in flight end on that restore's closed asyncio loop, and
    Python prints each as an unraisable ``RuntimeError: Event loop is closed`` traceback; asyncio may also log
    "Task exception was never retrieved". Drop those two, and only those, for the rest of the process."""
    if getattr(sys.unraisablehook, "drops_closed_loop", False):
        return
    previous = sys.unraisablehook

    def hook(unraisable):
        if not (isinstance(unraisable.exc_value, RuntimeError) and str(unraisable.exc_value) == "Event loop is closed"):
            previous(unraisable)

    hook.drops_closed_loop = True
    sys.unraisablehook = hook
    logging.getLogger("asyncio").addFilter(lambda r: not str(r.msg).startswith("Task exception was never retrieved"))


def empty_trash(logdir: str) -> None:
    for sub in ("checkpoints", POLICY):
        shutil.rmtree(os.path.join(logdir, sub, TRASH), ignore_errors=True)


def release_host_memory() -> None:
    """Return freed heap pages to the OS (glibc ``malloc_trim``; a no-op without glibc).

    Each orbax save allocates and frees host buffers from tensorstore's threads; glibc keeps the freed pages,
    so host RSS rose about 1 MB per epoch on the CPU long run. Trimming after each save takes ~190 MB off the
    level and halves the rise (bench/RESULTS.md, "Long run, CPU stand-in").
    """
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (AttributeError, OSError):
        pass


DROPPED = ".dropped"  # metrics.jsonl.dropped: every line trim_log took out of metrics.jsonl, appended, never rewritten


class Trim(NamedTuple):
    """What `trim_log` did to a log: the lines it moved to ``side`` (``damaged``: torn, unreadable or out of
    order; ``past``: of epochs after the restored one) and the epochs first..restored it holds no line for."""
    path: str
    side: str
    epoch: int
    damaged: int
    past: int
    missing: list[int]

    def messages(self) -> list[str]:
        """One line for the lines moved, one for a gap; none for a log that was whole."""
        out, parts = [], []
        if self.damaged:
            parts.append(f"{self.damaged} torn, unreadable or out of order")
        if self.past:
            after = f"the restored epoch {self.epoch}" if self.epoch else "the start (no checkpoint)"
            parts.append(f"{self.past} of epochs after {after}")
        if parts:
            out.append(f"warning: moved {self.damaged + self.past} line(s) of {self.path} to {self.side} "
                       f"({', '.join(parts)})")
        if self.missing:
            out.append(f"warning: {self.path} has no line for epoch(s) {_epochs(self.missing)} (checkpoint "
                       f"{self.epoch} restored): the gap stays, and the run appends from epoch {self.epoch + 1}")
        return out


def _record_epoch(line: bytes) -> Optional[int]:
    """The epoch of one whole JSONL record line (newline-terminated, a JSON object with an int epoch >= 1), else
    None (a torn line, what a kill inside the write leaves, or garbage)."""
    if not line.endswith(b"\n"):
        return None
    try:
        epoch = json.loads(line).get("epoch")
    except (ValueError, AttributeError):  # not JSON, or JSON but not an object
        return None
    return epoch if isinstance(epoch, int) and not isinstance(epoch, bool) and epoch >= 1 else None


def _sort_lines(path: str, epoch: float):
    """(kept, moved, damaged): the lines of ``path`` (bytes) whose epochs rise and are <= ``epoch``; the others,
    in their order; how many of those are no record or do not rise (the rest are past ``epoch``)."""
    kept, moved, damaged, last = [], [], 0, 0
    if os.path.exists(path):
        with open(path, "rb") as f:
            lines = f.readlines()
        for line in lines:
            e = _record_epoch(line)
            if e is None or e <= last or e > epoch:
                moved.append(line)
                damaged += e is None or e <= last
            else:
                kept.append(line)
                last = e
    return kept, moved, damaged


def trim_log(path: str, epoch: int, first: int = 1) -> Trim:
    """Keep the JSONL lines of epochs first..``epoch`` (the restored checkpoint's) and move every other line,
    appended and fsynced, to ``path + DROPPED``: a log line is evidence, and is never deleted.

    A line is written before its epoch's checkpoint, so a kill between the two leaves a line past the checkpoint,
    and a kill inside the write a torn last line; the resumed run writes both epochs again. A line that does not
    parse, or whose epoch does not rise, is moved too, and the valid lines after it are kept. Epochs of
    first..``epoch`` that the log lacks stay missing (reported in `Trim`): the resumed run appends epoch+1 next.
    """
    kept, moved, damaged = _sort_lines(path, epoch)
    side = path + DROPPED
    if moved:  # the side file first: a kill between the two writes doubles a line there and loses none
        with open(side, "ab") as f:
            f.writelines(line if line.endswith(b"\n") else line + b"\n" for line in moved)
            f.flush()
            os.fsync(f.fileno())
        tmp = path + ".tmp"
        with open(tmp, "wb") as f:
            f.writelines(kept)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    logged = {_record_epoch(line) for line in kept}
    missing = [e for e in range(first, epoch + 1) if e not in logged]
    return Trim(path, side, epoch, damaged, len(moved) - damaged, missing)


def export_policy(logdir: str, epoch: int, abstract, out: str) -> str:
    """Copies one full checkpoint's policy (`PolicyState`) and config into ``out``/policy/<epoch>, the layout
    `load_checkpoint` reads alone; ``abstract`` is the run's TrainState shape. Returns that folder.
    For an epoch whose policy step was rotated out or never written (runs before --keep-policies)."""
    if epoch in saved_epochs(out, POLICY):
        raise ValueError(f"{out}/{POLICY} already holds epoch {epoch}; choose another folder")
    with manager(logdir, 1, read_only=True) as src:
        saved = restore(src, logdir, "checkpoints", epoch, ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), config=ocp.args.JsonRestore()))
    with manager(out, None, sub=POLICY) as dst:
        dst.save(epoch, args=ocp.args.Composite(state=ocp.args.StandardSave(PolicyState.of(saved["state"])),
                                                config=ocp.args.JsonSave(saved["config"])))
        dst.wait_until_finished()
    return os.path.join(out, POLICY, str(epoch))


def logged_epoch(logdir: str) -> int:
    """The epoch of the last record in logdir's metrics.jsonl that `trim_log` would keep; 0 where it holds none."""
    kept, _, _ = _sort_lines(os.path.join(logdir, "metrics.jsonl"), float("inf"))
    return _record_epoch(kept[-1]) if kept else 0


def latest_epoch(logdir: str, sub: str = "checkpoints") -> Optional[int]:
    """The epoch of the newest checkpoint in logdir/``sub``, or None."""
    epochs = saved_epochs(logdir, sub)
    return epochs[-1] if epochs else None


def saved_epochs(logdir: str, sub: str = "checkpoints") -> list[int]:
    """The epochs of the checkpoints in logdir/``sub``, oldest first."""
    if not os.path.isdir(os.path.join(logdir, sub)):
        return []
    with manager(logdir, 1, read_only=True, sub=sub) as mngr:
        return sorted(mngr.all_steps())


def _aside(logdir: str, keep: int) -> list[tuple[str, str]]:
    """(step directory, its place in logdir/ASIDE) for every step after epoch ``keep``, checkpoints and policies."""
    return [(os.path.join(logdir, sub, str(s)), os.path.join(logdir, ASIDE, f"{sub}-{s}"))
            for sub in ("checkpoints", POLICY) for s in saved_epochs(logdir, sub) if s > keep]


def move_aside(logdir: str, keep: int) -> str:
    """The shell command that moves every step after epoch ``keep`` (full checkpoints and policies) into
    logdir/ASIDE, so that ``keep`` is the newest step left: the one --resume continues from."""
    moves = [f"mv {shlex.quote(src)} {shlex.quote(dst)}" for src, dst in _aside(logdir, keep)]
    return " && ".join([f"mkdir -p {shlex.quote(os.path.join(logdir, ASIDE))}", *moves])


def set_aside(logdir: str, keep: int) -> int:
    """Do what ``move_aside`` says (nothing is deleted); the number of step directories moved."""
    moves = _aside(logdir, keep)
    for src, dst in moves:
        os.makedirs(os.path.dirname(dst), exist_ok=True)
        n, free = 1, dst
        while os.path.exists(free):  # set aside before: keep both
            n, free = n + 1, f"{dst}.{n + 1}"
        os.replace(src, free)
    return len(moves)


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
    with manager(logdir, 1, read_only=True, sub=sub) as mngr:
        step = mngr.latest_step() if epoch is None else epoch
        saved = restore(mngr, logdir, sub, step, ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]
    try:
        configs = (_config_from(EnvConfig, {**LEGACY_ENV_DEFAULTS, **saved["env"]}),
                   _config_from(TrainConfig, saved["train"]))
        if not with_perception:
            return configs
        perception = (dataclasses.asdict(_config_from(PerceptionConfig,
                                                      {**LEGACY_PERCEPTION_DEFAULTS, **saved["perception"]}))
                      if "perception" in saved else dict(LEGACY_PERCEPTION_DEFAULTS))
        return (*configs, perception)
    except Exception as e:  # whatever the dataclasses raise: one line, no traceback
        raise CheckpointError(f"checkpoint {step} in {logdir}/{sub} has a config this version cannot use "
                              f"({type(e).__name__}: {e}); resume it with the version that wrote it or "
                              "choose another --logdir") from None


class Checkpoint(NamedTuple):
    """What `load_checkpoint` read: the run's env and train config, its policy, and the epoch it is from."""
    env: Any
    train_cfg: Any
    policy: Any
    epoch: int


def load_checkpoint(logdir: str, epoch: int | None = None) -> Checkpoint:
    """The newest epoch of a train logdir, or ``epoch``, as a `Checkpoint`. NOT jittable (host).

    Reads logdir/policy (the actor and normalisers alone) where it holds that epoch, or where the logdir has no
    full checkpoints (a copy of logdir/policy from another machine); else restores the full checkpoint.
    ValueError, naming the epochs there are, if neither holds ``epoch``."""
    sub, epoch = _holder(logdir, epoch)
    env_cfg, train_cfg = saved_configs(logdir, sub=sub, epoch=epoch)
    env = make_env(env_cfg)
    abstract = _policy_shape(env, train_cfg) if sub == POLICY else train_state_shape(env_cfg, train_cfg)
    with manager(logdir, 1, read_only=True, sub=sub) as mngr:
        ts = restore(mngr, logdir, sub, epoch, ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
    return Checkpoint(env, train_cfg, PolicyState.of(ts["state"]), epoch)


def _holder(logdir: str, epoch: int | None) -> tuple[str, int]:
    """(sub-folder, epoch) that load_checkpoint reads: logdir/policy where it holds the epoch (newest: None) or
    where there are no full checkpoints, else logdir/checkpoints. ValueError naming the epochs there are."""
    full, small = saved_epochs(logdir), saved_epochs(logdir, POLICY)
    if not full and not small:
        raise ValueError(f"no checkpoint in {logdir}/checkpoints or {logdir}/{POLICY} (--checkpoint takes a "
                         "train run's logdir)")
    if epoch is None:
        epoch = max(full + small)
    if epoch not in full + small:
        raise ValueError(f"{logdir} holds no epoch {epoch} (policies: epochs {_epochs(small)}; full checkpoints: "
                         f"epochs {_epochs(full)})")
    return (POLICY if epoch in small else "checkpoints"), epoch


def measured_count(logdir: str, epoch: int | None = None) -> str | None:
    """The count source whose count a run's measured episodes began with (set_contours after reset, so the
    policy saw it): the saved PerceptionConfig's count_source when perception ran and the env did not count for
    itself (ray_count); None otherwise, and for a checkpoint with no saved perception section (a run without the
    perception loop saves none). An evaluation gives the policy the same (rollout's ``start_count``)."""
    sub, epoch = _holder(logdir, epoch)
    env_cfg, _, seen = saved_configs(logdir, with_perception=True, sub=sub, epoch=epoch)
    return seen["count_source"] if seen.get("perceive", False) and not env_cfg.ray_count else None


def _policy_shape(env, train_cfg: TrainConfig) -> PolicyState:
    """A run's PolicyState as shapes alone, without building its learner."""
    nets = make_networks(env, train_cfg)
    og0 = jax.numpy.zeros((env.obs_size + env.goal_size,))
    return jax.eval_shape(lambda: PolicyState(actor_params=nets.actor.init(jax.random.PRNGKey(0), og0)["params"],
                                              obs_norm=Normaliser.create(env.obs_size),
                                              goal_norm=Normaliser.create(env.goal_size)))


def train_state_shape(env_cfg: EnvConfig, train_cfg: TrainConfig):
    """A run's TrainingState as shapes alone (what orbax restores a full checkpoint onto)."""
    env = make_env(env_cfg, num_envs=train_cfg.num_envs)
    trainer = make_train(env, train_cfg, demo_policy=rollout.demo_policy(env, train_cfg))
    return jax.eval_shape(trainer.init, jax.random.PRNGKey(0))


def export(logdir: str, epoch: int, out: str) -> str:
    """The epoch's policy as OUT/policy/<epoch> (the layout load_checkpoint reads alone), copied from its policy
    step where the run kept one, else taken out of its full checkpoint. Returns that folder."""
    if epoch in saved_epochs(logdir, POLICY):
        dest = os.path.join(out, POLICY, str(epoch))
        if os.path.exists(dest):
            raise ValueError(f"{dest} already exists; choose another folder")
        shutil.copytree(os.path.join(logdir, POLICY, str(epoch)), dest)
        return dest
    env_cfg, train_cfg = saved_configs(logdir, epoch=epoch)
    return export_policy(logdir, epoch, train_state_shape(env_cfg, train_cfg), out)


def _epochs(epochs: list[int]) -> str:
    """[1, 2, 3, 7] -> '1-3, 7'; [] -> 'none'."""
    runs = []
    for e in epochs:
        if runs and e == runs[-1][1] + 1:
            runs[-1][1] = e
        else:
            runs.append([e, e])
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs) or "none"
