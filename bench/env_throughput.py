"""Environment throughput: MJX (jit(vmap(step)) inside lax.scan) against MuJoCo C through mujoco.rollout.

For each preset, num_envs and MJX backend (--impl jax warp) it prints env steps/s (control steps) and physics
steps/s (x substeps), and writes them to JSON with the device and CPU count. MJX is timed after a warm-up
call, with block_until_ready; a row also counts the envs whose Warp budget overflowed (a fast but wrong run
shows there, not silently). The MuJoCo C peer steps the same compiled model (the object sizes of env 0) from
env 0's reset state, under random finger and mocap controls, on all CPU cores; it runs once per preset and
num_envs, beside every backend.

  python bench/env_throughput.py --impl jax warp --out /tmp/env_throughput.json
  python bench/env_throughput.py --presets single --num-envs 1 4 --steps 5      # a CPU smoke run
  python bench/env_throughput.py --presets multi --ray-count 0 60 --no-c          # the ray-cast count's cost
"""
import dataclasses
import json
import os
import platform
import time

import jax
import mujoco
import numpy as np
from mujoco import rollout

from mjx_declutter import cli, config
from mjx_declutter.env import FetchEnv, make_env


PROG = "env_throughput"


def _args(argv=None):
    p = cli.ArgumentParser(prog=PROG, description=__doc__.split("\n")[0])
    p.add_argument("--presets", nargs="+", default=["single", "multi", "dense"], choices=config.PRESETS)
    p.add_argument("--num-envs", nargs="+", type=cli.at_least(1), default=[1, 64, 256, 1024, 4096])
    p.add_argument("--steps", type=cli.at_least(1), default=50, help="control steps per timed call (one episode)")
    p.add_argument("--repeats", type=cli.at_least(1), default=3, help="timed calls per point; the best is reported")
    p.add_argument("--impl", nargs="+", default=["jax"], choices=config.IMPLS, help="MJX backends to measure")
    p.add_argument("--ray-count", nargs="+", type=cli.at_least(0), default=[0],
                   help="EnvConfig.ray_count values to measure (0: off; >0: a ray-cast count every step)")
    p.add_argument("--no-c", action="store_true", help="skip the MuJoCo C peer")
    p.add_argument("--c-threads", type=cli.at_least(1), default=os.cpu_count() or 1, help="threads for mujoco.rollout")
    p.add_argument("--out", default="env_throughput.json", help="JSON output path")
    a = p.parse_args(argv)
    try:
        if "warp" in a.impl:
            cli.check_module("warp", "warp-lang", "--impl warp")
        cli.check_writable(a.out, "--out")
    except ValueError as e:
        p.error(str(e))
    return a


def bench_mjx(env: FetchEnv, n: int, steps: int, repeats: int):
    """Best wall time of one lax.scan over `steps` vmapped control steps of n envs, and the envs that
    overflowed a Warp budget or blew up (the flags stay set: no auto-reset here)."""
    reset = jax.jit(jax.vmap(env.reset))

    @jax.jit
    def run(state, actions):
        return jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a), None), state, actions)[0]

    state = reset(jax.random.split(jax.random.PRNGKey(0), n))
    actions = jax.random.uniform(jax.random.PRNGKey(1), (steps, n, 4), minval=-1, maxval=1)
    final = jax.block_until_ready(run(state, actions))  # compile + warm-up
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(state, actions))
        best = min(best, time.perf_counter() - t0)
    return best, int(final.info["overflow"].sum()), int(final.info["blowup"].sum())


