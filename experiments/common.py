"""Shared runner of the experiment scripts: train each variant with mjx_declutter.train, then write a CSV and a
PNG of the reward per epoch and the cumulative reward over epochs (the thesis's figures, chapter 8).

NOT a library module: the scripts import it from this folder. Every script takes:

    --quick           toy size on CPU (CI smoke test): 2 epochs, 2 envs, 4-step episodes, 60x80 renders
    --out DIR         where the CSV, PNG, card.json and the runs go (default docs/results/<exp>, or
                      runs/experiments-quick/<exp> with --quick)
    --seeds N         seeds per variant (default 3; 1 with --quick), trained as one program (`python -m
                      mjx_declutter.train --seeds N`: N independent learners vmapped through one compiled epoch;
                      seed s of it equals a one-run training of seed s), each logging to <out>/runs/<label>/seed<s>
    --only LABEL ...  run only these variants
    --resume          continue the runs in --out: a variant whose runs hold checkpoints goes on from them (`python -m
                      mjx_declutter.train --resume`, with the same flags and a larger --epochs or a new
                      --max-minutes), one whose runs all reached its --epochs is only read back, one that holds none
                      starts. A run held only as its metrics.jsonl (logs brought back from another machine,
                      checkpoints removed) is read back if it reached --epochs, and is an error otherwise: nothing
                      continues it. Without --resume, a run already in --out is an error and nothing is overwritten
    --redraw          train nothing: write the CSV, PNG and card.json again from the metrics.jsonl of the runs in
                      --out, checkpoints or not; card.json keeps the device of the card.json already there
    --jobs N          variants at once (default 1: in this process, one after another, except that variants
                      differing in one value of mjx_declutter.variants.FIELDS, such as exp1's rewards and exp3's
                      HER strategies, train as one `train --vary` program of all their runs). N > 1 runs each variant's
                      program as a `python -m mjx_declutter.train` subprocess, up to N sharing the device, each with
                      XLA_PYTHON_CLIENT_MEM_FRACTION min(0.75, 0.9 / N) unless set, and its output in
                      <out>/runs/<label>/train.log. A SIGTERM to the script stops every running child (each resumes
                      with --resume), writes the CSV and PNG of the epochs they logged, and exits with status 143.
    -- FLAGS          anything after -- goes to every `python -m mjx_declutter.train` run

The scripts that train nothing (exp6, exp5 --static) take only --quick, --out and --only.
"""
from __future__ import annotations

import concurrent.futures
import csv
import dataclasses
import datetime
import json
import os
import platform
import signal
import subprocess
import sys
import threading
import time
from typing import Callable, Iterable, NamedTuple, Sequence

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from mjx_declutter import checkpoint, cli  # noqa: E402

QUICK = ("--episode-length 4 --num-envs 2 --n-cycles 1 --n-batches 1 --n-test 1 --layers 1 --hidden 16 "
         "--batch-size 8 --buffer-size 64 --epochs 2 --render-height 60 --render-width 80").split()
# The thesis's schedule (§7.1): 100 epochs of 50-step episodes. 256 envs x 50 cycles = 12800 episodes/epoch.
FULL = "--num-envs 256 --epochs 100".split()
REWARD = "perception/return"  # the measured episodes' return: the reward signal with the contour terms


@dataclasses.dataclass
class Args:
    quick: bool
    out: str
    seeds: int
    only: tuple
    extra: list
    prog: str
    jobs: int
    resume: bool = False
    redraw: bool = False


