"""Experiment 5: the HED input scales of thesis Table 7.3 on the `multi` preset (§7.3.2, §8.2.1): per scale,
the contour counts, the reward signal they give and what each scale costs per epoch.

    python experiments/exp5_hed_scales.py --quick         # toy sizes 60x80 and 72x96 on CPU
    python experiments/exp5_hed_scales.py                 # 360x420 ... 1080x2060 -> docs/results/exp5_hed_scales

Writes exp5_hed_scales.csv (every epoch), exp5_hed_scales.png (reward), exp5_scales.csv and exp5_scales.png
(per scale: mean contours at start/end, reward, seconds of render/HED/count per epoch, loop's time share).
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


def per_scale(args, rows):
    """One row per scale: means over seeds and epochs of COLUMNS."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    table = []
    for label in dict.fromkeys(r["variant"] for r in rows):
        rs = [r for r in rows if r["variant"] == label]
        table.append({"scale": label, **{c: float(np.mean([r.get(c, np.nan) for r in rs])) for c in COLUMNS}})
    common.write_csv(os.path.join(args.out, "exp5_scales.csv"), table)
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    x = np.arange(len(table))
    names = [t["scale"] for t in table]
    axes[0].bar(x - 0.2, [t["perception/contours_start"] for t in table], 0.4, label="start")
    axes[0].bar(x + 0.2, [t["perception/contours"] for t in table], 0.4, label="end")
    axes[0].set(title="contour count", xticks=x, xticklabels=names)
    axes[0].legend()
    axes[1].bar(x, [t["perception/return"] for t in table])
    axes[1].set(title="return of measured episodes", xticks=x, xticklabels=names)
    axes[2].bar(x - 0.2, [t["perception/render_s"] for t in table], 0.4, label="render s")
    axes[2].bar(x + 0.2, [t["perception/hed_s"] for t in table], 0.4, label="HED s")
    axes[2].set(title="perception seconds per epoch", xticks=x, xticklabels=names)
    axes[2].legend()
    for ax in axes:
        ax.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "exp5_scales.png"), dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    quick = "--quick" in sys.argv[1:sys.argv.index("--") if "--" in sys.argv else None]
    common.sweep("exp5_hed_scales", __doc__, "HED input scales (Table 7.3), multi", ["--preset", "multi"],
                 variants(QUICK_SIZES if quick else SIZES), extra_plot=per_scale)