def bench_c(env: FetchEnv, n: int, steps: int, repeats: int, threads: int) -> float:
    """Best wall time of mujoco.rollout: n rollouts of steps * substeps physics steps, `threads` MjData."""
    m = mujoco.MjModel.from_xml_string(env.mjcf)
    d = mujoco.MjData(m)
    # A jax-backend twin gives the reset state: Warp's batched Data holds arrays shared by all worlds (the
    # contact pool), which a per-env slice cannot take; the model and the reset draw are the same.
    twin = env if env.impl == "jax" else make_env(dataclasses.replace(env.cfg, impl="jax"), num_envs=n)
    state = jax.vmap(twin.reset)(jax.random.PRNGKey(0)[None])
    twin.write_mujoco(jax.tree_util.tree_map(lambda x: x[0], state), m, d)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state0, spec)
    nphys = steps * env.cfg.substeps
    rng = np.random.default_rng(0)
    # Controls: finger targets and a mocap random walk, each held for one control step.
    fingers = rng.uniform(0.0, 0.05, (n, steps, 1, 2)).repeat(env.cfg.substeps, 2).reshape(n, nphys, 2)
    walk = np.cumsum(rng.uniform(-1, 1, (n, steps, 1, 3)) * env.cfg.action_scale * 0.5, axis=1)
    mocap = (d.mocap_pos[0] + walk).repeat(env.cfg.substeps, 2).reshape(n, nphys, 3)
    control = np.concatenate([fingers, mocap], -1)
    cspec = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_MOCAP_POS
    datas = [mujoco.MjData(m) for _ in range(threads)]
    init = np.tile(state0, (n, 1))
    rollout.rollout(m, datas, init[:1], control[:1, :2], control_spec=cspec)  # warm-up
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        rollout.rollout(m, datas, init, control, control_spec=cspec, persistent_pool=True)
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None):
    args = _args(argv)
    device = jax.devices()[0]
    meta = {"device": device.device_kind, "platform": device.platform, "cpu_count": os.cpu_count(),
            "c_threads": args.c_threads, "host": platform.node(), "jax": jax.__version__,
            "mujoco": mujoco.__version__, "steps": args.steps}
    rows = []
    print(f"device {meta['device']} ({meta['platform']}), {meta['cpu_count']} CPUs, "
          f"C peer on {args.c_threads} threads")
    header = (f"{'preset':<8}{'envs':>6}{'impl':>5}{'rays':>5}{'substeps':>9}{'MJX env st/s':>14}"
              f"{'MJX phys st/s':>15}{'C env st/s':>12}{'C phys st/s':>13}{'MJX/C':>7}{'overflow':>9}{'blowup':>7}")
    print(header)
    for name in args.presets:
        for n in args.num_envs:
            c_row = {}
            for impl, rays in [(i, r) for i in args.impl for r in args.ray_count]:
                env = make_env(config.preset(name, impl=impl, ray_count=rays), num_envs=n)  # Warp: buffer for n
                sub = env.cfg.substeps
                t_mjx, overflow, blowup = bench_mjx(env, n, args.steps, args.repeats)
                if not args.no_c and not c_row:
                    t_c = bench_c(env, n, args.steps, args.repeats, args.c_threads)
                    c_row = dict(c_env_steps_per_s=n * args.steps / t_c,
                                 c_physics_steps_per_s=n * args.steps * sub / t_c)
                row = {"preset": name, "num_envs": n, "impl": env.impl, "ray_count": rays, "substeps": sub,
                       "timestep": env.cfg.timestep, "nconmax": env.nconmax, "njmax": env.njmax,
                       "overflow_envs": overflow, "blowup_envs": blowup,
                       "mjx_env_steps_per_s": n * args.steps / t_mjx,
                       "mjx_physics_steps_per_s": n * args.steps * sub / t_mjx, **c_row}
                rows.append(row)
                c_env, c_phys = row.get("c_env_steps_per_s", np.nan), row.get("c_physics_steps_per_s", np.nan)
                print(f"{name:<8}{n:>6}{env.impl:>5}{rays:>5}{sub:>9}{row['mjx_env_steps_per_s']:>14.0f}"
                      f"{row['mjx_physics_steps_per_s']:>15.0f}{c_env:>12.0f}{c_phys:>13.0f}"
                      f"{row['mjx_env_steps_per_s'] / c_env:>7.2f}{overflow:>9}{blowup:>7}", flush=True)
                os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
                with open(args.out, "w") as f:  # after every row, so a cut-off run keeps what it measured
                    json.dump({"meta": meta, "results": rows}, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
