"""Experiment 6: static counting under occlusion (thesis §8.3). On reset scenes of rising clutter, compare the
ground-truth number of objects, the objects a single static view shows (segmentation render) and the HED
contour counts (external and tree retrieval). No training: it shows how much one fixed view misses.

    python experiments/exp6_static_counting.py --quick    # 2 clutter levels x 2 scenes at 60x80, CPU
    python experiments/exp6_static_counting.py            # 11 levels x 64 scenes at 240x320
                                                          # -> docs/results/exp6_static_counting

Writes exp6_static_counting.csv (one row per scene), exp6_levels.csv (means and std per level),
exp6_static_counting.png and card.json.
"""
import os
import sys

import common
from mjx_declutter import cli

LEVELS = (1, 2, 3, 4, 6, 8, 12, 16, 20, 24, 30)
MULTI_MAX = 16  # the most objects of `multi`'s sizes that its spawn area holds; beyond, `dense`'s smaller sizes
QUICK_LEVELS = (3, 6)
MODES = ("external", "tree")


def clutter(n: int):
    """An EnvConfig with n objects, a stack of two per four objects, the `multi` preset's other settings (the
    `dense` preset's object sizes and spawn area above MULTI_MAX objects)."""
    from mjx_declutter import config
    stacks = n // 4
    return config.preset("multi" if n <= MULTI_MAX else "dense", n_objects=n, n_stacks=stacks, stack_height=2,
                         n_behind=min(stacks, n - 2 * stacks), n_registered=min(3, n),
                         n_registered_occluded=min(stacks, min(3, n) - 1), max_geom_pairs=-1, max_contact_points=-1)


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    args = common.parse("exp6_static_counting", __doc__, [str(n) for n in LEVELS + QUICK_LEVELS], argv,
                        training=False)
    import jax
    import numpy as np
    from mjx_declutter import contours, hed_flax
    from mjx_declutter.env import DeclutterEnv
    from mjx_declutter.perception import Perception, PerceptionConfig
    levels = QUICK_LEVELS if args.quick else LEVELS
    if args.only:
        levels = tuple(int(x) for x in args.only)
    scenes = 2 if args.quick else 64
    size = (60, 80) if args.quick else (240, 320)
    try:
        params = hed_flax.load_params()
    except hed_flax.WeightsError as e:
        cli.fail(args.prog, e)
    rows = []
    for n in levels:
        env = DeclutterEnv(clutter(n), num_envs=scenes)
        states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1000 + n), scenes))
        p = Perception(env, PerceptionConfig(render_height=size[0], render_width=size[1]), params)
        try:
            m = p.measure(states, keep_images=True)
        finally:
            p.close()
        counts = {mode: contours.count_contours(m.prob, contours.ContourConfig(mode=mode), p.roi) for mode in MODES}
        for i in range(scenes):
            rows.append({"objects": n, "scene": i, "visible": int(m.visible[i]),
                         **{f"contours_{mode}": int(counts[mode][i]) for mode in MODES}})
        print(f"{args.prog}: {n} objects: visible {m.visible.mean():.2f}, "
              + ", ".join(f"{mode} {counts[mode].mean():.2f}" for mode in MODES), file=sys.stderr, flush=True)
    os.makedirs(args.out, exist_ok=True)
    common.write_csv(os.path.join(args.out, "exp6_static_counting.csv"), rows)
    keys = ["visible"] + [f"contours_{mode}" for mode in MODES]
    table = []
    for n in levels:
        rs = [r for r in rows if r["objects"] == n]
        table.append({"objects": n, **{f"{k}_mean": float(np.mean([r[k] for r in rs])) for k in keys},
                      **{f"{k}_std": float(np.std([r[k] for r in rs])) for k in keys}})
    common.write_csv(os.path.join(args.out, "exp6_levels.csv"), table)
    plot(os.path.join(args.out, "exp6_static_counting.png"), table, keys, size)
    import json
    with open(os.path.join(args.out, "card.json"), "w") as f:
        json.dump({**common.card(), "quick": args.quick, "scenes_per_level": scenes, "render": size,
                   "levels": table}, f, indent=1)
    print(f"{args.prog}: wrote {args.out}", file=sys.stderr)
    return table


def plot(path, table, keys, size):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    n = np.array([t["objects"] for t in table])
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.plot(n, n, "k--", label="ground truth (objects on the table)")
    for k in keys:
        mu, sd = np.array([t[f"{k}_mean"] for t in table]), np.array([t[f"{k}_std"] for t in table])
        ax.errorbar(n, mu, yerr=sd, marker="o", capsize=3, label=k.replace("_", " "))
    ax.set(xlabel="objects on the table", ylabel="count", title=f"One static view, {size[0]}x{size[1]}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
