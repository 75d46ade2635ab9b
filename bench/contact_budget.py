"""Contact and constraint peaks per preset, the evidence behind the Warp backend's budgets (config.budget).

MuJoCo Warp allocates contacts (`nconmax` per env) and constraint rows (`njmax` per env) up front; past them it
drops contacts or rows and raises an overflow flag (docs/design.md, "Warp backend"). This script runs many
random episodes per preset in MuJoCo C (`mj_step`, from the env's own reset states and per-episode object
sizes), records the largest `ncon` and `nefc` of any physics step, and prints them beside the budgets that
`config.budget` derives from them.

Half the episodes use uniform random actions; the other half steer the gripper down into a random object and
through it (with noise), so that the peaks include the gripper pressing into clutter. With --warp the script
also steps a few envs of each preset under MJX impl='warp' and reports MuJoCo Warp's own per-env contact,
broad-phase pair and constraint peaks (slow on a CPU: minutes of kernel compilation per preset).

  python bench/contact_budget.py                              # all presets, 200 episodes each
  python bench/contact_budget.py --presets single --episodes 20 --warp --warp-envs 4
"""
import json
import os
import time

import jax
import mujoco
import numpy as np

from mjx_declutter import cli, config, scene
from mjx_declutter.env import FetchEnv, make_env


PROG = "contact_budget"


def _args(argv=None):
    p = cli.ArgumentParser(prog=PROG, description=__doc__.split("\n")[0])
    p.add_argument("--presets", nargs="+", default=list(config.PRESETS), choices=config.PRESETS)
    p.add_argument("--episodes", type=cli.at_least(1), default=200, help="MuJoCo C episodes per preset")
    p.add_argument("--seed", type=cli.at_least(0), default=0)
    p.add_argument("--warp", action="store_true", help="also measure MuJoCo Warp's own counts (slow on CPU)")
    p.add_argument("--warp-envs", type=cli.at_least(1), default=8, help="vmapped envs of the --warp measurement")
    p.add_argument("--warp-steps", type=cli.at_least(1), default=50, help="control steps of the --warp measurement")
    p.add_argument("--out", default=None, help="optional JSON output path")
    a = p.parse_args(argv)
    try:
        if a.warp:
            cli.check_module("warp", "warp-lang", "--warp")
        if a.out:
            cli.check_writable(a.out, "--out")
    except ValueError as e:
        p.error(str(e))
    return a


def _policy(env: FetchEnv, rng: np.random.Generator, d: mujoco.MjData, target: int, t: int):
    """Random action, or (target >= 0) a noisy dive into object `target`: above it, down, then through."""
    if target < 0:
        return rng.uniform(-1, 1, 4)
    obj = d.xpos[env.ids.obj_body[target]]
    grip = d.xpos[env.ids.gripper]
    goal = obj + np.array([0.0, 0.0, 0.08 if t < 10 else -0.05])
    if t >= 25:  # sweep sideways through the clutter
        goal = obj + np.array([0.1 * np.sign(np.sin(t)), 0.1, -0.05])
    a = np.clip((goal - grip) / env.cfg.action_scale, -1, 1)
    return np.clip(np.concatenate([a, [rng.uniform(-1, 1)]]) + rng.normal(0, 0.3, 4), -1, 1)


def measure_c(env: FetchEnv, episodes: int, seed: int) -> dict:
    """Peak ncon / nefc over every physics step of `episodes` episodes (half random, half dives)."""
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), episodes))
    m = mujoco.MjModel.from_xml_string(env.mjcf)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    ncon, nefc = [], []
    for i in range(episodes):
        env.write_mujoco(jax.tree_util.tree_map(lambda x: x[i], states), m, d)
        target = int(rng.integers(env.n_objects)) if (i % 2 and env.n_objects) else -1
        for t in range(env.episode_length):
            a = _policy(env, rng, d, target, t)
            grip = d.xpos[env.ids.gripper].copy()
            d.mocap_pos[0] = np.clip(grip + a[:3] * env.cfg.action_scale, env.grip_lo, env.grip_hi)
            grip_cmd = a[3] if env.cfg.task == "declutter" else 0.0
            d.ctrl[:] = np.clip(d.qpos[env.ids.finger_qpos] + grip_cmd * 0.05, *scene.FINGER_RANGE)
            for _ in range(env.cfg.substeps):  # step by step: the peak can sit inside a control step
                mujoco.mj_step(m, d)
                ncon.append(d.ncon)
                nefc.append(d.nefc)
            if not np.isfinite(d.qpos).all():
                break
    ncon, nefc = np.array(ncon), np.array(nefc)
    return {"steps": int(ncon.size), "ncon_peak": int(ncon.max()), "ncon_p99": float(np.percentile(ncon, 99)),
            "nefc_peak": int(nefc.max()), "nefc_p99": float(np.percentile(nefc, 99))}


def measure_warp(name: str, n: int, steps: int, seed: int) -> dict:
    """MuJoCo Warp's own peaks per env (nacon / n, ncollision / n, nefc) over n vmapped envs, random actions."""
    env = make_env(config.preset(name, impl="warp"), num_envs=n)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), n))
    actions = jax.random.uniform(jax.random.PRNGKey(seed + 1), (steps, n, 4), minval=-1, maxval=1)

    def substeps(s, a):  # the env's step; the counts are those of its last physics step (overflow: any step)
        s2 = jax.vmap(env.step)(s, a)
        impl = s2.data._impl
        return s2, (impl.nacon[0], impl.ncollision[0], impl.nefc.max(), s2.metrics["overflow"].max())

    t0 = time.perf_counter()
    _, (nacon, ncoll, nefc, ovf) = jax.jit(lambda s, a: jax.lax.scan(substeps, s, a))(state, actions)
    nacon, ncoll, nefc, ovf = jax.device_get((nacon, ncoll, nefc, ovf))
    return {"envs": n, "control_steps": steps, "seconds": time.perf_counter() - t0,
            "nacon_per_env_peak": float(nacon.max() / n), "ncollision_per_env_peak": float(ncoll.max() / n),
            "nefc_peak": int(nefc.max()), "overflow_steps": int((ovf > 0).sum()),
            "budget": {"nconmax": env.nconmax, "njmax": env.njmax}}


def main(argv=None):
    a = _args(argv)
    rows = {}
    print(f"{'preset':>7} {'objects':>7} {'steps':>7} {'ncon peak':>9} {'p99':>6} {'nefc peak':>9} {'p99':>6} "
          f"{'nconmax':>7} {'njmax':>6} {'s':>5}")
    for name in a.presets:
        cfg = config.preset(name)
        t0 = time.perf_counter()
        r = measure_c(make_env(cfg), a.episodes, a.seed)
        r["seconds"] = time.perf_counter() - t0
        r["nconmax"], r["njmax"] = config.budget(cfg)
        rows[name] = r
        print(f"{name:>7} {cfg.n_objects:>7} {r['steps']:>7} {r['ncon_peak']:>9} {r['ncon_p99']:>6.0f} "
              f"{r['nefc_peak']:>9} {r['nefc_p99']:>6.0f} {r['nconmax']:>7} {r['njmax']:>6} {r['seconds']:>5.0f}",
              flush=True)
    if a.warp:
        for name in a.presets:
            rows[name]["warp"] = w = measure_warp(name, a.warp_envs, a.warp_steps, a.seed)
            print(f"warp {name}: {json.dumps(w)}", flush=True)
    if a.out:
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        with open(a.out, "w") as f:
            json.dump({"episodes": a.episodes, "seed": a.seed, "presets": rows}, f, indent=1)


if __name__ == "__main__":
    main()
