"""Throughput of the whole declutter job: rollouts, updates, render, HED and counting, compile apart.

    python bench/declutter_throughput.py --num-envs-list 256 1024 4096 --runs-list 1 8 32     # GPU
    python bench/declutter_throughput.py --num-envs-list 2 --runs-list 1 2 --quick            # CPU smoke

Each point is one `python -m mjx_declutter.train` run (in this process) of --epochs epochs, read back from its
metrics.jsonl; its last epoch is timed (the compile and the first call are in the earlier ones). The paths:

- ``loop``:    today's path, the thesis's reading: the compiled epoch, then at its end the host perception loop
               plays ``perceived_episodes`` measured episodes per env slot (`--count-every epoch`);
- ``program``: every episode of the compiled epoch is measured inside it (`--count-every episode`);
- ``none``:    no perception (`--no-perceive`): what the physics and the learner cost alone.

env steps/s counts every stored env step of the epoch (the loop's measured episodes too) over the epoch's wall
time (compiled epoch + epoch end), all runs of the program together; ``perception share`` is the loop's share of
the epoch for ``loop`` and 1 − wall(none) / wall(program) for ``program``. Anything after ``--`` goes to every
train run (e.g. ``-- --impl warp --renderer mjx``). Writes --out (JSON) with the card after every point.

``--vary FIELD=V1,...`` measures each point twice: its V values × K seeds as one `train --vary` program
(``programs`` 1), and as V programs of K seeds one after another (``programs`` V, the experiment scripts' way
before --vary; their walls and compiles summed). Both rows count every run's env steps.

    python bench/declutter_throughput.py --num-envs-list 16 --runs-list 5 --paths loop \
        --vary her=future,episode,random,final -- --n-cycles 5 --n-batches 400   # exp3's grid, one GPU
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mjx_declutter import cli  # noqa: E402

PATHS = {"loop": ["--count-every", "epoch"], "program": ["--count-every", "episode"], "none": ["--no-perceive"]}
QUICK = ("--episode-length 4 --n-cycles 2 --n-batches 1 --n-test 1 --layers 1 --hidden 16 --batch-size 8 "
         "--buffer-size 256 --render-height 60 --render-width 80").split()


def _parser() -> argparse.ArgumentParser:
    ap = cli.ArgumentParser(prog="declutter_throughput", description=__doc__.split("\n\n")[0])
    ap.add_argument("--num-envs-list", type=cli.at_least(1), nargs="+", default=[256, 1024, 4096])
    ap.add_argument("--runs-list", type=cli.at_least(1), nargs="+", default=[1], help="learners per program "
                    "(train --seeds)")
    ap.add_argument("--paths", nargs="+", choices=list(PATHS), default=list(PATHS))
    ap.add_argument("--epochs", type=cli.at_least(2), default=2, help="per point; the last one is timed")
    ap.add_argument("--quick", action="store_true", help="toy size for a CPU smoke run")
    ap.add_argument("--vary", default=None, help="FIELD=V1,V2,...: each point as one `train --vary` program and "
                    "as one program per value, in turn")
    ap.add_argument("--out", default="bench/declutter_throughput.json")
    return ap


def point(argv: list[str], seeds: int) -> dict:
    """Train one point (a program of ``seeds`` learners, of each --vary value where ``argv`` has one) in a
    temporary logdir; the timed figures of its last epoch, over all its runs."""
    from mjx_declutter import train
    with tempfile.TemporaryDirectory() as logdir:
        train.command([*argv, "--seeds", str(seeds), "--logdir", logdir, "--no-progress", "--keep-checkpoints", "1"])
        dirs = sorted(str(p.parent) for p in Path(logdir).rglob("metrics.jsonl"))
        lines = [[json.loads(line) for line in open(os.path.join(d, "metrics.jsonl"))] for d in dirs]
    runs = len(lines)
    last, before = lines[0][-1], lines[0][-2]
    wall = last["epoch_s"] + last.get("epoch_end_s", 0.0)
    steps = runs * (last["env_steps"] - before["env_steps"])
    return {"wall_s": wall, "epoch_s": last["epoch_s"], "epoch_end_s": last.get("epoch_end_s", 0.0),
            "env_steps": steps, "updates": runs * last["updates_per_s"] * last["epoch_s"],
            "compile_s": lines[0][0].get("compile_s"), "loop_share": last.get("epoch_end_share", 0.0),
            "revealed": sum(r[-1].get("train/revealed", r[-1].get("perception/revealed", 0.0)) for r in lines) / runs}


def programs(argv: list[str], seeds: int, vary: str | None):
    """The rows of a point, each as soon as it is measured: one program; with ``vary`` then one program per value,
    in turn (their walls, compiles, env steps and updates summed, the epoch end's share that of the sum)."""
    def rates(p: dict, n: int) -> dict:
        return {"programs": n, **p, "env_steps_per_s": p["env_steps"] / p["wall_s"],
                "updates_per_s": p["updates"] / p["wall_s"]}
    if vary is None:
        yield rates(point(argv, seeds), 1)
        return
    yield rates(point([*argv, "--vary", vary], seeds), 1)
    field, values = vary.split("=", 1)
    apart = [point([*argv, cli.flag(field), v], seeds) for v in values.split(",")]
    summed = {k: sum(p[k] or 0.0 for p in apart) for k in ("wall_s", "epoch_s", "epoch_end_s", "env_steps",
                                                          "updates", "compile_s")}
    summed.update(loop_share=summed["epoch_end_s"] / summed["wall_s"],
                  revealed=sum(p["revealed"] for p in apart) / len(apart))
    yield rates(summed, len(apart))


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    ap = _parser()
    args = ap.parse_args(argv[:argv.index("--")] if "--" in argv else argv)
    try:
        cli.check_writable(args.out, "--out")
        if args.vary is not None:  # before any training: one line
            from mjx_declutter import job, variants
            with job.named_flags():
                variants.parse(args.vary, job.VARY_CHOICES)
    except ValueError as e:
        ap.error(str(e))
    import jax
    device = jax.devices()[0]
    out = {"device": device.device_kind, "platform": device.platform, "jax": jax.__version__, "extra": extra,
           "rows": []}
    print(f"device {device.device_kind} ({device.platform})")
    print(f"{'num_envs':>9} {'runs':>5} {'programs':>8} {'path':>8} {'env steps/s':>12} {'updates/s':>10} "
          f"{'epoch s':>8} {'end s':>7} {'compile s':>9} {'perception':>10}")
    try:
        _points(args, extra, out)
    except cli.Interrupted as e:  # a SIGTERM or Ctrl-C: the points measured so far are in --out
        print(f"declutter_throughput: {e}; {len(out['rows'])} point(s) in {args.out}", file=sys.stderr)
        return e.status
    print(f"wrote {args.out}")
    return 0


def _points(args, extra: list[str], out: dict) -> None:
    """Measure every point the flags name, writing --out after each."""
    for n in args.num_envs_list:
        for k in args.runs_list:
            base, runs = {}, k * len(args.vary.split(",")) if args.vary else k
            for path in sorted(args.paths, key=lambda p: p != "none"):  # none first: the program's baseline
                argv_p = [*(QUICK if args.quick else []), "--num-envs", str(n), "--epochs", str(args.epochs),
                          *PATHS[path], *extra]
                for figures in programs(argv_p, k, args.vary):
                    row = {"num_envs": n, "runs": runs, "path": path, **figures}
                    if path == "none":
                        base.setdefault(row["programs"], row)
                    none = base.get(row["programs"])
                    share = row["loop_share"] if path == "loop" else (
                        1.0 - none["wall_s"] / row["wall_s"] if path == "program" and none else None)
                    row["perception_share"] = share
                    out["rows"].append(row)
                    print(f"{n:>9} {runs:>5} {row['programs']:>8} {path:>8} {row['env_steps_per_s']:>12.0f} "
                          f"{row['updates_per_s']:>10.1f} {row['epoch_s']:>8.2f} {row['epoch_end_s']:>7.2f} "
                          f"{row['compile_s'] or 0.0:>9.0f} {'' if share is None else f'{share:.0%}':>10}", flush=True)
                    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
                    Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    sys.exit(main())
