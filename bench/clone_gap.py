"""Clone gap: how closely a policy trained on sweep demonstrations (--demo-episodes / --demo-envs) follows the
scripted sweep, on the sweep's own states and on its own.

For each driver (the sweep, then the trained mean policy) it plays held-out `multi` scenes in the checkpoint's
env and, at every step, asks both the policy and the sweep for an action on the same state. It prints, per
driver, the mean |policy - sweep| per action dimension, the mean |action| of each, the gap by quarter of the
episode and the gripper's mean height. A small gap on the sweep's states with a large one on the policy's own
says the clone is right where the demos go and wrong where it drifts (bench/RESULTS.md, "Session 10").

    python bench/clone_gap.py --checkpoint runs/declutter-multi-cpu-rays-exp1-time-plainbc --scenes 32
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mjx_declutter import checkpoint, cli, rollout  # noqa: E402
from mjx_declutter.ddpg_her import make_policy  # noqa: E402

PROG = "clone_gap"
SCENE_KEY = 0xC10E  # not a training --seed and not objects_revealed's HELD_OUT_KEY


def measure(env, policy, sweep, n: int, key) -> dict:
    """Per driver: per-step |policy - sweep| (T, 4), |policy| and |sweep| (T, 4), and gripper z (T,)."""
    import jax
    step = jax.jit(lambda s, a: jax.vmap(env.step)(s, a))
    both = jax.jit(lambda s, k: (policy(s, k), sweep(s, k)))
    out = {}
    for driver in ("sweep", "policy"):
        s = jax.jit(jax.vmap(env.reset))(jax.random.split(key, n))
        rec = {"gap": [], "policy": [], "sweep": [], "grip_z": []}
        for k in jax.random.split(jax.random.fold_in(key, 1), env.episode_length):
            a_p, a_s = (np.asarray(a) for a in both(s, k))
            rec["gap"].append(np.abs(a_p - a_s).mean(0))
            rec["policy"].append(np.abs(a_p).mean(0))
            rec["sweep"].append(np.abs(a_s).mean(0))
            rec["grip_z"].append(float(np.asarray(s.obs["observation"][:, 2]).mean()))
            s = step(s, a_s if driver == "sweep" else a_p)
        out[driver] = {k: np.asarray(v) for k, v in rec.items()}
    return out


def main(argv=None):
    p = cli.ArgumentParser(prog=PROG, description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, metavar="DIR", help="logdir of a train run (task declutter)")
    p.add_argument("--epoch", type=cli.at_least(1), default=None, help="the checkpoint's epoch (default: the newest)")
    p.add_argument("--scenes", type=cli.at_least(1), default=32, help="held-out scenes played per driver")
    p.add_argument("--out", help="write the figures as JSON here")
    a = p.parse_args(argv)
    from mjx_declutter import hed_flax
    try:
        if not os.path.isdir(a.checkpoint):
            raise ValueError(f"--checkpoint {a.checkpoint}: no such directory")
        if a.out:
            cli.check_writable(a.out, "--out")
        env, train_cfg, ts, _ = checkpoint.load_checkpoint(a.checkpoint, a.epoch)
        if env.cfg.task != "declutter":
            raise ValueError(f"--checkpoint {a.checkpoint} trained task {env.cfg.task!r}; the sweep is a "
                             "declutter policy")
    except (ValueError, hed_flax.WeightsError) as e:
        cli.fail(PROG, e)
    import jax
    res = measure(env, make_policy(env, train_cfg).mean(ts), rollout.sweep_policy(env), a.scenes,
                  jax.random.PRNGKey(SCENE_KEY))
    rows = {}
    print("| driver | mean abs(policy - sweep), x y z grip | abs(policy) | abs(sweep) | gap by quarter "
          "| grip z by quarter |")
    print("|---|---|---|---|---|---|")
    for driver, r in res.items():
        quarters = lambda x: [round(float(q.mean()), 3) for q in np.array_split(x, 4)]
        per_dim = lambda x: [round(float(v), 3) for v in x]
        row = {"gap": per_dim(r["gap"].mean(0)), "policy": per_dim(r["policy"].mean(0)),
               "sweep": per_dim(r["sweep"].mean(0)), "gap_quarters": quarters(r["gap"]),
               "grip_z_quarters": quarters(r["grip_z"]), "gap_t0": per_dim(r["gap"][0])}
        rows[driver] = row
        print(f"| {driver} | {row['gap']} | {row['policy']} | {row['sweep']} | {row['gap_quarters']} | "
              f"{row['grip_z_quarters']} |")
    if a.out:
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        with open(a.out, "w") as f:
            json.dump({"checkpoint": a.checkpoint, "scenes": a.scenes, "device": jax.devices()[0].device_kind,
                       "drivers": rows}, f, indent=1)


if __name__ == "__main__":
    main()
