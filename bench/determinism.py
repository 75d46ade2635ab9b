"""Determinism: train twice with the same seed, in two processes, and compare metrics.jsonl line by line.

    python bench/determinism.py --workdir /tmp/det -- --task push --num-envs 64 --epochs 2 --n-cycles 5   # a GPU
    python bench/determinism.py --workdir /tmp/det -- --task reach --num-envs 2 --epochs 2 --n-cycles 1 \\
        --n-batches 2 --episode-length 5                                                             # CPU, minutes

The timing fields (bench/kill_resume.py's TIMING) are left out. For every other metric the table gives the
largest absolute and relative difference between the runs over all epochs; "identical" means every line is
equal. On the CPU the two runs are bit-identical (tests/test_reliability.py asserts it); on a GPU, XLA's
reductions (scatter-add, atomics in the contact solver) may reorder sums, and this script measures by how much.
Writes ``<workdir>/determinism.json``; exits 0 whatever it finds (it measures, the tests assert).
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import jax

from kill_resume import TIMING, child_env, jsonl, strip  # bench/ is on sys.path when run as a script

from mjx_declutter import cli, job

PROG = "determinism"


def run(logdir: str, argv: list[str]) -> None:
    cmd = [sys.executable, "-m", "mjx_declutter.train", *argv, "--logdir", logdir]
    subprocess.run(cmd, env=child_env(), check=True, stdout=subprocess.DEVNULL)


def compare(a: list[dict], b: list[dict]) -> dict:
    """Per metric: the largest |a - b| and |a - b| / max(|a|, |b|) over the epochs both runs logged."""
    out = {}
    for ra, rb in zip(a, b):
        for k, va in ra.items():
            vb = rb.get(k)
            if k in TIMING or not isinstance(va, (int, float)) or not isinstance(vb, (int, float)):
                continue
            diff = abs(va - vb)
            rel = diff / max(abs(va), abs(vb)) if diff else 0.0
            if math.isnan(va) or math.isnan(vb):  # NaN in both runs agrees; NaN in one is the worst difference
                diff = rel = 0.0 if math.isnan(va) and math.isnan(vb) else math.inf
            old = out.get(k, (0.0, 0.0))
            out[k] = (max(old[0], diff), max(old[1], rel))
    return {k: {"abs": d, "rel": r} for k, (d, r) in sorted(out.items())}


def main(argv=None) -> int:
    ap = cli.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", required=True, help="empty or new folder for the two runs and determinism.json")
    ap.add_argument("train_args", nargs="*", help="train flags, after --")
    args = ap.parse_args(argv)
    runs = [os.path.join(args.workdir, r) for r in ("a", "b")]
    try:
        cli.check_writable(args.workdir, "--workdir", folder=True)
        if os.path.exists(args.workdir) and os.listdir(args.workdir):
            raise ValueError(f"--workdir {args.workdir} is not empty")
        train = job.parser()
        train.prog = PROG  # a bad train flag is this script's error
        job.configs(cli.given(train, [*args.train_args, "--logdir", runs[0]]), jax.device_count())
    except ValueError as e:
        ap.error(str(e))
    for r in runs:
        try:
            run(r, args.train_args)
        except subprocess.CalledProcessError as e:
            cli.fail(PROG, f"the train run in {r} exited with status {e.returncode} (its error is above)", 1)
    a, b = jsonl(runs[0]), jsonl(runs[1])
    diffs = compare(a, b)
    result = {"device": jax.devices()[0].device_kind, "train_args": args.train_args, "epochs": [len(a), len(b)],
              "identical": len(a) == len(b) and [strip(x) for x in a] == [strip(x) for x in b], "diffs": diffs}
    with open(os.path.join(args.workdir, "determinism.json"), "w") as f:
        json.dump(result, f, indent=1)
    print(f"device {result['device']}: {len(a)} and {len(b)} epochs, identical: {result['identical']}")
    print(f"{'metric':<28}{'max |a-b|':>14}{'max rel':>12}")
    for k, d in diffs.items():
        print(f"{k:<28}{d['abs']:>14.3g}{d['rel']:>12.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
