"""Kill -9 ``train`` at random moments, resume with ``--resume``, and check that nothing was lost or doubled.

    python bench/kill_resume.py                          # 10 kills, tiny reach run on CPU (~10 min on 2 cores)
    python bench/kill_resume.py --kills 20 --seed 3 --epochs 12 --workdir /tmp/kr
    python bench/kill_resume.py --kills 10 --sigints 20                # and 20 SIGINTs (Ctrl-C) at random moments

Each round starts ``python -m mjx_declutter.train`` (with ``--resume`` once a checkpoint exists) and SIGKILLs it at
one of these moments, drawn at random:

- ``timer``   after a uniform random delay over the round's expected length (anywhere: import, compile, epochs);
- ``tmpdir``  the moment a ``<step>.orbax-checkpoint-tmp`` directory appears (an external kill mid-write);
- ``save:N``  in the child, at the start of epoch N's checkpoint save (its JSONL line is already written);
- ``create:N`` / ``commit:N``  in the child, inside epoch N's save: just after orbax made the temporary directory,
  or with every array written but before the rename that completes the step;
- ``trash:N`` in the child, while removing the step that epoch N's save retired (checkpoint.TRASH).

``--sigints K`` adds K rounds that send SIGINT instead, at a uniform random moment like ``timer``: the run must
end in one line and status 130 (or finish first), with its last whole epoch logged and checkpointed and nothing of
the epoch it stopped in (runner.py's signal handling). The summary gives the seconds from signal to exit.

The in-child kills run the real train command under ``child`` mode, which patches those orbax / train functions
to ``os.kill(os.getpid(), SIGKILL)``. A run that finishes before its round's kill is
checked as below and the next round starts a new one. After the last round the run is resumed to completion and
checked against an uninterrupted reference run of the same seed:

- every resume started from the newest complete checkpoint (the epoch it printed = the newest step on disk);
- every remaining checkpoint restores, and none is left temporary or half-deleted;
- metrics.jsonl holds epochs 1..E once each, equal to the reference run's lines except the timing fields;
- every line a resume moved to metrics.jsonl.dropped (checkpoint.DROPPED) is a torn one or the line of an epoch
  that was then run again, equal to the final log's line of that epoch except the timing fields: nothing was lost.

Writes ``<workdir>/kill_resume.json`` (one row per kill) and exits 1 if any check failed.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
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
EPOCH_END = "kill_resume: epoch end"  # what a --slow-end child prints as each epoch end begins


def child_env() -> dict:
    """The child's environment: CPU, and the persistent compile cache of tests/conftest.py."""
    cache = os.environ.get("MJX_DECLUTTER_JAX_CACHE", os.path.expanduser("~/.cache/mjx_declutter/jax"))
    path = os.pathsep.join(p for p in (REPO, os.environ.get("PYTHONPATH")) if p)  # keep a --target install's
    return {**os.environ, "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu"), "PYTHONPATH": path,
            "JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5",
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}


# ------------------------------------------------------------------ child: train, killed at a named point
def child(kill_at: str | None, argv: list[str], slow_end: float = 0.0) -> None:
    """Run the train command; with ``kill_at`` = ``point:N`` SIGKILL this process at that point of epoch N; with
    ``slow_end`` every epoch end first prints EPOCH_END and sleeps that long (a slow perception loop's place)."""
    sys.path.insert(0, REPO)  # this checkout's package, not another installed one
    from mjx_declutter import cli
    cli.exit_on_signals("mjx_declutter.train")  # as `python -m mjx_declutter.train` does before its imports
    if kill_at:
        point, epoch = kill_at.split(":")
        _arm(point, int(epoch))
    if slow_end:
        from mjx_declutter import runner
        end = runner._epoch_end

        def slow(*args):
            print(EPOCH_END, file=sys.stderr, flush=True)
            time.sleep(slow_end)
            return end(*args)

        runner._epoch_end = slow
    from mjx_declutter import train
    train.main(argv)
    cli.ignore_signals_at_exit()  # as `python -m mjx_declutter.train` does after main


