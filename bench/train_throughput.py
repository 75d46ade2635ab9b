"""Training throughput: env steps per second *including* the DDPG updates, against num_envs.

    python bench/train_throughput.py --num-envs-list 64 256 1024 4096          # GPU
    python bench/train_throughput.py --num-envs-list 1 2 --n-cycles 1 --n-batches 2 --episode-length 5  # CPU smoke
    python bench/train_throughput.py --num-envs-list 16 --runs-list 1 8 32    # many learners in one program (--seeds)

Each point builds the learner, compiles one epoch (timed separately), then times --repeats epochs. Prints a
table and writes JSON (--out). With --runs-list each point also trains that many independent learners in one
program (make_train's runs, train --seeds): env steps/s and updates/s are then the program's, all runs together,
and ``speedup`` compares them with the one-run point of the same num_envs. Every EnvConfig / TrainConfig flag of
the train command is accepted too.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mjx_declutter import cli, job, sharding  # noqa: E402
from mjx_declutter.config import option  # noqa: E402
from mjx_declutter.ddpg_her import TrainConfig, init_keys, make_train  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Bench:
    num_envs_list: tuple[int, ...] = option((64, 256, 1024), "num_envs values to measure")
    runs_list: tuple[int, ...] = option((1,), "learners in one program at each num_envs (train --seeds)")
    repeats: int = option(2, "timed epochs per point (after the compiled first call)")
    out: str = option("bench/train_throughput.json", "JSON output path")


def measure(env, cfg: TrainConfig, repeats: int, mesh=None, runs: int = 1) -> dict:
    """Compile one epoch, run it once, then time ``repeats`` epochs on ``mesh`` (default: all devices); the
    throughputs count all ``runs`` learners of the program."""
    trainer = make_train(env, cfg, mesh, runs=runs)
    ts = trainer.init(init_keys(cfg.seed, runs))
    t0 = time.perf_counter()
    epoch = trainer.epoch.lower(ts).compile()
    compile_s = time.perf_counter() - t0
    ts, m = epoch(ts)  # warm-up epoch (first execution)
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for _ in range(repeats):
        ts, m = epoch(ts)
    jax.block_until_ready(m)
    seconds = (time.perf_counter() - t0) / repeats
    steps = runs * cfg.n_cycles * cfg.num_envs * env.episode_length
    test_steps = runs * cfg.n_test * cfg.num_envs * env.episode_length
    return {"num_envs": cfg.num_envs, "runs": runs, "epoch_s": seconds, "compile_s": compile_s,
            "env_steps_per_s": steps / seconds, "all_env_steps_per_s": (steps + test_steps) / seconds,
            "updates_per_s": runs * cfg.n_cycles * cfg.n_batches / seconds, "n_cycles": cfg.n_cycles,
            "n_batches": cfg.n_batches, "batch_size": cfg.batch_size}


def main(argv=None):
    def check(env_cfg, base, bench):  # each point's num_envs, not --num-envs, splits over every device
        for n in bench.num_envs_list:
            cli.check_number("--num-envs-list", n, 1)
            sharding.check_divisible(n, base.batch_size, jax.device_count())
        for k in bench.runs_list:
            cli.check_number("--runs-list", k, 1)
        cli.check_number("--repeats", bench.repeats, 1)
        cli.check_writable(bench.out, "--out")

    env_cfg, base, bench = job.bench_configs("train_throughput", __doc__.split("\n\n")[0], Bench, argv,
                                             check=check, sharded=False)
    from mjx_declutter.env import make_env
    device = jax.devices()[0]
    rows = []
    out = {"device": device.device_kind, "platform": device.platform, "task": env_cfg.task,
           "episode_length": env_cfg.episode_length, "env": dataclasses.asdict(env_cfg), "rows": rows}
    Path(bench.out).parent.mkdir(parents=True, exist_ok=True)
    print(f"task {env_cfg.task}, device {device.device_kind} ({device.platform}), T={env_cfg.episode_length}")
    print(f"{'num_envs':>9} {'runs':>5} {'impl':>5} {'env steps/s':>12} {'updates/s':>10} {'speedup':>8} "
          f"{'epoch s':>9} {'compile s':>10}")
    for n in bench.num_envs_list:
        env = make_env(env_cfg, num_envs=n)  # per n: Warp sizes its shared contact buffer for n envs
        one = None
        for k in bench.runs_list:
            row = {"impl": env.impl, **measure(env, dataclasses.replace(base, num_envs=n), bench.repeats, runs=k)}
            one = row if k == 1 else one
            row["speedup"] = row["env_steps_per_s"] / one["env_steps_per_s"] if one else None
            rows.append(row)
            speedup = f"{row['speedup']:>7.1f}x" if one else f"{'':>8}"
            print(f"{n:>9} {k:>5} {env.impl:>5} {row['env_steps_per_s']:>12.0f} {row['updates_per_s']:>10.1f} "
                  f"{speedup} {row['epoch_s']:>9.2f} {row['compile_s']:>10.1f}", flush=True)
            Path(bench.out).write_text(json.dumps(out, indent=1))  # after every row: a cut-off run keeps its rows
    print(f"wrote {bench.out}")
    return out


if __name__ == "__main__":
    main()