def parse(name: str, doc: str, labels: Sequence[str], argv=None, training: bool = True) -> Args:
    """The flags above; ``training=False`` (a script that trains nothing) has no --seeds, --jobs or ``--``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = []
    prog = f"experiments/{name}.py"
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
        if not training:
            cli.fail(prog, "trains nothing, so it takes no train flags after --")
    p = cli.ArgumentParser(prog=prog, description=doc.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="toy size on CPU (smoke test)")
    p.add_argument("--out", default=None, help=f"output folder (default docs/results/{name})")
    p.add_argument("--only", nargs="+", default=(), choices=list(labels), help="run only these variants")
    if training:
        p.add_argument("--seeds", type=cli.at_least(1), default=None, help="seeds per variant (default 3, quick 1)")
        p.add_argument("--jobs", type=cli.at_least(1), default=1,
                       help="trainings at once, as subprocesses (default 1: in-process)")
        p.add_argument("--resume", action="store_true", help="continue the runs already in --out from their "
                                                             "checkpoints (a larger --epochs or a new --max-minutes)")
        p.add_argument("--redraw", action="store_true", help="train nothing: write the CSV, PNG and card.json again "
                                                             "from the logs of the runs in --out")
    p.set_defaults(seeds=None, jobs=1, resume=False, redraw=False)
    a = p.parse_args(argv)
    seeds = a.seeds if a.seeds is not None else (1 if a.quick else 3)
    out = a.out or (os.path.join("runs", "experiments-quick", name) if a.quick else os.path.join("docs", "results",
                                                                                                  name))
    if a.redraw and (a.resume or extra):
        cli.fail(prog, "--redraw trains nothing: it takes no --resume and no train flags after --")
    try:
        cli.check_writable(out, "--out", folder=True)
    except ValueError as e:
        cli.fail(prog, e)
    return Args(a.quick, out, seeds, tuple(a.only), extra, prog, a.jobs, a.resume, a.redraw)


# The packages whose versions a run's numbers depend on, recorded in card.json beside jax's
PACKAGES = ("mujoco", "mujoco-mjx", "flax", "optax", "numpy", "opencv-python-headless", "orbax-checkpoint")


def card() -> dict:
    """Where the numbers came from: device kind, jax and package versions, host CPU, date."""
    import importlib.metadata
    import jax
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:  # the device machines ship opencv under another name
            versions[name] = None
    return {"device": jax.devices()[0].device_kind, "platform": jax.devices()[0].platform,
            "device_count": jax.device_count(), "jax": jax.__version__, "versions": versions, "cpu": host_cpu(),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def host_cpu() -> str:
    """The host CPU's model and widest vector extension. XLA compiles CPU code for the host's extensions, so the
    same seed and flags on another CPU can give other floats (docs/results/README.md, experiment 3, seed 1)."""
    try:
        with open("/proc/cpuinfo") as f:
            info = dict(line.split(":", 1) for line in f.read().split("\n\n")[0].splitlines() if ":" in line)
    except OSError:
        return platform.machine()
    info = {k.strip(): v.strip() for k, v in info.items()}
    flags = set(info.get("flags", "").split())
    widest = next((x for x in ("avx512f", "avx2", "avx", "sse4_2") if x in flags), "none of avx512f/avx2/avx")
    return f"{info.get('model name', platform.machine())}, {widest}, {os.cpu_count()} cores"


class Trained(NamedTuple):
    """What `train_variants` got: one row per (variant, seed, epoch) with every logged metric, one note per failed
    run, and, where a signal stopped the runs (SIGTERM to --jobs > 1, Ctrl-C or SIGTERM in process), a line saying
    so and the exit status; their epochs so far are in the rows."""
    rows: list[dict]
    failed: list[str]
    stopped: str | None = None
    status: int = 128 + signal.SIGTERM  # the exit status of a stop: 128 + the signal


def train_variants(args: Args, base: Sequence[str], variants: dict[str, Sequence[str]]) -> Trained:
    """Train each variant as one program of its --seeds learners (`train --seeds K`: seed s of it equals a
    one-run training of seed s), logging to <out>/runs/<label>/seed<s>. With --jobs 1, variants that differ in
    one value only (`shared_field`: exp1's rewards, exp3's strategies) train as one program of all their runs
    (`train --vary`), and a failure ends the script at once; with more, each variant is a program of its own
    in a subprocess, and a failure lets the others finish. Every run's rows are read back from its
    metrics.jsonl, so a resumed run's include the epochs of the earlier invocations."""
    from mjx_declutter import job, train
    size, train_parser = QUICK if args.quick else FULL, job.parser()  # parsed once per variant for its --epochs
    programs, done = [], []  # (name, [(label, logdirs)], argv) to train; (label, logdirs) at their --epochs
    command = lambda flags, logdir: [*size, *base, *flags, "--seed", "0", "--seeds", str(args.seeds), "--logdir",
                                     logdir, "--no-progress", *args.extra]  # a program's train argv
    for label in _selected(args, variants):
        logdirs = seed_dirs(args, label)
        top = logdirs[0] if args.seeds == 1 else os.path.dirname(logdirs[0])  # train's own layout for K runs
        argv = command(variants[label], top)
        latest = [checkpoint.latest_epoch(d) for d in logdirs]
        logged = [checkpoint.logged_epoch(d) if e is None else 0 for d, e in zip(logdirs, latest)]  # > 1: logs only
        held = [d for d, e, n in zip(logdirs, latest, logged) if e is not None or n > 1]
        if held and not args.resume:
            cli.fail(args.prog, f"{held[0]} already holds a run; pass --resume to continue it, remove it or "
                                "pass another --out")
        # argv is parsed here only for a run already there: a flag train rejects is the child's error
        reached = [e or n for e, n in zip(latest, logged)]
        epochs = job.with_recipe(cli.given(train_parser, argv))["epochs"] if held else None
        if held and min(reached) >= epochs:
            done.append((label, logdirs))
            continue
        for d, n in zip(logdirs, logged):
            if n > 1:
                cli.fail(args.prog, f"{d} holds the logs of {n} epochs but no checkpoint to continue from: pass "
                                    f"--epochs {n} to read them back, or move them away" if n < epochs else
                                    f"{d} holds its {n} epochs as logs only while other seeds of {label} must "
                                    "train: a variant's seeds train as one program; train them in another --out")
        programs.append((label, [(label, logdirs)], argv + ["--resume"] * any(e is not None for e in latest)))
    field = shared_field(variants)
    resumed = {"--resume" in argv for *_, argv in programs}
    if field and args.jobs == 1 and len(programs) > 1 and len(resumed) == 1:
        runs = _runs(programs)
        argv = command(["--vary", f"{field}={','.join(label for label, _ in runs)}"], os.path.join(args.out, "runs"))
        programs = [(f"vary-{field.replace('_', '-')}", runs, argv + ["--resume"] * resumed.pop())]
    if args.jobs > 1:
        trained = _train_jobs(args, programs)
    else:
        trained = Trained([], [])
        for label, _, argv in programs:
            print(f"{args.prog}: {label}, {_seeds(args, argv)}: python -m mjx_declutter.train {' '.join(argv)}",
                  file=sys.stderr, flush=True)
            try:
                train.command(argv)
            except (cli.Interrupted, KeyboardInterrupt) as e:  # Ctrl-C (or SIGTERM inside an epoch): one line
                why = str(e) if isinstance(e, cli.Interrupted) else "SIGINT: stopped before its epochs"
                trained = Trained([], [], f"{label}: {why}; the epochs logged are in the CSV, and --resume "
                                          "continues from each run's last checkpoint",
                                  getattr(e, "status", 128 + signal.SIGINT))
                break
        trained = trained._replace(rows=_logged(_runs(programs)))
    return trained._replace(rows=in_order(_logged(done) + trained.rows, variants, args.seeds))


