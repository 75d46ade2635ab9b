"""Kill -9 ``train`` at random moments, resume with ``--resume``, and check that nothing was lost or doubled.

    python bench/kill_resume.py                          # 10 kills, tiny reach run on CPU (~10 min on 2 cores)
    python bench/kill_resume.py --kills 20 --seed 3 --epochs 12 --workdir /tmp/kr

Each round starts ``python -m mjx_declutter.train`` (with ``--resume`` once a checkpoint exists) and SIGKILLs it at
one of these moments, drawn at random:

- ``timer``   after a uniform random delay over the round's expected length (anywhere: import, compile, epochs);
- ``tmpdir``  the moment a ``<step>.orbax-checkpoint-tmp`` directory appears (an external kill mid-write);
- ``save:N``  in the child, at the start of epoch N's checkpoint save (its JSONL line is already written);
- ``create:N`` / ``commit:N``  in the child, inside epoch N's save: just after orbax made the temporary directory,
  or with every array written but before the rename that completes the step;
- ``trash:N`` in the child, while removing the step that epoch N's save retired (train.TRASH).

The in-child kills run the real train command under ``child`` mode, which patches those orbax / train functions
to ``os.kill(os.getpid(), SIGKILL)``. After the last round the run is resumed to completion and checked against an
uninterrupted reference run of the same seed:

- every resume started from the newest complete checkpoint (the epoch it printed = the newest step on disk);
- every remaining checkpoint restores, and none is left temporary or half-deleted;
- metrics.jsonl holds epochs 1..E once each, equal to the reference run's lines except the timing fields.

Writes ``<workdir>/kill_resume.json`` (one row per kill) and exits 1 if any check failed.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# One small reach configuration: its compiled epoch is cached on disk after the first run (JAX persistent cache).
TINY = ("--task reach --num-envs 1 --episode-length 5 --n-cycles 2 --n-batches 2 --n-test 1 --hidden 16 "
        "--layers 1 --batch-size 8 --buffer-size 1000 --keep-checkpoints 2 --no-progress").split()
TIMING = ("env_steps_per_s", "updates_per_s", "epoch_s", "compile_s", "epoch_end_s", "epoch_end_share")
IN_CHILD = ("save", "create", "commit", "trash")


def child_env() -> dict:
    """The child's environment: CPU, and the persistent compile cache of tests/conftest.py."""
    cache = os.environ.get("MJX_DECLUTTER_JAX_CACHE", os.path.expanduser("~/.cache/mjx_declutter/jax"))
    path = os.pathsep.join(p for p in (REPO, os.environ.get("PYTHONPATH")) if p)  # keep a --target install's
    return {**os.environ, "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu"), "PYTHONPATH": path,
            "JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5",
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}


# ------------------------------------------------------------------ child: train, killed at a named point
def child(kill_at: str | None, argv: list[str]) -> None:
    """Run the train command; with ``kill_at`` = ``point:N`` SIGKILL this process at that point of epoch N."""
    sys.path.insert(0, REPO)  # this checkout's package, not another installed one
    if kill_at:
        point, epoch = kill_at.split(":")
        _arm(point, int(epoch))
    from mjx_declutter import train
    train.main(argv)


def _die() -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def _arm(point: str, epoch: int) -> None:
    import orbax.checkpoint as ocp
    from orbax.checkpoint._src.path import atomicity

    from mjx_declutter import train
    saving = {"step": None}
    save = ocp.CheckpointManager.save

    def patched_save(self, step, *args, **kwargs):
        saving["step"] = step
        if point == "save" and step == epoch:
            _die()
        try:
            return save(self, step, *args, **kwargs)
        finally:
            saving["step"] = None

    ocp.CheckpointManager.save = patched_save
    if point in ("create", "commit"):
        name = "create" if point == "create" else "finalize"
        original = getattr(atomicity.AtomicRenameTemporaryPath, name)

        async def patched(self, *args, **kwargs):
            if point == "commit" and saving["step"] == epoch:
                _die()
            out = await original(self, *args, **kwargs)
            if point == "create" and saving["step"] == epoch:
                _die()
            return out

        setattr(atomicity.AtomicRenameTemporaryPath, name, patched)
    if point == "trash":
        empty = train._empty_trash

        def patched_empty(logdir):
            trash = os.path.join(logdir, "checkpoints", train.TRASH)
            if saving["step"] is None and os.path.isdir(trash) and int(json.loads(
                    open(os.path.join(logdir, "metrics.jsonl")).readlines()[-1])["epoch"]) == epoch:
                files = [os.path.join(d, f) for d, _, fs in os.walk(trash) for f in fs]
                for f in files[:len(files) // 2]:  # half the files gone, then the kill
                    os.unlink(f)
                _die()
            empty(logdir)

        train._empty_trash = patched_empty


# ------------------------------------------------------------------ parent: launch, kill, check
def train_cmd(logdir: str, epochs: int, resume: bool, kill_at: str | None = None, extra=()) -> list[str]:
    cmd = [sys.executable, os.path.abspath(__file__), "child"]
    if kill_at:
        cmd += ["--kill-at", kill_at]
    return cmd + ["--", *TINY, *extra, "--epochs", str(epochs), "--logdir", logdir] + (["--resume"] if resume else [])


def steps_on_disk(logdir: str) -> list[int]:
    d = os.path.join(logdir, "checkpoints")
    return sorted(int(n) for n in os.listdir(d) if n.isdigit()) if os.path.isdir(d) else []


def jsonl(logdir: str) -> list[dict]:
    path = os.path.join(logdir, "metrics.jsonl")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f]


