"""Long run: declutter training (perception loop on) for a fixed wall time, with host and device memory per epoch.

    python bench/long_run.py --minutes 60 --logdir runs/long-run                    # the issue-8 hour, on a GPU
    python bench/long_run.py --minutes 60 --logdir runs/long-run -- --num-envs 256  # any train flag after --
    python bench/long_run.py --minutes 2 --logdir /tmp/lr -- --num-envs 2 --n-cycles 1 --n-batches 2 \
        --episode-length 5 --render-height 60 --render-width 80 --hed-dtype float32     # CPU smoke

It is the ``train`` command (runner.run with the perception loop as its epoch-end hook) plus, in every JSONL line,
``mem/host_rss_mb`` (this process's resident set), ``mem/device_mb`` and ``mem/device_peak_mb`` (bytes in use on
device 0, from ``Device.memory_stats``) and ``mem/elapsed_s``. Epochs stop at the first epoch end past --minutes (that
epoch is neither logged nor checkpointed). ``<logdir>/long_run.json`` then holds the per-epoch memory and a
summary: the growth of each series between the end of the first quarter and the end of the run, in MB and MB/h
(the first quarter is warm-up: compile caches, allocator pools, the replay buffer is preallocated from the start).
"Flat" means that growth stays within --flat-mb; the script exits 1 otherwise.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import psutil  # noqa: E402

from mjx_declutter import checkpoint, cli, hed_flax, job, runner  # noqa: E402


PROG = "long_run"


class Deadline(Exception):
    """Raised by the epoch-end hook once the wall time is spent."""


def memory() -> dict:
    stats = jax.local_devices()[0].memory_stats() or {}
    mb = lambda b: b / 2**20
    return {"mem/host_rss_mb": mb(psutil.Process().memory_info().rss),
            "mem/device_mb": mb(stats.get("bytes_in_use", 0)),
            "mem/device_peak_mb": mb(stats.get("peak_bytes_in_use", 0))}


def summary(rows: list[dict], flat_mb: float) -> dict:
    if len(rows) < 4:
        return {"epochs": len(rows), "flat": None, "note": "fewer than 4 epochs: no trend"}
    a, b = rows[len(rows) // 4], rows[-1]
    hours = max((b["mem/elapsed_s"] - a["mem/elapsed_s"]) / 3600, 1e-9)
    out = {"epochs": len(rows), "from_epoch": a["epoch"], "to_epoch": b["epoch"], "hours": hours}
    for k in ("mem/host_rss_mb", "mem/device_mb", "mem/device_peak_mb"):
        out[k] = {"start": a[k], "end": b[k], "growth_mb": b[k] - a[k], "mb_per_h": (b[k] - a[k]) / hours,
                  "max": max(r[k] for r in rows)}
    out["flat"] = all(abs(out[k]["growth_mb"]) <= flat_mb for k in ("mem/host_rss_mb", "mem/device_mb"))
    return out


def main(argv=None) -> int:
    ap = cli.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=cli.positive_float, default=60.0, help="wall time of training, compile included")
    ap.add_argument("--logdir", default="runs/long-run", help="train --logdir (must not hold checkpoints)")
    ap.add_argument("--flat-mb", type=cli.at_least(0, float), default=256.0,
                    help="largest growth still called flat, MB")
    ap.add_argument("train_args", nargs="*", help="train flags, after --")
    args = ap.parse_args(argv)
    p = job.parser()
    p.prog = PROG  # a bad train flag is this script's error
    flags = cli.given(p, [*args.train_args, "--logdir", args.logdir, "--epochs", "100000", "--no-progress"])
    try:
        configs = job.configs(flags, jax.device_count())
        env_cfg, train_cfg, perception_cfg, run_cfg = configs.env, configs.train, configs.perception, configs.run
        cli.check_logdir(run_cfg.logdir)
        if checkpoint.latest_epoch(run_cfg.logdir) is not None:
            raise ValueError(f"{run_cfg.logdir} already holds checkpoints; choose another --logdir")
        params = hed_flax.load_params() if env_cfg.task == "declutter" and perception_cfg.perceive else None
    except (ValueError, hed_flax.WeightsError) as e:
        cli.fail(PROG, e)

    from mjx_declutter.env import make_env
    from mjx_declutter.perception import PerceptionLoop
    env = make_env(env_cfg, num_envs=train_cfg.num_envs)
    loop = PerceptionLoop(env, train_cfg, perception_cfg, params=params) if params is not None else None
    t0, deadline = time.monotonic(), time.monotonic() + 60 * args.minutes
    rows = []

    def on_epoch_end(env, ts):
        ts, extra = loop(env, ts) if loop is not None else (ts, {})
        if time.monotonic() > deadline:
            raise Deadline
        extra = {**extra, **memory(), "mem/elapsed_s": time.monotonic() - t0}
        rows.append({"epoch": len(rows) + 1, **{k: v for k, v in extra.items() if k.startswith("mem/")}})
        print(f"epoch {len(rows)}: " + ", ".join(f"{k[4:]} {v:.0f}" for k, v in rows[-1].items() if k != "epoch"),
              flush=True)
        return ts, extra

    print(f"long run: {env_cfg.task} ({env_cfg.preset}), {train_cfg.num_envs} envs, {args.minutes:g} min on "
          f"{jax.devices()[0].device_kind}; logging to {run_cfg.logdir}", flush=True)
    try:
        runner.run(env_cfg, train_cfg, run_cfg, on_epoch_end=on_epoch_end, env=env)
    except Deadline:
        pass
    finally:
        if loop is not None:
            loop.close()
    out = {"device": jax.devices()[0].device_kind, "minutes": args.minutes, "train_args": args.train_args,
           "summary": summary(rows, args.flat_mb), "epochs": rows}
    with open(os.path.join(run_cfg.logdir, "long_run.json"), "w") as f:
        json.dump(out, f, indent=1)
    print(json.dumps(out["summary"], indent=1))
    return 0 if out["summary"]["flat"] in (True, None) else 1


if __name__ == "__main__":
    sys.exit(main())