def _runs(programs: Sequence[tuple]) -> list[tuple]:
    """The (label, logdirs) of every variant the programs train."""
    return [run for _, runs, _ in programs for run in runs]


def _seeds(args: Args, argv: Sequence[str]) -> str:
    seeds = "seed 0" if args.seeds == 1 else f"seeds 0-{args.seeds - 1}"
    return f"{seeds} of each value in one program" if "--vary" in argv else (
        seeds + " in one program" * (args.seeds > 1))


def shared_field(variants: dict[str, Sequence[str]]) -> str | None:
    """The field each variant sets alone, with its label as the value (``--her future``), where that field is a
    value of one program (mjx_declutter.variants.FIELDS): its variants then train as one `train --vary` program."""
    from mjx_declutter import variants as variants_lib
    if any(len(v) != 2 for v in variants.values()) or len(flags := {v[0] for v in variants.values()}) != 1:
        return None
    field = flags.pop().lstrip("-").replace("-", "_")
    ok = field in variants_lib.FIELDS and all(label == v[1] for label, v in variants.items())
    return field if ok else None


def in_order(rows: list[dict], variants: Iterable[str], seeds: int) -> list[dict]:
    """``rows`` in the variants' order, then the seeds', whichever of the runs were already done; the sort is
    stable, so each run's epochs keep theirs."""
    rank = {key: i for i, key in enumerate((label, seed) for label in variants for seed in range(seeds))}
    return sorted(rows, key=lambda r: rank[r["variant"], r["seed"]])


def _logged(programs: Sequence[tuple]) -> list[dict]:
    """The epoch records in the metrics.jsonl of each (label, logdirs)'s runs, tagged with its variant and
    seed (a program's records carry their own ``seed`` and ``runs``; ``seed`` is the same)."""
    rows = []
    for label, logdirs in programs:
        for seed, logdir in enumerate(logdirs):
            metrics = os.path.join(logdir, "metrics.jsonl")
            if os.path.exists(metrics):
                with open(metrics) as f:
                    rows += [{"variant": label, "seed": seed, **json.loads(line)} for line in f]
    return rows


def _selected(args: Args, variants: Iterable[str]) -> list[str]:
    return [label for label in variants if not args.only or label in args.only]