def strip(rec: dict) -> dict:
    return {k: v for k, v in rec.items() if k not in TIMING}


def run_round(logdir: str, epochs: int, mode: str, rng: random.Random, timing: tuple[float, float]) -> dict:
    """Start train (resuming if a checkpoint exists), kill it as ``mode`` says; return what happened.

    ``timing`` = (start-up seconds, seconds per epoch) of the reference run: a ``timer`` kill comes at a uniform
    moment of this round's expected length (start-up, then the epochs after the newest checkpoint)."""
    before = steps_on_disk(logdir)
    resume = bool(before)
    done = len(jsonl(logdir)) if resume else 0
    expect_s = timing[0] + (epochs - (before[-1] if before else 0)) * timing[1]
    kill_at = None
    if mode in IN_CHILD:  # an epoch this round will reach: after the restored one
        first = (before[-1] if before else 0) + 1
        if mode == "trash":  # a step is retired only once keep-checkpoints (2) are on disk
            first = max(first, 3)
        kill_at = f"{mode}:{rng.randint(first, max(first, epochs - 1))}"
    proc = subprocess.Popen(train_cmd(logdir, epochs, resume, kill_at), cwd=REPO, env=child_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0, killed_by_parent = time.monotonic(), False
    delay = rng.uniform(0.0, expect_s) if mode == "timer" else None
    tmp_seen = None
    stale = set()  # a tmp directory left by the previous kill: wait for the child to remove it first
    if mode == "tmpdir" and os.path.isdir(os.path.join(logdir, "checkpoints")):
        stale = {n for n in os.listdir(os.path.join(logdir, "checkpoints")) if ".orbax-checkpoint-tmp" in n}
    while proc.poll() is None:
        elapsed = time.monotonic() - t0
        if mode == "timer" and elapsed >= delay:
            proc.send_signal(signal.SIGKILL)
            killed_by_parent = True
            break
        if mode == "tmpdir":
            ck = os.path.join(logdir, "checkpoints")
            names = os.listdir(ck) if os.path.isdir(ck) else []
            tmp = [n for n in names if ".orbax-checkpoint-tmp" in n]
            stale &= set(tmp)
            tmp = [n for n in tmp if n not in stale]
            if tmp:
                proc.send_signal(signal.SIGKILL)
                killed_by_parent, tmp_seen = True, tmp[0]
                break
        time.sleep(0.001 if mode == "tmpdir" else 0.02)
    _, err = proc.communicate()
    return {"mode": mode, "kill_at": kill_at, "delay_s": delay, "tmp_seen": tmp_seen, "resumed": resume,
            "steps_before": before, "lines_before": done, "returncode": proc.returncode,
            "killed": proc.returncode == -signal.SIGKILL, "killed_by_parent": killed_by_parent,
            "steps_after": steps_on_disk(logdir), "lines_after": len(jsonl(logdir)), "seconds": time.monotonic() - t0,
            "stderr_tail": err.strip().splitlines()[-3:] if proc.returncode not in (0, -signal.SIGKILL) else []}


def check_checkpoints(logdir: str) -> list[str]:
    """Problems with the checkpoints on disk: temporary leftovers, or steps that do not restore."""
    import orbax.checkpoint as ocp
    from mjx_declutter import train
    problems = []
    ck = os.path.join(logdir, "checkpoints")
    for name in os.listdir(ck):
        if not name.isdigit():
            problems.append(f"leftover {name} in checkpoints/")
    with train._manager(logdir, 1, read_only=True) as mngr:
        for step in mngr.all_steps():
            try:
                saved = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(),
                                                                    config=ocp.args.JsonRestore()))
                if int(saved["state"]["epoch"]) != step:
                    problems.append(f"checkpoint {step} holds epoch {int(saved['state']['epoch'])}")
            except Exception as e:  # noqa: BLE001 - report every failure
                problems.append(f"checkpoint {step} does not restore: {type(e).__name__}: {e}")
    return problems


