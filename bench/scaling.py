"""Scaling: env steps/s and updates/s against the device count, the same learner on data meshes of 1, 2, 4, … devices.

    python bench/scaling.py --task push --num-envs 1024 --n-cycles 10                 # every device count up to all
    python bench/scaling.py --devices-list 1 --task push --num-envs 1024 --n-cycles 10  # one GPU
    XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu python bench/scaling.py --task reach \\
        --episode-length 5 --num-envs 1 --batch-size 16 --n-cycles 1 --n-batches 2 --layers 1 --hidden 16  # CPU smoke

Weak scaling (default): ``--num-envs`` and ``--batch-size`` are per device, so D devices run D× the envs and
D× the minibatch. ``--strong`` keeps them global (split over the devices), so more devices share the same work.
Each point builds the learner on the first D devices (sharding.py), compiles one epoch, runs one untimed epoch
and times ``--repeats`` more (bench/train_throughput.py's ``measure``). env steps/s counts training steps over the
whole epoch, updates included; updates/s counts optimisation steps, each of one global minibatch. Under several
processes (sharding.initialize) D counts devices of all hosts; only process 0 prints and writes the JSON.
"""
from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from train_throughput import measure  # noqa: E402

from mjx_declutter import cli, job, sharding  # noqa: E402
from mjx_declutter.config import option  # noqa: E402
from mjx_declutter.ddpg_her import TrainConfig  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Scaling:
    devices_list: tuple[int, ...] = option((), "device counts to measure; none: 1, 2, 4, … and all devices")
    strong: bool = option(False, "keep --num-envs and --batch-size global instead of per device")
    repeats: int = option(2, "timed epochs per point (after the compiled first call)")
    out: str = option("bench/results/scaling.json", "JSON output path")


def device_counts(requested: tuple[int, ...], available: int) -> list[int]:
    """The device counts to measure; raises ValueError for one above the devices available."""
    if not requested:
        counts = [1 << i for i in range(available.bit_length()) if 1 << i <= available]
        return counts + ([available] if counts[-1] != available else [])
    for d in requested:
        if not 1 <= d <= available:
            raise ValueError(f"--devices-list {d}: {available} device(s) available")
    return list(requested)


def main(argv=None):
    sharding.initialize()
    counts = []

    def check(env_cfg, base, bench):
        cli.check_number("--repeats", bench.repeats, 1)
        cli.check_writable(bench.out, "--out")
        counts.extend(device_counts(bench.devices_list, jax.device_count()))
        for d in counts:  # global sizes must split evenly (strong scaling)
            sharding.check_divisible(*_global(base, d, bench.strong), d)

    # sharded=False: the sizes are per device (weak scaling), and check() splits them for every point
    env_cfg, base, bench = job.bench_configs("scaling", __doc__.split("\n\n")[0], Scaling, argv, "scaling", check,
                                             sharded=False)
    from mjx_declutter.env import make_env
    device = jax.devices()[0]
    say = print if sharding.is_main() else (lambda *a, **k: None)
    say(f"task {env_cfg.task}, {device.device_kind} ({device.platform}) x{jax.device_count()}, "
        f"T={env_cfg.episode_length}, {'strong' if bench.strong else 'weak'} scaling, jax {jax.__version__}")
    say(f"{'devices':>7} {'num_envs':>9} {'batch':>6} {'env steps/s':>12} {'updates/s':>10} {'epoch s':>8} "
        f"{'compile s':>10} {'speed-up':>9}")
    rows = []
    for d in counts:
        num_envs, batch = _global(base, d, bench.strong)
        cfg = dataclasses.replace(base, num_envs=num_envs, batch_size=batch)
        env = make_env(env_cfg, num_envs=num_envs)  # per point, as train does (Warp sizes buffers for the batch)
        row = {"devices": d, "impl": env.impl,
               **measure(env, cfg, bench.repeats, sharding.make_mesh(jax.devices()[:d]))}
        row["speedup"] = row["env_steps_per_s"] / rows[0]["env_steps_per_s"] if rows else 1.0
        rows.append(row)
        say(f"{d:>7} {num_envs:>9} {batch:>6} {row['env_steps_per_s']:>12.0f} {row['updates_per_s']:>10.1f} "
            f"{row['epoch_s']:>8.2f} {row['compile_s']:>10.1f} {row['speedup']:>9.2f}", flush=True)
    out = {"device": device.device_kind, "platform": device.platform, "processes": jax.process_count(),
           "jax": jax.__version__, "task": env_cfg.task, "episode_length": env_cfg.episode_length,
           "mode": "strong" if bench.strong else "weak", "env": dataclasses.asdict(env_cfg),
           "train": dataclasses.asdict(base), "rows": rows}
    if sharding.is_main():
        Path(bench.out).parent.mkdir(parents=True, exist_ok=True)
        Path(bench.out).write_text(json.dumps(out, indent=1))
        say(f"wrote {bench.out}")
    return out


def _global(cfg: TrainConfig, devices: int, strong: bool) -> tuple[int, int]:
    """(num_envs, batch_size) of the whole mesh."""
    return (cfg.num_envs, cfg.batch_size) if strong else (cfg.num_envs * devices, cfg.batch_size * devices)


if __name__ == "__main__":
    main()