def seed_dirs(args: Args, label: str) -> list[str]:
    """The logdir of each seed of a variant: <out>/runs/<label>/seed<s>, as `train --seeds` lays them out."""
    return [os.path.join(args.out, "runs", label, f"seed{seed}") for seed in range(args.seeds)]


def redraw(args: Args, variants: Iterable[str]) -> list[dict]:
    """The rows of every variant x seed in args.out/runs that logged an epoch; a one-line exit if none did."""
    rows = _logged([(label, seed_dirs(args, label)) for label in _selected(args, variants)])
    if not rows:
        cli.fail(args.prog, f"--redraw: no run in {args.out}/runs has a metrics.jsonl")
    return rows


def _train_jobs(args: Args, programs: list[tuple]) -> Trained:
    """Up to args.jobs variants at once, each a `python -m mjx_declutter.train --seeds K` subprocess writing
    <out>/runs/<label>/train.log; the rows are read back from each run's metrics.jsonl, which holds the records
    train.command returns.

    A SIGTERM to this process (`timeout`, a scheduler) goes on to every running child and starts no more; the
    epochs the stopped programs logged are still read back, and each run keeps its last checkpoint for --resume."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, (_ROOT, os.environ.get("PYTHONPATH"))))}
    # JAX preallocates 75% of the GPU per process: N processes must share it
    env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{min(0.75, 0.9 / args.jobs):.3f}")
    live: set[subprocess.Popen] = set()
    lock = threading.Lock()
    stopped = threading.Event()

    def one(program) -> int | None:
        label, _, argv = program
        log_path = train_log(args, label)
        t0 = time.perf_counter()
        with lock:  # a SIGTERM handled after this block sees the child, and one handled before starts none
            if stopped.is_set():
                return None
            os.makedirs(os.path.dirname(log_path), exist_ok=True)
            print(f"{args.prog}: {label}: started, {_seeds(args, argv)}, log {log_path}: python -m mjx_declutter.train "
                  f"{' '.join(argv)}", file=sys.stderr, flush=True)
            with open(log_path, "a") as log:  # a resumed or restarted program's log goes on after the earlier one
                child = subprocess.Popen([sys.executable, "-m", "mjx_declutter.train", *argv],
                                         stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env)
            live.add(child)
        code = child.wait()
        with lock:
            live.discard(child)
        print(f"{args.prog}: {label}: ended after {time.perf_counter() - t0:.0f} s, exit status {code}",
              file=sys.stderr, flush=True)
        return code

    def on_term(signum, frame):
        with lock:
            stopped.set()
            for child in live:
                child.terminate()

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        with concurrent.futures.ThreadPoolExecutor(args.jobs) as pool:
            codes = list(pool.map(one, programs))  # in the variants' order, so the rows come as with --jobs 1
    finally:
        signal.signal(signal.SIGTERM, previous)
    read, failed = [], []
    for program, code in zip(programs, codes):
        if code is None:
            continue
        if code != 0:
            failed.append(f"{program[0]} (exit status {code}, {train_log(args, program[0])})")
            if not stopped.is_set():
                continue
        read.append(program)
    rows = _logged(_runs(read))
    if not stopped.is_set():
        return Trained(rows, failed)
    ended = sum(code is not None for code in codes)
    return Trained(rows, [], f"stopped by SIGTERM: {ended} variant(s) ended or stopped, {len(programs) - ended} "
                             "never started; the same command with --resume continues them")


def train_log(args: Args, label: str) -> str:
    """The output of a variant's program under --jobs: beside its seeds' logdirs."""
    return os.path.join(args.out, "runs", label, "train.log")


def write_csv(path: str, rows: list[dict]) -> None:
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


# Student's t at 0.975 by degrees of freedom; a df between two rows takes the lower row's (a wider interval)
_T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228,
         12: 2.179, 15: 2.131, 20: 2.086, 30: 2.042, 60: 2.000, 120: 1.980}


def ci95(x, axis: int = 0):
    """Half-width of the 95% confidence interval of the mean over ``axis`` (Student's t, sample std): nan for
    fewer than two values, where a spread cannot be told from one seed."""
    import numpy as np
    x = np.asarray(x, float)
    n = x.shape[axis]
    if n < 2:
        return np.full(np.delete(x.shape, axis), np.nan)
    t = _T975[max(d for d in _T975 if d <= n - 1)] if n - 1 <= 120 else 1.960
    return t * x.std(axis, ddof=1) / np.sqrt(n)


def summarise(rows: list[dict], metric: str = REWARD) -> dict[str, dict]:
    """Per variant, over its seeds: the epochs all of them reached; mean, std and 95% CI half-width (``ci95``) of
    `metric` per epoch and of its cumulative sum; and ``final``, the mean over seeds of each seed's mean over its
    last tenth of epochs (at least one), with its CI: what a variant ends at, for ranking them."""
    import numpy as np
    out = {}
    for label in dict.fromkeys(r["variant"] for r in rows):
        by_seed = {}
        for r in rows:
            if r["variant"] == label:
                by_seed.setdefault(r["seed"], []).append(r.get(metric, float("nan")))
        n = min(len(v) for v in by_seed.values())
        x = np.array([v[:n] for v in by_seed.values()], float)
        cum = np.cumsum(x, axis=1)
        last = x[:, n - max(1, n // 10):].mean(1)
        out[label] = {"epochs": list(range(1, n + 1)), "mean": x.mean(0).tolist(), "std": x.std(0).tolist(),
                      "ci95": ci95(x).tolist(), "cum_mean": cum.mean(0).tolist(), "cum_std": cum.std(0).tolist(),
                      "cum_ci95": ci95(cum).tolist(), "final": float(last.mean()), "final_ci95": float(ci95(last)),
                      "seeds": len(by_seed)}
    return out


def plot_rewards(path: str, summary: dict, title: str, metric: str = REWARD) -> None:
    """Two panels, like the thesis's figures: reward per epoch, and cumulative reward over epochs; each line the
    mean over seeds, its band the 95% CI of that mean (none for one seed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for label, s in summary.items():
        e = np.array(s["epochs"])
        for ax, m, ci in ((axes[0], "mean", "ci95"), (axes[1], "cum_mean", "cum_ci95")):
            mu, half = np.array(s[m]), np.array(s[ci], float)
            line, = ax.plot(e, mu, label=f"{label} (n={s['seeds']})")
            if np.isfinite(half).all():
                ax.fill_between(e, mu - half, mu + half, alpha=0.2, color=line.get_color())
    axes[0].set(xlabel="epoch", ylabel=f"{metric} per epoch", title="reward per epoch")
    axes[1].set(xlabel="epoch", ylabel=f"cumulative {metric}", title="cumulative reward")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{title} (mean over seeds, 95% CI)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def finish(args: Args, name: str, title: str, rows: list[dict], extra_plot: Callable | None = None) -> None:
    """CSV of every epoch, summary JSON, PNG and card.json in args.out."""
    os.makedirs(args.out, exist_ok=True)
    write_csv(os.path.join(args.out, f"{name}.csv"), rows)
    summary = summarise(rows)
    plot_rewards(os.path.join(args.out, f"{name}.png"), summary, title)
    if extra_plot is not None:
        extra_plot(rows)
    path = os.path.join(args.out, "card.json")
    if args.redraw:  # the runs' device is the earlier card's, not this machine's
        earlier = {}
        if os.path.exists(path):
            with open(path) as f:
                earlier = json.load(f)
        fields = {**dict.fromkeys((*card(), "extra_flags"), "not recorded"), **earlier}  # and its notes
        fields.pop("summary", None)
        fields["redrawn"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    else:
        fields = {**card(), "extra_flags": args.extra}
    with open(path, "w") as f:
        json.dump({**fields, "quick": args.quick, "seeds": args.seeds, "summary": summary}, f, indent=1)
    for label, s in summary.items():  # the ranking the figures show, in numbers
        print(f"{args.prog}: {label}: {REWARD} over the last tenth of {len(s['epochs'])} epochs "
              f"{s['final']:.3f} ± {s['final_ci95']:.3f} (95% CI, {s['seeds']} seed(s))", file=sys.stderr)
    print(f"{args.prog}: wrote {args.out}/{name}.csv, {name}.png, card.json", file=sys.stderr)


def sweep(name: str, doc: str, title: str, base: Sequence[str], variants: dict[str, Sequence[str]],
          argv=None, extra_plot: Callable | None = None) -> list[dict]:
    """The whole script for a one-flag comparison."""
    args = parse(name, doc, list(variants), argv)
    trained = Trained(redraw(args, variants), []) if args.redraw else train_variants(args, base, variants)
    rows, failed, stopped, status = trained
    if rows or not failed:  # what the runs measured is written even when others failed or a SIGTERM stopped them
        finish(args, name, title, rows, extra_plot and (lambda rows: extra_plot(args, rows)))
    if stopped:
        print(f"{args.prog}: {stopped}", file=sys.stderr, flush=True)
        sys.exit(status)
    if failed:
        cli.fail(args.prog, f"{len(failed)} variant(s) failed: {'; '.join(failed)}")
    return rows