def _die() -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def _arm(point: str, epoch: int) -> None:
    import orbax.checkpoint as ocp
    from orbax.checkpoint._src.path import atomicity

    from mjx_declutter import checkpoint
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
        empty = checkpoint.empty_trash

        def patched_empty(logdir):
            trash = os.path.join(logdir, "checkpoints", checkpoint.TRASH)
            if saving["step"] is None and os.path.isdir(trash) and int(json.loads(
                    open(os.path.join(logdir, "metrics.jsonl")).readlines()[-1])["epoch"]) == epoch:
                files = [os.path.join(d, f) for d, _, fs in os.walk(trash) for f in fs]
                for f in files[:len(files) // 2]:  # half the files gone, then the kill
                    os.unlink(f)
                _die()
            empty(logdir)

        checkpoint.empty_trash = patched_empty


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


def _line_count(logdir: str) -> int:
    """Lines in metrics.jsonl, a torn last one included (what a kill inside the write leaves; jsonl would refuse it)."""
    path = os.path.join(logdir, "metrics.jsonl")
    return sum(1 for _ in open(path, "rb")) if os.path.exists(path) else 0


def dropped(logdir: str) -> tuple[list[dict], int]:
    """The whole records in logdir's metrics.jsonl.dropped (the lines resumes moved out of metrics.jsonl), and how
    many of its lines are torn."""
    path = os.path.join(logdir, "metrics.jsonl.dropped")
    records, torn = [], 0
    if os.path.exists(path):
        with open(path, "rb") as f:
            for line in f:
                try:
                    records.append(json.loads(line))
                except ValueError:
                    torn += 1
    return records, torn


def strip(rec: dict) -> dict:
    return {k: v for k, v in rec.items() if k not in TIMING}


def run_round(logdir: str, epochs: int, mode: str, rng: random.Random, timing: tuple[float, float]) -> dict:
    """Start train (resuming if a checkpoint exists), kill it as ``mode`` says; return what happened.

    ``timing`` = (start-up seconds, seconds per epoch) of the reference run: a ``timer`` kill comes at a uniform
    moment of this round's expected length (start-up, then the epochs after the newest checkpoint)."""
    before = steps_on_disk(logdir)
    resume = bool(before)
    done = _line_count(logdir) if resume else 0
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
    tmp_seen = None
    stale = set()  # a tmp directory left by the previous kill: wait for the child to remove it first
    if mode == "tmpdir" and os.path.isdir(os.path.join(logdir, "checkpoints")):
        stale = {n for n in os.listdir(os.path.join(logdir, "checkpoints")) if ".orbax-checkpoint-tmp" in n}
    delay = rng.uniform(0.0, expect_s) if mode in ("timer", "sigint") else None
    while proc.poll() is None:
        elapsed = time.monotonic() - t0
        if mode == "timer" and elapsed >= delay:
            proc.send_signal(signal.SIGKILL)
            killed_by_parent = True
            break
        if mode == "sigint" and elapsed >= delay:
            proc.send_signal(signal.SIGINT)
            try:  # it stops at the next cycle boundary: the tiny run's cycles take milliseconds
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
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
    stopped_s = time.monotonic() - t0 - delay if mode == "sigint" else None
    return {"mode": mode, "kill_at": kill_at, "delay_s": delay, "tmp_seen": tmp_seen, "resumed": resume,
            "stderr": err if mode == "sigint" else None, "stopped_s": stopped_s,
            "steps_before": before, "lines_before": done, "returncode": proc.returncode,
            "killed": proc.returncode == -signal.SIGKILL, "killed_by_parent": killed_by_parent,
            "steps_after": steps_on_disk(logdir), "lines_after": _line_count(logdir), "seconds": time.monotonic() - t0,
            "stderr_tail": err.strip().splitlines()[-3:] if proc.returncode not in (0, -signal.SIGKILL) else []}


def check_sigint(row: dict) -> list[str]:
    """Problems with a SIGINT round: it must end in one line and status 130 (or finish, 0), its last whole epoch
    logged and checkpointed, and nothing of the epoch it stopped in; one that stopped before the runner started
    leaves the logdir as it was."""
    if row["returncode"] == 0:
        return []
    err = row["stderr"] or ""
    last = (err.strip().splitlines() or [""])[-1]
    problems = []
    if row["returncode"] != 130 or "Traceback" in err or not last.startswith("mjx_declutter.train: SIGINT"):
        problems.append(f"rc={row['returncode']}, last line {last!r}{' after a traceback' * ('Traceback' in err)}")
    steps = row["steps_after"][-1] if row["steps_after"] else 0
    if "stopped outside the epochs" in last:  # before the runner started, or after it ended: nothing touched
        if row["steps_after"] != row["steps_before"] or row["lines_after"] != row["lines_before"]:
            problems.append(f"{last!r} changed checkpoints {row['steps_before']} -> {row['steps_after']}, lines "
                            f"{row['lines_before']} -> {row['lines_after']}")
        return problems
    after, during = re.search(r"after epoch (\d+) ", last), re.search(r" in epoch (\d+),", last)
    want = int(after[1]) if after else int(during[1]) - 1 if during else (row["steps_before"] or [0])[-1]
    if steps != want or row["lines_after"] != want:
        problems.append(f"{last!r} left checkpoint {steps} and {row['lines_after']} lines, expected {want}")
    return problems


def check_checkpoints(logdir: str) -> list[str]:
    """Problems with the checkpoints on disk: temporary leftovers, or steps that do not restore."""
    import orbax.checkpoint as ocp
    from mjx_declutter import checkpoint
    problems = []
    ck = os.path.join(logdir, "checkpoints")
    for name in os.listdir(ck):
        if not name.isdigit():
            problems.append(f"leftover {name} in checkpoints/")
    with checkpoint.manager(logdir, 1, read_only=True) as mngr:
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
    final = {r["epoch"]: strip(r) for r in lines}
    for r in dropped(logdir)[0]:  # a line moved aside is one of an epoch run again, the same but for timings
        if final.get(r.get("epoch")) != strip(r):
            problems.append(f"metrics.jsonl.dropped holds a line of epoch {r.get('epoch')} unlike the final log's")
    return problems


def _parser() -> argparse.ArgumentParser:
    from mjx_declutter import cli  # light (argparse only); the parent imports nothing heavy
    ap = cli.ArgumentParser(prog="kill_resume", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd")
    c = sub.add_parser("child", help="run train, killing itself at --kill-at (internal)")
    c.add_argument("--kill-at", default=None, help="point:epoch, point one of " + ", ".join(IN_CHILD))
    c.add_argument("--slow-end", type=cli.at_least(0, float), default=0.0, help="seconds each epoch end sleeps first")
    c.add_argument("train_args", nargs=argparse.REMAINDER)
    ap.add_argument("--kills", type=cli.at_least(0), default=10)
    ap.add_argument("--sigints", type=cli.at_least(0), default=0, help="rounds that send SIGINT (at a uniform "
                    "random moment) instead of SIGKILL; the run must stop in one line, status 130, its last whole "
                    "epoch saved")
    ap.add_argument("--epochs", type=cli.at_least(2), default=10, help="of the tiny run (2: a kill needs a "
                    "checkpoint to resume from)")
    ap.add_argument("--seed", type=cli.at_least(0), default=0)
    ap.add_argument("--workdir", default="/tmp/mjx_declutter_kill_resume")
    return ap


def _rounds(args, logdir: str, timing: tuple[float, float], reference: list[dict]) -> tuple[list[dict], list[str]]:
    """The kill and SIGINT rounds in a random order, each checked as it ends: (rows, problems). A round whose run
    finishes before its kill ends that run's life: its log and checkpoints are checked, and the next round starts
    a new run in an emptied logdir."""
    rng = random.Random(args.seed)
    modes = ["timer", "tmpdir", *IN_CHILD]
    rows, problems = [], []
    plan = (modes + [rng.choice(modes) for _ in range(max(args.kills - len(modes), 0))])[:args.kills]
    plan += ["sigint"] * args.sigints
    rng.shuffle(plan)
    for i, mode in enumerate(plan):
        row = run_round(logdir, args.epochs, mode, rng, timing)
        rows.append(row)
        # A resumed run starts from the newest complete checkpoint: its log is trimmed to that epoch, and the
        # checkpoints only ever grow by complete steps.
        if mode == "sigint":
            problems += [f"round {i + 1} (sigint): {p}" for p in check_sigint(row)]
        elif row["returncode"] not in (0, -signal.SIGKILL):
            problems.append(f"round {i + 1} ({mode}) exited {row['returncode']}: {row['stderr_tail']}")
        print(f"round {i + 1:2d} {mode:7s} {row['kill_at'] or '':10s} rc={row['returncode']:3d} "
              f"steps {row['steps_before']} -> {row['steps_after']}, lines {row['lines_before']} -> "
              f"{row['lines_after']}, {row['seconds']:.1f} s", flush=True)
        # between kills a tmp directory or checkpoints/deleted may be left (the next start removes them); every
        # step directory must restore
        problems += [f"after round {i + 1}: {p}" for p in check_checkpoints(logdir)
                     if not p.startswith("leftover")] if row["steps_after"] else []
        if row["returncode"] == 0:  # finished before the kill came: check this life, start the next
            problems += [f"run finished in round {i + 1}: {p}"
                         for p in check_checkpoints(logdir) + check_log(logdir, reference, args.epochs)]
            shutil.rmtree(logdir)
    return rows, problems


def main(argv=None) -> int:
    sys.path.insert(0, REPO)  # this checkout's package, not another installed one
    from mjx_declutter import cli
    parser = _parser()
    args = parser.parse_args(argv)
    if args.cmd == "child":
        rest = args.train_args[1:] if args.train_args[:1] == ["--"] else args.train_args
        child(args.kill_at, rest, args.slow_end)
        return 0
    if args.kills + args.sigints == 0:
        parser.error("--kills 0 with --sigints 0 interrupts nothing")
    try:  # it is emptied, so it must not hold anything else
        cli.check_logdir(args.workdir, "--workdir")
        if other := set(os.listdir(args.workdir)) - {"reference", "killed", "kill_resume.json"}:
            raise ValueError(f"--workdir {args.workdir} holds {len(other)} entries that are not an earlier "
                             "kill_resume run's, which it would remove")
    except FileNotFoundError:
        pass
    except ValueError as e:
        parser.error(str(e))

    shutil.rmtree(args.workdir, ignore_errors=True)
    ref_dir, logdir = os.path.join(args.workdir, "reference"), os.path.join(args.workdir, "killed")
    # twice: the first run fills the compile cache, so the second one's start-up is what each round's will be
    for attempt in (1, 2):
        shutil.rmtree(ref_dir, ignore_errors=True)
        t0 = time.monotonic()
        ref = subprocess.run(train_cmd(ref_dir, args.epochs, False), cwd=REPO, env=child_env(),
                             capture_output=True, text=True)
        ref_s = time.monotonic() - t0
        if ref.returncode:
            print(ref.stderr, file=sys.stderr)
            return 1
        if attempt == 1:
            first = [strip(r) for r in jsonl(ref_dir)]
    reference = jsonl(ref_dir)
    epoch_s = sum(r["epoch_s"] for r in reference) / len(reference)
    timing = (ref_s - epoch_s * len(reference), epoch_s)
    print(f"reference run: {args.epochs} epochs in {ref_s:.0f} s ({timing[0]:.0f} s start-up, compile cached)")
    rows, problems = _rounds(args, logdir, timing, reference)
    if first != [strip(r) for r in reference]:
        problems.append("the two reference runs of one seed logged different lines")
    final = subprocess.run(train_cmd(logdir, args.epochs, bool(steps_on_disk(logdir))), cwd=REPO, env=child_env(),
                           capture_output=True, text=True)
    if final.returncode:
        problems.append(f"final resume exited {final.returncode}: {final.stderr.strip().splitlines()[-1:]}")
    problems += check_checkpoints(logdir) + check_log(logdir, reference, args.epochs)
    kills = sum(r["killed"] for r in rows)
    lives = 1 + sum(r["returncode"] == 0 for r in rows)
    stops = sorted(r["stopped_s"] for r in rows if r["mode"] == "sigint" and r["returncode"] == 130)
    moved, torn = dropped(logdir)
    out = {"kills": kills, "runs": lives, "sigint_stops": len(stops), "sigint_stop_s": stops, "rounds": rows,
           "problems": problems, "config": TINY, "epochs": args.epochs, "dropped_lines": len(moved),
           "dropped_torn": torn}
    with open(os.path.join(args.workdir, "kill_resume.json"), "w") as f:
        json.dump(out, f, indent=1)
    if stops:
        print(f"{len(stops)} SIGINTs stopped the run (status 130), {stops[len(stops) // 2]:.2f} s median and "
              f"{stops[-1]:.2f} s at most from the signal to the exit")
    print(f"{kills} kills over {lives} runs of {args.epochs} epochs; {len(moved)} whole and {torn} torn lines moved "
          "to metrics.jsonl.dropped (in the last run); final run "
          f"rc={final.returncode}; "
          + ("all checks passed" if not problems else f"{len(problems)} problems:\n  " + "\n  ".join(problems)))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
