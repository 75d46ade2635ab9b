"""Push to success: train the FetchPush-style task until the test success rate reaches --target (0.9) or the
wall-clock cap, and record the success-vs-env-steps curve (CSV + PNG).

    python bench/push_to_success.py --num-envs 64 --max-minutes 5               # one GPU (the lead runs it)
    python bench/push_to_success.py --num-envs 2 --n-cycles 1 --n-batches 2 --episode-length 5 \
        --max-minutes 1 --max-epochs 2 --out /tmp/push                           # CPU smoke run

Reference: FetchPush reaches ≈1.0 test success after ≈20 epochs of 19 workers × 2 episodes × 50 cycles, about
1.9M env steps (Andrychowicz et al. 2017 / baselines her). The aim is ≥ 0.9 within 5 minutes on one H100 in no
more env steps. Wall-clock counts from the start of the first epoch; compile time is reported apart.
Every EnvConfig / TrainConfig flag of the train command is accepted too.

The reference's 19 MPI workers average their gradients, so one device matches it with
``--num-envs 38 --batch-size 4864`` (19 × 256) and the default 50 cycles × 40 batches; more envs per cycle
buy wall-clock at the cost of updates per env step (raise --n-batches or --batch-size with them).
"""
from __future__ import annotations

import csv
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mjx_declutter import cli, job  # noqa: E402
from mjx_declutter.config import option  # noqa: E402
from mjx_declutter.ddpg_her import make_train  # noqa: E402

REFERENCE_ENV_STEPS = 20 * 19 * 2 * 50 * 50  # 1.9M: FetchPush ≈ 1.0 success (baselines her)


@dataclasses.dataclass(frozen=True)
class Bench:
    target: float = option(0.9, "stop once the test success rate reaches this")
    max_minutes: float = option(5.0, "wall-clock cap on training (compile excluded)")
    max_epochs: int = option(1000, "epoch cap")
    out: str = option("bench/push_to_success", "output prefix: .csv, .png, .json")
    replot: str = option("", "only redraw the PNG of this CSV (from a machine without matplotlib) and exit")


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([r["env_steps"] / 1e6 for r in rows], [r["success_rate"] for r in rows], marker="o", ms=3)
    ax.axvline(REFERENCE_ENV_STEPS / 1e6, ls="--", c="gray", label="reference 1.9M env steps")
    ax.axhline(0.9, ls=":", c="gray")
    ax.set_xlabel("env steps (millions)")
    ax.set_ylabel("test success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title, fontsize=9)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def replot(csv_path: Path) -> Path:
    with open(csv_path, newline="") as f:
        rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    if not rows:
        raise SystemExit(f"push_to_success: {csv_path} has no epochs to plot")
    png = csv_path.with_suffix(".png")
    plot(rows, png, f"push, {csv_path.stem}")
    return png


def check(env_cfg, cfg, bench: Bench) -> None:
    """Bench's own flags, before anything is built: a ValueError names the flag."""
    if not 0 < bench.target <= 1:
        raise ValueError(f"--target must be in (0, 1], got {bench.target}")
    cli.check_number("--max-minutes", bench.max_minutes, 0, strict=True)
    cli.check_number("--max-epochs", bench.max_epochs, 1)
    if bench.replot:
        if not Path(bench.replot).is_file():
            raise ValueError(f"--replot {bench.replot}: no such CSV")
        cli.check_writable(str(Path(bench.replot).with_suffix(".png")), "--replot")
    else:
        cli.check_writable(str(Path(bench.out).with_suffix(".csv")), "--out")


def main(argv=None):
    env_cfg, cfg, bench = job.bench_configs("push_to_success", __doc__.split("\n\n")[0], Bench, argv, check=check)
    if bench.replot:
        print(f"wrote {replot(Path(bench.replot))}")
        return None
    from mjx_declutter.env import make_env
    env = make_env(env_cfg, num_envs=cfg.num_envs)
    trainer = make_train(env, cfg)
    ts = trainer.init(jax.random.PRNGKey(cfg.seed))
    t0 = time.perf_counter()
    epoch = trainer.epoch.lower(ts).compile()
    compile_s = time.perf_counter() - t0
    device = jax.devices()[0]
    print(f"task {env_cfg.task} on {device.device_kind}: num_envs {cfg.num_envs}, n_cycles {cfg.n_cycles}, "
          f"n_batches {cfg.n_batches}, batch {cfg.batch_size}, noise {cfg.noise}; compile {compile_s:.1f} s",
          flush=True)
    out = Path(bench.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows, reached = [], None
    start = time.perf_counter()
    with open(out.with_suffix(".csv"), "w", newline="") as csv_file:  # row by row: a killed run keeps its curve
        writer = None
        for _ in range(bench.max_epochs):
            ts, m = epoch(ts)
            m = jax.device_get(m)
            wall = time.perf_counter() - start
            row = {"epoch": int(ts.epoch), "env_steps": int(ts.env_steps), "wall_s": wall,
                   "success_rate": float(m["success_rate"]), "return": float(m["return"]),
                   "train_success_rate": float(m["train/success_rate"]), "q_mean": float(m["q_mean"])}
            rows.append(row)
            print(json.dumps(row), flush=True)
            if writer is None:
                writer = csv.DictWriter(csv_file, fieldnames=list(row))
                writer.writeheader()
            writer.writerow(row)
            csv_file.flush()
            if reached is None and row["success_rate"] >= bench.target:
                reached = row
                break
            if wall > 60 * bench.max_minutes:
                break
    summary = {"device": device.device_kind, "compile_s": compile_s, "target": bench.target,
               "reached": reached is not None, "env_steps_to_target": reached and reached["env_steps"],
               "wall_s_to_target": reached and reached["wall_s"], "reference_env_steps": REFERENCE_ENV_STEPS,
               "final": rows[-1], "train": dataclasses.asdict(cfg), "env": dataclasses.asdict(env_cfg)}
    out.with_suffix(".json").write_text(json.dumps(summary, indent=1))
    title = f"{env_cfg.task}, {device.device_kind}, num_envs {cfg.num_envs}, noise {cfg.noise}"
    try:
        plot(rows, out.with_suffix(".png"), title)
    except ImportError:  # a bare GPU box: the CSV and JSON are written; --replot CSV draws it elsewhere
        print("matplotlib is not installed: no PNG (the CSV and JSON are written)")
    if reached:
        print(f"success {reached['success_rate']:.2f} >= {bench.target} after {reached['env_steps']} env steps, "
              f"{reached['wall_s']:.1f} s wall-clock (+{compile_s:.1f} s compile) on {device.device_kind}")
    else:
        print(f"not reached: best success {max(r['success_rate'] for r in rows):.2f} after "
              f"{rows[-1]['env_steps']} env steps, {rows[-1]['wall_s']:.1f} s")
    print(f"wrote {out.with_suffix('.csv')}, {out.with_suffix('.png')}, {out.with_suffix('.json')}")
    return summary


if __name__ == "__main__":
    main()
