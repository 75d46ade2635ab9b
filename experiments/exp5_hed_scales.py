"""Experiment 5: the HED input scales of thesis Table 7.3 on the `multi` preset (§7.3.2, §8.2.1): per scale,
the contour counts, the reward signal they give and what each scale costs per epoch.

    python experiments/exp5_hed_scales.py --quick         # toy sizes 60x80 and 72x96 on CPU
    python experiments/exp5_hed_scales.py                 # 360x420 ... 1080x2060 -> docs/results/exp5_hed_scales
    python experiments/exp5_hed_scales.py --static        # no training: the same sweep episodes seen at each scale

Writes exp5_hed_scales.csv (every epoch), exp5_hed_scales.png (reward), exp5_scales.csv and exp5_scales.png
(per scale: epochs reached, mean contours at start/end, reward, seconds of render/HED/count per epoch, loop's
time share). The scales reach different epochs in the same time, so exp5_scales.csv also gives each scale's
return over the epochs that every scale reached (`return_common`, plotted), and its costs leave out epoch 1,
whose epoch end includes compiling HED at that scale, wherever the scale has a later epoch.

``--static`` trains nothing. It plays one episode of the scripted sweep on held-out `multi` scenes, then measures
the same start and end states at every scale. So the scales differ only in what HED sees, and the
contour gain (the reward signal of Table 7.1's `contours_vs_start`) can be held against the objects the episode
really revealed (segmentation). Writes exp5_static.csv (a row per scale and scene), exp5_static_scales.csv,
exp5_static.png and card.json. Its cost per image is that of this machine.
"""
import os
import sys

import common

SIZES = ((360, 420), (420, 560), (560, 720), (720, 1080), (1080, 2060))  # Table 7.3 (rows x columns)
QUICK_SIZES = ((60, 80), (72, 96))
COLUMNS = ("perception/contours_start", "perception/contours", "perception/contours_max", "perception/return",
           "perception/render_s", "perception/hed_s", "perception/count_s", "epoch_end_share")


def variants(sizes):
    return {f"{h}x{w}": ["--render-height", str(h), "--render-width", str(w)] for h, w in sizes}


COSTS = ("perception/render_s", "perception/hed_s", "perception/count_s", "epoch_end_share")


