"""Physics timestep x substeps at a fixed 40 ms control period: stack stability, push faithfulness and cost.

Every setting steps the same scenes (the default env's `reset` states, written into MuJoCo C with
`env.write_mujoco`; only `opt.timestep` and the substep count change), with the env's solver settings
(implicitfast, Newton `solver_iterations` / `ls_iterations`) and its own C peer of `step` (`step_mujoco`).

  rest  the arm parked (zero action) for `--steps` control steps: the largest displacement of any object from
        its start, the stacks whose upper object fell more than half its height, runs that went non-finite or
        that MuJoCo C reset after a bad qacc.
  push  a scripted push: the gripper goes above a point 8 cm behind a free object (straight up first where it
        starts below CLEAR_Z, as push's does at the box's height, so that it does not clip the box), down to its
        lowest height and sweeps through the object (boxes first; single and multi have only capsules and spheres free),
        then rests. The actions are recorded once, closed loop, on the reference setting and replayed
        unchanged on every setting (open loop); the error is the pushed object's final position (and the
        worst other object's, and the gripper path's) against the reference. "closed" reruns the same
        waypoint controller on each setting instead, as a policy would correct the gripper.
  cost  env (control) steps/s of those runs, MuJoCo C on one thread; with --mjx also MJX (jax backend,
        `DeclutterEnv` built with that setting, envs batched with lax.map as the CPU tests do) on
        --mjx-presets, from the same states and open-loop actions, compared with the C runs.

The `push` preset (FetchPush, one 5 cm box) is in the default list: the cleanest push, nothing rolls.

  python bench/substeps.py --out bench/results/substeps_cpu.json
  python bench/substeps.py --quick --out /tmp/substeps_quick.json      # smoke run: single, 2 scenes, no MJX
"""
import argparse
import copy
import dataclasses
import datetime
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's package
from mjx_declutter import cli, config, scene  # noqa: E402
from mjx_declutter.env import make_env  # noqa: E402

SETTINGS = ("1x40", "0.5x80", "2x20", "4x10", "5x8", "8x5", "10x4", "20x2")  # timestep in ms x substeps
REFERENCE = "1x40"
PRE_PUSH = 0.08  # the gripper comes down this far behind the pushed object (m)
CLEARANCE = 0.06  # no other object centre within this of the pre-push point (m)
CLEAR_Z = scene.TABLE_TOP + 0.1  # grip point below this: rise straight up before moving sideways (m)


def setting(text: str) -> str:
    """argparse type of a setting 'MSxN': a finite timestep > 0 ms times N >= 1 substeps."""
    try:
        dt, n = parse(text)
        ok = math.isfinite(dt) and dt > 0 and n >= 1
    except ValueError:
        ok = False
    if not ok:
        raise argparse.ArgumentTypeError(f"must be timestep (ms) x substeps, e.g. 5x8, with both > 0, got {text}")
    return text


def _args(argv=None):
    p = cli.ArgumentParser(prog="substeps", description=__doc__.split("\n")[0])
    p.add_argument("--presets", nargs="+", default=["single", "multi", "dense", "push"], choices=config.PRESETS)
    p.add_argument("--settings", nargs="+", type=setting, default=list(SETTINGS), help="timestep (ms) x substeps")
    p.add_argument("--reference", type=setting, default=REFERENCE,
                   help="the setting every push is compared against")
    p.add_argument("--seeds", type=cli.at_least(1), default=8, help="random reset scenes per preset")
    p.add_argument("--steps", type=cli.at_least(1), default=50, help="control steps per run (50 = 2 s at 40 ms)")
    p.add_argument("--mjx", nargs="*", type=setting, default=["5x8", "2x20"],
                   help="settings also run in MJX (none given: skip)")
    p.add_argument("--mjx-presets", nargs="+", default=["single", "push"], choices=config.PRESETS)
    p.add_argument("--quick", action="store_true",
                   help="smoke run: single, 2 scenes, the reference, the default and 20x2, no MJX")
    p.add_argument("--out", default="substeps.json", help="JSON output path")
    a = p.parse_args(argv)
    try:
        cli.check_writable(a.out, "--out")
    except ValueError as e:
        p.error(str(e))
    if a.quick:
        a.presets, a.seeds, a.settings, a.mjx = ["single"], 2, [a.reference, default_setting(), "20x2"], []
    a.settings = list(dict.fromkeys([a.reference] + a.settings))  # the reference first, no repeats
    return a


def default_setting() -> str:
    """EnvConfig's timestep x substeps as a setting string ('5x8')."""
    cfg = config.EnvConfig()
    return f"{cfg.timestep * 1e3:g}x{cfg.substeps}"