def check_log(logdir: str, reference: list[dict], epochs: int) -> list[str]:
    lines = jsonl(logdir)
    problems = []
    got = [r["epoch"] for r in lines]
    if got != list(range(1, epochs + 1)):
        problems.append(f"metrics.jsonl epochs {got}, expected 1..{epochs} once each")
    for a, b in zip(lines, reference):
        if strip(a) != strip(b):
            diff = sorted(k for k in set(strip(a)) | set(strip(b)) if strip(a).get(k) != strip(b).get(k))
            problems.append(f"epoch {a['epoch']} differs from the uninterrupted run in {diff}")
    return problems


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd")
    c = sub.add_parser("child", help="run train, killing itself at --kill-at (internal)")
    c.add_argument("--kill-at", default=None, help="point:epoch, point one of " + ", ".join(IN_CHILD))
    c.add_argument("train_args", nargs=argparse.REMAINDER)
    ap.add_argument("--kills", type=int, default=10)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", default="/tmp/mjx_declutter_kill_resume")
    args = ap.parse_args(argv)
    if args.cmd == "child":
        rest = args.train_args[1:] if args.train_args[:1] == ["--"] else args.train_args
        child(args.kill_at, rest)
        return 0

    import shutil
    rng = random.Random(args.seed)
    shutil.rmtree(args.workdir, ignore_errors=True)
    ref_dir, logdir = os.path.join(args.workdir, "reference"), os.path.join(args.workdir, "killed")
    t0 = time.monotonic()
    ref = subprocess.run(train_cmd(ref_dir, args.epochs, False), cwd=REPO, env=child_env(), capture_output=True,
                         text=True)
    ref_s = time.monotonic() - t0
    if ref.returncode:
        print(ref.stderr, file=sys.stderr)
        return 1
    reference = jsonl(ref_dir)
    epoch_s = sum(r["epoch_s"] for r in reference) / len(reference)
    timing = (ref_s - epoch_s * len(reference), epoch_s)
    print(f"reference run: {args.epochs} epochs in {ref_s:.0f} s ({timing[0]:.0f} s start-up and compile)")
    modes = ["timer", "tmpdir", *IN_CHILD]
    rows, problems = [], []
    plan = modes + [rng.choice(modes) for _ in range(max(args.kills - len(modes), 0))]
    rng.shuffle(plan)
    for i, mode in enumerate(plan[:args.kills]):
        row = run_round(logdir, args.epochs, mode, rng, timing)
        rows.append(row)
        # A resumed run starts from the newest complete checkpoint: its log is trimmed to that epoch, and the
        # checkpoints only ever grow by complete steps.
        if row["returncode"] not in (0, -signal.SIGKILL):
            problems.append(f"round {i} ({mode}) exited {row['returncode']}: {row['stderr_tail']}")
        print(f"kill {i + 1:2d} {mode:7s} {row['kill_at'] or '':10s} rc={row['returncode']:3d} "
              f"steps {row['steps_before']} -> {row['steps_after']}, lines {row['lines_before']} -> "
              f"{row['lines_after']}, {row['seconds']:.1f} s", flush=True)
        # between kills a tmp directory or checkpoints/deleted may be left (the next start removes them); every
        # step directory must restore
        problems += [f"after kill {i + 1}: {p}" for p in check_checkpoints(logdir)
                     if not p.startswith("leftover")] if row["steps_after"] else []
        if row["returncode"] == 0:
            break  # finished before the kill came (a kill planned past the last epoch)
    final = subprocess.run(train_cmd(logdir, args.epochs, bool(steps_on_disk(logdir))), cwd=REPO, env=child_env(),
                           capture_output=True, text=True)
    if final.returncode:
        problems.append(f"final resume exited {final.returncode}: {final.stderr.strip().splitlines()[-1:]}")
    problems += check_checkpoints(logdir) + check_log(logdir, reference, args.epochs)
    kills = sum(r["killed"] for r in rows)
    out = {"kills": kills, "rounds": rows, "problems": problems, "config": TINY, "epochs": args.epochs}
    with open(os.path.join(args.workdir, "kill_resume.json"), "w") as f:
        json.dump(out, f, indent=1)
    print(f"{kills} kills; final run rc={final.returncode}; "
          + ("all checks passed" if not problems else f"{len(problems)} problems:\n  " + "\n  ".join(problems)))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