def per_scale(args, rows):
    """One row per scale: means over seeds and epochs of COLUMNS (of COSTS, over epochs 2 on where the scale has
    them), and the mean return over the epochs that every scale reached."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    labels = list(dict.fromkeys(r["variant"] for r in rows))
    reached = {label: {int(r["epoch"]) for r in rows if r["variant"] == label} for label in labels}
    common_epochs = set.intersection(*reached.values())

    def mean(c, rs):
        return float(np.mean([r.get(c, np.nan) for r in rs]))

    table = []
    for label in labels:
        rs = [r for r in rows if r["variant"] == label]
        warm = [r for r in rs if int(r["epoch"]) > 1] or rs
        table.append({"scale": label, "epochs": len(reached[label]), "common_epochs": len(common_epochs),
                      "return_common": mean("perception/return", [r for r in rs if int(r["epoch"]) in common_epochs]),
                      "cost_from_epoch": int(min(r["epoch"] for r in warm)),
                      **{c: mean(c, warm if c in COSTS else rs) for c in COLUMNS}})
    common.write_csv(os.path.join(args.out, "exp5_scales.csv"), table)
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    x = np.arange(len(table))
    names = [t["scale"] for t in table]
    axes[0].bar(x - 0.2, [t["perception/contours_start"] for t in table], 0.4, label="start")
    axes[0].bar(x + 0.2, [t["perception/contours"] for t in table], 0.4, label="end")
    axes[0].set(title="contour count", xticks=x, xticklabels=names)
    axes[0].legend()
    axes[1].bar(x, [t["return_common"] for t in table])
    for i, t in enumerate(table):  # what each scale reached, of which the bars use the common epochs
        axes[1].annotate(f"{t['epochs']} ep.", (i, t["return_common"]), ha="center", va="bottom", fontsize=8)
    axes[1].set(title=f"mean return, the {len(common_epochs)} epoch(s) every scale reached", xticks=x,
                xticklabels=names)
    axes[2].bar(x - 0.2, [t["perception/render_s"] for t in table], 0.4, label="render s")
    axes[2].bar(x + 0.2, [t["perception/hed_s"] for t in table], 0.4, label="HED s")
    axes[2].set(title="perception seconds per epoch (from epoch 2)", xticks=x, xticklabels=names)
    axes[2].legend()
    for ax in axes:
        ax.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "exp5_scales.png"), dpi=120)
    plt.close(fig)


STATIC_SCENES, QUICK_STATIC_SCENES = 16, 3


def static(argv):
    """The --static experiment; returns the per-scale table."""
    args = common.parse("exp5_hed_scales", __doc__, [f"{h}x{w}" for h, w in SIZES + QUICK_SIZES], argv,
                          training=False)
    import jax
    import numpy as np
    from mjx_declutter import cli, config, hed_flax, rollout
    from mjx_declutter.env import DeclutterEnv
    from mjx_declutter.perception import Perception, PerceptionConfig
    from objects_revealed import HELD_OUT_KEY
    sizes = [(h, w) for h, w in (QUICK_SIZES if args.quick else SIZES) if not args.only or f"{h}x{w}" in args.only]
    n = QUICK_STATIC_SCENES if args.quick else STATIC_SCENES
    try:
        params = hed_flax.load_params()
    except hed_flax.WeightsError as e:
        cli.fail(args.prog, e)
    env = DeclutterEnv(config.preset("multi", **({"episode_length": 8} if args.quick else {})), num_envs=n)
    start, end = rollout.run_episode(env, rollout.sweep_policy(env), jax.random.PRNGKey(HELD_OUT_KEY), n)
    rows, table = [], []
    for h, w in sizes:
        # One image per HED call above 720x1080: a 1080x2060 float32 VGG holds gigabytes of activations.
        p = Perception(env, PerceptionConfig(render_height=h, render_width=w, hed_dtype="float32",
                                             hed_batch=1 if h * w > 720 * 1080 else 4), params)
        try:
            p.edges(np.zeros((min(p.cfg.hed_batch, n), h, w, 3), np.uint8))  # compile outside the timing
            p.seconds.clear()
            a, b = p.measure(start), p.measure(end)
        finally:
            p.close()
        gain, revealed = b.counts - a.counts, b.visible - a.visible
        rows += [{"scale": f"{h}x{w}", "scene": i, "visible_start": int(a.visible[i]), "visible_end": int(b.visible[i]),
                  "contours_start": int(a.counts[i]), "contours_end": int(b.counts[i])} for i in range(n)]
        corr = float(np.corrcoef(gain, revealed)[0, 1]) if gain.std() > 0 and revealed.std() > 0 else float("nan")
        row = {"scale": f"{h}x{w}", "pixels": h * w, "contours_start": float(a.counts.mean()),
               "contours_end": float(b.counts.mean()), "contour_gain": float(gain.mean()),
               "revealed": float(revealed.mean()), "gain_revealed_corr": corr,
               "gain_sign_agrees": float((np.sign(gain) == np.sign(revealed)).mean()),
               **{f"{k}_ms_per_image": 1e3 * p.seconds[k] / (2 * n) for k in ("render", "hed", "count")}}
        table.append(row)
        print(f"{args.prog}: {row['scale']}: contours {row['contours_start']:.2f} -> {row['contours_end']:.2f}, "
              f"revealed {row['revealed']:+.2f}, corr(gain, revealed) {corr:+.2f}, HED "
              f"{row['hed_ms_per_image']:.0f} ms/image", file=sys.stderr, flush=True)
    os.makedirs(args.out, exist_ok=True)
    common.write_csv(os.path.join(args.out, "exp5_static.csv"), rows)
    common.write_csv(os.path.join(args.out, "exp5_static_scales.csv"), table)
    plot_static(os.path.join(args.out, "exp5_static.png"), table, n)
    import json
    with open(os.path.join(args.out, "card.json"), "w") as f:
        json.dump({**common.card(), "quick": args.quick, "static": True, "scenes": n, "preset": "multi",
                   "policy": "sweep", "held_out_key": HELD_OUT_KEY, "hed_dtype": "float32", "scales": table}, f,
                  indent=1)
    print(f"{args.prog}: wrote {args.out}", file=sys.stderr)
    return table


def plot_static(path, table, n):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    x, names = np.arange(len(table)), [t["scale"] for t in table]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    axes[0].bar(x - 0.2, [t["contours_start"] for t in table], 0.4, label="before the sweep")
    axes[0].bar(x + 0.2, [t["contours_end"] for t in table], 0.4, label="after")
    axes[0].set(title="contour count", xticks=x, xticklabels=names)
    axes[0].legend(fontsize=8)
    axes[1].bar(x - 0.2, [t["contour_gain"] for t in table], 0.4, label="contour gain")
    axes[1].bar(x + 0.2, [t["revealed"] for t in table], 0.4, label="objects revealed")
    axes[1].plot(x, [t["gain_revealed_corr"] for t in table], "k^-", label="corr(gain, revealed)")
    axes[1].axhline(0, color="k", lw=0.5)
    axes[1].set(title="reward signal against ground truth", xticks=x, xticklabels=names)
    axes[1].legend(fontsize=8)
    axes[2].bar(x - 0.2, [t["render_ms_per_image"] for t in table], 0.4, label="render")
    axes[2].bar(x + 0.2, [t["hed_ms_per_image"] for t in table], 0.4, label="HED")
    axes[2].set(title="ms per image (this machine)", xticks=x, xticklabels=names, yscale="log")
    axes[2].legend(fontsize=8)
    for ax in axes:
        ax.tick_params(axis="x", rotation=30)
    fig.suptitle(f"HED input scales (Table 7.3), the same {n} sweep episodes on multi")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    own = sys.argv[1:sys.argv.index("--") if "--" in sys.argv else None]
    if "--static" in own:
        static([a for a in sys.argv[1:] if a != "--static"])
        sys.exit()
    quick = "--quick" in own
    common.sweep("exp5_hed_scales", __doc__, "HED input scales (Table 7.3), multi", ["--preset", "multi"],
                 variants(QUICK_SIZES if quick else SIZES), extra_plot=per_scale)
