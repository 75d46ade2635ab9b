"""Scripted push: a closed-loop pusher on the `push` task, stepped in MuJoCo C from the env's own resets.

It answers "can this scene be pushed as FetchPush can?" without learning. The pusher goes above the point behind
the box on the box-goal line, descends to push height, then pushes along the line and steers back onto it,
replanning from the box's position every control step. It reports the success rate (box within 5 cm of the goal
after 50 steps) and the box's largest tilt per episode. A tumbling box is what made push unlearnable before
commit 71d1cb4 (bench/RESULTS.md, "Push physics against FetchPush-v4").

    python bench/scripted_push.py --resets 300                          # the push preset
    python bench/scripted_push.py --resets 100 --timestep 0.0025 --substeps 16
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mjx_declutter import cli, config, scene  # noqa: E402

FINGER_HALF = 0.012  # half width of the closed finger pair (m)


def push_action(grip, box, goal, phase, half, z_lo):
    """One control step of the pusher: (action xyz in [-1, 1], next phase). Phases: 0 approach, 1 descend, 2 push."""
    d = goal[:2] - box[:2]
    dist = np.linalg.norm(d)
    if dist < 0.01:
        return np.zeros(3), phase
    u = d / dist
    n = np.array([-u[1], u[0]])
    behind = box[:2] - u * (half + FINGER_HALF + 0.012)
    z_push = max(box[2] - 0.005, z_lo)
    z_safe = box[2] + half + scene.FINGER_HALF_LENGTH + 0.02
    along, perp = (grip[:2] - box[:2]) @ u, (grip[:2] - box[:2]) @ n
    lost = abs(perp) > 0.6 * half or along > -half or grip[2] > z_push + 0.015
    if phase == 2 and lost:
        phase = 0
    off = np.linalg.norm(grip[:2] - behind)
    if phase == 0 and off < 0.012:
        phase = 1
    if phase == 1:
        phase = 0 if off > 0.02 else (2 if grip[2] < z_push + 0.008 else 1)
    if phase == 2:
        target = np.r_[grip[:2] + u * min(dist, 0.05) - n * perp * 0.5, z_push]
    elif phase == 1:
        target = np.r_[behind, z_push]
    else:  # approach high unless the straight path to `behind` clears the box
        seg = behind - grip[:2]
        t = np.clip((box[:2] - grip[:2]) @ seg / max(seg @ seg, 1e-12), 0.0, 1.0)
        clear = np.linalg.norm(grip[:2] + t * seg - box[:2]) > 1.42 * half + FINGER_HALF + 0.01
        if clear or grip[2] > z_safe - 0.01:
            target = np.r_[behind, min(grip[2], z_safe) if clear else z_safe]
        else:
            target = np.r_[grip[:2], z_safe + 0.01]  # rise in place before crossing over the box
    return np.clip((target - grip) / 0.05, -1.0, 1.0), phase


def run(env, resets: int, seed: int = 0):
    """Scripted pushes from `resets` env resets; returns per-episode success, final error (m) and max tilt (deg)."""
    import jax
    import mujoco
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), resets))
    m = env.mj_model
    d = mujoco.MjData(m)
    box = env.ids.obj_body[0]
    half = float(np.mean(env.cfg.free_size))
    ok, err, tilt = [], [], []
    for i in range(resets):
        env.write_mujoco(jax.tree_util.tree_map(lambda x: x[i], states), m, d)
        goal, phase, worst = np.asarray(states.info["goal"][i]), 0, 0.0
        for _ in range(env.episode_length):
            a, phase = push_action(d.xpos[env.ids.gripper].copy(), d.xpos[box].copy(), goal, phase, half,
                                   float(env.grip_lo[2]))
            env.step_mujoco(m, d, np.r_[a, 0.0])
            worst = max(worst, float(np.degrees(np.arccos(np.clip(d.xmat[box][8], -1.0, 1.0)))))
        e = float(np.linalg.norm(d.xpos[box] - goal))
        ok.append(e < env.cfg.distance_threshold)
        err.append(e)
        tilt.append(worst)
    return np.array(ok), np.array(err), np.array(tilt)


def main(argv=None):
    p = cli.ArgumentParser(prog="scripted_push", description=__doc__.split("\n\n")[0])
    p.add_argument("--resets", type=cli.at_least(1), default=100, help="episodes, one per env reset")
    p.add_argument("--seed", type=cli.at_least(0), default=0)
    p.add_argument("--timestep", type=cli.positive_float, default=None,
                   help="physics timestep (s); default: the preset's")
    p.add_argument("--substeps", type=cli.at_least(1), default=None, help="physics steps per control step")
    p.add_argument("--out", default=None, help="JSON output path")
    args = p.parse_args(argv)
    over = {k: v for k, v in (("timestep", args.timestep), ("substeps", args.substeps)) if v is not None}
    try:
        cfg = config.preset("push", **over).validate()
        if args.out:
            cli.check_writable(args.out, "--out")
    except ValueError as e:
        p.error(str(e))
    from mjx_declutter.env import make_env
    ok, err, tilt = run(make_env(cfg, num_envs=args.resets), args.resets, args.seed)
    row = {"timestep": cfg.timestep, "substeps": cfg.substeps, "resets": args.resets, "success": float(ok.mean()),
           "median_err_mm": float(np.median(err) * 1e3), "median_max_tilt_deg": float(np.median(tilt)),
           "tilt_over_30": float(np.mean(tilt > 30))}
    print(f"{'timestep':>9}{'substeps':>9}{'resets':>7}{'success':>8}{'err mm':>8}{'tilt deg':>9}{'>30 deg':>8}")
    print(f"{row['timestep']:>9}{row['substeps']:>9}{row['resets']:>7}{row['success']:>8.2f}"
          f"{row['median_err_mm']:>8.1f}{row['median_max_tilt_deg']:>9.1f}{row['tilt_over_30']:>8.2f}")
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        Path(args.out).write_text(json.dumps(row, indent=1))
    return row


if __name__ == "__main__":
    main()