def parse(setting: str):
    """'5x8' -> (0.005, 8)."""
    ms, n = setting.split("x")
    return float(ms) / 1e3, int(n)


def _index(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _run(env, m, state_i, substeps, actions=None, plan=None):
    """One C run from `state_i`: recorded actions, or (plan) the closed-loop push; returns its trajectory."""
    d = mujoco.MjData(m)
    env.write_mujoco(state_i, m, d)
    peer = copy.copy(env)  # the env's own C peer of `step`, with this setting's substep count
    peer.cfg = dataclasses.replace(env.cfg, substeps=substeps)
    objs, grips, acts = [], [], []
    wall = 0.0
    for t in range(len(actions) if actions is not None else plan["steps"]):
        a = actions[t] if actions is not None else _controller(env, plan, d.xpos[env.ids.gripper], t)
        t0 = time.perf_counter()
        peer.step_mujoco(m, d, a)
        wall += time.perf_counter() - t0
        objs.append(d.xpos[env.ids.obj_body].copy())
        grips.append(d.xpos[env.ids.gripper].copy())
        acts.append(a)
    bad_qacc = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
    finite = np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all() and np.isfinite(objs).all()
    return {"obj": np.array(objs), "grip": np.array(grips), "action": np.array(acts, np.float32), "wall": wall,
            "blowup": bool(bad_qacc > 0 or not finite)}


def push_plan(env, state_i, steps):
    """Waypoints of the scripted push, or None when no free object has a clear pre-push point."""
    pos = np.asarray(state_i.data.xpos[env.ids.obj_body])
    lo = np.subtract(scene.TABLE_POS, scene.TABLE_HALF) + 0.03  # pre-push point and push end stay on the table
    hi = np.add(scene.TABLE_POS, scene.TABLE_HALF) - 0.03
    # Boxes first: they slide; a lying capsule or a sphere rolls on past the push (single's free one is a capsule).
    order = {"box": 0, "capsule": 1, "sphere": 2}
    free = sorted((i for i, s in enumerate(env.slots) if s.role == "free"),
                  key=lambda i: order[env.slots[i].shape])
    for i in free:
        others = np.delete(pos[:, :2], i, 0)
        for ang in np.arange(8) * np.pi / 4:
            u = np.array([np.cos(ang), np.sin(ang)])
            pre = pos[i, :2] - u * PRE_PUSH
            end = pos[i, :2] + u * 0.12
            if (np.linalg.norm(others - pre, axis=-1).min(initial=1.0) > CLEARANCE
                and (pre > lo).all() and (pre < hi).all() and (end > lo).all() and (end < hi).all()):
                return {"obj": i, "shape": env.slots[i].shape, "u": u, "pre": pre, "low": float(env.grip_lo[2]),
                        "steps": steps}
    return None


def _controller(env, plan, grip, t):
    """Above the pre-push point (14 steps; straight up first from below CLEAR_Z), down (10), sweep along u at 0.3
    (16), then rest (the remaining)."""
    pre, low, u = plan["pre"], plan["low"], plan["u"]
    if t < 24:
        target = np.r_[pre, 0.62 if t < 14 else low]
        if t < 14 and grip[2] < CLEAR_Z:  # push starts at the box's height: clear it before moving over it
            target[:2] = grip[:2]
        a = np.clip((target - grip) / env.cfg.action_scale, -1, 1)
    elif t < 40:
        a = np.r_[u * 0.3, np.clip((low - grip[2]) / env.cfg.action_scale, -1, 1)]
    else:
        a = np.zeros(3)
    return np.r_[a, 0.0].astype(np.float32)


def rest_stats(env, state_i, traj):
    """Largest displacement (m) of any object, and how many stacked upper objects fell > half their height."""
    obj0 = np.asarray(state_i.data.xpos[env.ids.obj_body])
    moved = float(np.linalg.norm(traj["obj"] - obj0, axis=-1).max()) if np.isfinite(traj["obj"]).all() else np.inf
    hh = np.asarray(env.half_height(jnp.asarray(state_i.info["scene"]["size"])))
    upper = np.array([i for i, s in enumerate(env.slots) if s.stack >= 0 and s.level >= 1], np.int32)
    fell = (traj["obj"][:, upper, 2].min(0) < obj0[upper, 2] - hh[upper]) if len(upper) else np.zeros(0, bool)
    return moved, int(fell.sum())


def push_stats(plan, traj, ref):
    """Errors (m) against the reference trajectory: pushed object final, worst other final, gripper path."""
    i = plan["obj"]
    err = np.linalg.norm(traj["obj"][-1] - ref["obj"][-1], axis=-1)
    return {"shape": plan["shape"], "obj_err": float(err[i]), "others_err": float(np.delete(err, i).max(initial=0.0)),
            "grip_err": float(np.linalg.norm(traj["grip"] - ref["grip"], axis=-1).max()),
            "travel": float(np.linalg.norm(ref["obj"][-1, i, :2] - ref["obj"][0, i, :2]))}


def sweep_c(env, states, settings, reference, steps):
    """Rest and push runs of every setting on every scene; returns per-setting lists and the reference runs."""
    m = mujoco.MjModel.from_xml_string(env.mjcf)
    n = states.data.qpos.shape[0]
    out = {s: {"rest_mm": [], "toppled": 0, "blowups": 0, "push": [], "closed": [], "wall": 0.0, "control_steps": 0}
           for s in settings}
    refs, plans = [], []
    for k in range(n):
        st = _index(states, k)
        plan = push_plan(env, st, steps)
        plans.append(plan)
        dt, sub = parse(reference)
        m.opt.timestep = dt
        refs.append(_run(env, m, st, sub, plan=plan) if plan else None)
    for s in settings:
        dt, sub = parse(s)
        m.opt.timestep = dt
        r = out[s]
        for k in range(n):
            st = _index(states, k)
            rest = _run(env, m, st, sub, actions=np.zeros((steps, 4), np.float32))
            moved, fell = rest_stats(env, st, rest)
            r["rest_mm"].append(moved * 1e3)
            r["toppled"] += fell
            r["blowups"] += rest["blowup"]
            r["wall"] += rest["wall"]
            r["control_steps"] += steps
            if plans[k]:
                push = _run(env, m, st, sub, actions=refs[k]["action"])
                closed = _run(env, m, st, sub, plan=plans[k])
                r["push"].append(push_stats(plans[k], push, refs[k]))
                r["closed"].append(push_stats(plans[k], closed, refs[k]))
                r["blowups"] += push["blowup"] + closed["blowup"]
                r["wall"] += push["wall"] + closed["wall"]
                r["control_steps"] += 2 * steps
    return out, refs, plans


def sweep_mjx(name, states, settings, refs, plans, c_runs, steps):
    """MJX (jax backend) rest and push runs from the same states and actions; errors against the C runs."""
    rows = {}
    n = states.data.qpos.shape[0]
    have = [k for k in range(n) if plans[k]]
    push_actions = jnp.asarray(np.stack([refs[k]["action"] if plans[k] else np.zeros((steps, 4), np.float32)
                                         for k in range(n)]))
    for s in settings:
        dt, sub = parse(s)
        env = make_env(config.preset(name, timestep=dt, substeps=sub), num_envs=n)

        def rollout(state, actions):
            def body(st, a):
                st = env.step(st, a)
                return st, (st.data.xpos[env.ids.obj_body], st.data.xpos[env.ids.gripper])
            return jax.lax.scan(body, state, actions)[1]

        run = jax.jit(lambda sts, acts: jax.lax.map(lambda sa: rollout(*sa), (sts, acts)))
        t0 = time.perf_counter()
        jax.block_until_ready(run(states, jnp.zeros((n, steps, 4))))
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        rest_obj, _ = jax.tree_util.tree_map(np.asarray, jax.block_until_ready(run(states, jnp.zeros((n, steps, 4)))))
        push_obj, push_grip = jax.tree_util.tree_map(np.asarray, run(states, push_actions))
        wall = time.perf_counter() - t0
        rest = [rest_stats(env, _index(states, k), {"obj": rest_obj[k]}) for k in range(n)]
        traj = lambda k: {"obj": push_obj[k], "grip": push_grip[k]}
        vs_ref = [push_stats(plans[k], traj(k), refs[k]) for k in have]
        vs_c = [push_stats(plans[k], traj(k), c_runs[s][k]) for k in have] if s in c_runs else []
        rows[s] = {"rest_mm_max": max(r[0] for r in rest) * 1e3, "toppled": sum(r[1] for r in rest),
                   "nonfinite": int((~np.isfinite(rest_obj)).any((1, 2, 3)).sum() + (~np.isfinite(push_obj)).any(
                       (1, 2, 3)).sum()),
                   "push_vs_ref": _summary(vs_ref), "push_vs_c_same": _summary(vs_c),
                   "env_steps_per_s": 2 * n * steps / wall, "compile_s": compile_s}
        print(f"mjx {name} {s}: {json.dumps(_round(rows[s]))}", flush=True)
    return rows


def c_push_runs(env, states, plans, refs, settings, steps):
    """The C push trajectories of `settings` (for the MJX-vs-C comparison at the same setting)."""
    m = mujoco.MjModel.from_xml_string(env.mjcf)
    out = {}
    for s in settings:
        dt, sub = parse(s)
        m.opt.timestep = dt
        out[s] = [(_run(env, m, _index(states, k), sub, actions=refs[k]["action"]) if plans[k] else None)
                  for k in range(len(plans))]
    return out


def _summary(pushes):
    if not pushes:
        return {}
    col = lambda k: np.array([p[k] for p in pushes]) * 1e3
    return {"obj_err_median_mm": float(np.median(col("obj_err"))), "obj_err_max_mm": float(col("obj_err").max()),
            "others_err_max_mm": float(col("others_err").max()), "grip_err_max_mm": float(col("grip_err").max()),
            "travel_median_mm": float(np.median(col("travel"))), "pushes": len(pushes),
            "shapes": sorted({p["shape"] for p in pushes})}


def _round(x):
    if isinstance(x, dict):
        return {k: _round(v) for k, v in x.items()}
    return round(x, 3) if isinstance(x, float) else x


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor()


def main(argv=None):
    a = _args(argv)
    meta = {"cpu": _cpu(), "cpu_count": os.cpu_count(), "platform": platform.platform(),
            "python": sys.version.split()[0], "mujoco": mujoco.__version__, "jax": jax.__version__,
            "jax_device": jax.devices()[0].device_kind,
            "date": datetime.date.today().isoformat(), "command": " ".join(["python"] + sys.argv),
            "seeds": a.seeds, "steps": a.steps, "reference": a.reference, "c_threads": 1}
    print(f"{meta['cpu']}, {meta['cpu_count']} CPUs, {meta['platform']}; MuJoCo C on 1 thread, reference {a.reference}")
    header = (f"{'preset':<7}{'setting':>9}{'rest max mm':>12}{'toppled':>8}{'blowups':>8}{'open med mm':>12}"
              f"{'open max mm':>12}{'others mm':>10}{'grip mm':>8}{'closed med':>11}{'closed max':>11}"
              f"{'C env st/s':>11}")
    results, mjx_rows = [], {}
    for name in a.presets:
        env = make_env(config.preset(name), num_envs=a.seeds)
        meta.setdefault("solver", {"iterations": env.cfg.solver_iterations, "ls_iterations": env.cfg.ls_iterations,
                                   "integrator": "implicitfast", "cone": "pyramidal"})
        states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), a.seeds))
        c, refs, plans = sweep_c(env, states, a.settings, a.reference, a.steps)
        print(header)
        for s in a.settings:
            r = c[s]
            p, q = _summary(r["push"]), _summary(r["closed"])
            row = {"preset": name, "setting": s, "timestep": parse(s)[0], "substeps": parse(s)[1],
                   "rest_mm_max": float(max(r["rest_mm"])), "rest_mm_median": float(np.median(r["rest_mm"])),
                   "toppled": r["toppled"], "blowups": r["blowups"], **p,
                   "closed_obj_err_median_mm": q.get("obj_err_median_mm"),
                   "closed_obj_err_max_mm": q.get("obj_err_max_mm"),
                   "c_env_steps_per_s": r["control_steps"] / r["wall"],
                   "c_physics_steps_per_s": r["control_steps"] * parse(s)[1] / r["wall"]}
            results.append(row)
            print(f"{name:<7}{s:>9}{row['rest_mm_max']:>12.2f}{row['toppled']:>8}{row['blowups']:>8}"
                  f"{p.get('obj_err_median_mm', np.nan):>12.1f}{p.get('obj_err_max_mm', np.nan):>12.1f}"
                  f"{p.get('others_err_max_mm', np.nan):>10.1f}{p.get('grip_err_max_mm', np.nan):>8.1f}"
                  f"{q.get('obj_err_median_mm', np.nan):>11.1f}{q.get('obj_err_max_mm', np.nan):>11.1f}"
                  f"{row['c_env_steps_per_s']:>11.0f}", flush=True)
        if a.mjx and name in a.mjx_presets:
            same = c_push_runs(env, states, plans, refs, [s for s in a.mjx if s != a.reference], a.steps)
            same[a.reference] = refs
            mjx_rows[name] = sweep_mjx(name, states, a.mjx, refs, plans, same, a.steps)
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        with open(a.out, "w") as f:  # after every preset, so a cut-off run keeps what it measured
            json.dump({"meta": meta, "results": results, "mjx": mjx_rows}, f, indent=1)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
