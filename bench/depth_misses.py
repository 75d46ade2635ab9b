"""Why the depth-region count misses what a push reveals: each frame's count error split into its causes (issue 32).

The depth-region count (mjx_declutter/depth_count.py) tracks objects revealed with Spearman 0.60-0.66 on held-out
scenes, short of 0.7. This bench says where the rest goes. On training `multi` scenes (PRNGKey(--seed), never
objects_revealed's held-out key), played by the scripted sweep and by a random policy as in
bench/tune_depth_count.py, each rendered frame's regions are matched to the segmentation's visible objects
(render.py's rule): every visible object belongs to the region that holds most of its pixels. Then, exactly,

    regions = visible - missed - merged + extra

- missed: visible objects that no region covers (a sliver under min_area, or pixels that are all depth steps or
  under `rise`); `missed_small` counts those showing fewer pixels than min_area;
- merged: objects beyond the first that share their region with others (touching at one depth);
- extra: regions that hold no object's majority (an object cut in two by a step inside it, or a region of no
  object at all).

Per episode the count's error in change is d(regions) - d(visible) = -d(missed) - d(merged) + d(extra); over the
episodes whose count moved against (or without) the objects revealed, the bench sums each term, so the largest
one names the cause to fix. It writes a JSON of the split, a CSV of the episodes, and a panel PNG of the worst
episodes (depth regions against the segmentation, at the start and end).

    python bench/depth_misses.py --cut both near --colour 0.06 --out docs/results/count_tracking/depth_misses
                                                         # 128 scenes; each cut with and without the colour step
    python bench/depth_misses.py --quick --out /tmp/misses                                # a smoke run
"""
from __future__ import annotations

import csv
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))
sys.path.insert(0, str(ROOT / "bench"))

from contours_vs_visible import spearman  # noqa: E402
from tune_depth_count import DEFAULT, check_scenes, episodes, multi_env, scene_flags  # noqa: E402

from mjx_declutter import cli, depth_count  # noqa: E402
from mjx_declutter.camera import REF_AREA  # noqa: E402
from mjx_declutter.render import BatchRenderer, RenderConfig  # noqa: E402

PROG = "depth_misses"
TERMS = ("missed", "merged", "extra")


def parser():
    p = cli.ArgumentParser(prog=PROG, description=__doc__.split("\n")[0])
    scene_flags(p)  # tune_depth_count's training scenes
    p.add_argument("--rise", type=cli.at_least(0.0, float), default=DEFAULT.rise)
    p.add_argument("--jump", type=cli.at_least(0.0, float), default=DEFAULT.jump)
    p.add_argument("--min-area", type=cli.at_least(0.0, float), default=DEFAULT.min_area)
    p.add_argument("--cut", choices=depth_count.CUTS, nargs="+", default=[DEFAULT.cut],
                   help="which side of a depth step is cut, each split on the same frames")
    p.add_argument("--colour", type=cli.at_least(0.0, float), nargs="+", default=[],
                   help="chromaticity steps (the RGB-D count, depth_count.DepthConfig.colour), each split beside "
                   "depth alone on the same frames")
    p.add_argument("--panels", type=cli.at_least(0), default=4, help="worst episodes drawn in the PNG")
    p.add_argument("--out", required=True, help="output prefix (.json, .csv, .png)")
    return p


def attribute(labels: np.ndarray, seg: np.ndarray, n_objects: int, min_pixels: float, min_area: float) -> dict:
    """One frame's region labels (H, W; 0: none) against its segmentation (H, W; object index, -1: none): the
    visible objects, the regions, and the error terms of ``regions = visible - missed - merged + extra``."""
    pixels = np.bincount(seg.ravel() + 1, minlength=n_objects + 1)[1:]
    visible = np.flatnonzero(pixels >= min_pixels)
    n_regions = int(labels.max())
    owner = np.zeros(n_regions + 1, np.int64)  # visible objects whose majority region each region is
    missed = missed_small = 0
    for o in visible:
        hit = np.bincount(labels[seg == o], minlength=n_regions + 1)[1:]
        if hit.max(initial=0) == 0:
            missed += 1
            missed_small += int(pixels[o] < min_area)
            continue
        owner[1 + int(hit.argmax())] += 1
    merged = int(np.maximum(owner[1:] - 1, 0).sum())
    extra = int((owner[1:] == 0).sum())
    out = {"visible": len(visible), "regions": n_regions, "missed": missed, "missed_small": missed_small,
           "merged": merged, "extra": extra}
    assert out["regions"] == out["visible"] - missed - merged + extra, out  # the identity the split rests on
    return out


def split(data: dict, plane, roi, cfg: depth_count.DepthConfig, n_objects: int, min_pixels: float) -> list[dict]:
    """Per episode (a row of ``data``): each term at the start and end, and the changes."""
    h, w = data["depth_start"].shape[1:]
    area = cfg.min_area * h * w / REF_AREA
    rows = []
    frames = {}
    for end in ("start", "end"):
        labels = depth_count.region_labels(data[f"depth_{end}"], plane, roi, cfg, data[f"rgb_{end}"])
        frames[end] = [attribute(lab, seg, n_objects, min_pixels, area) for lab, seg in zip(labels, data[f"seg_{end}"])]
    for i in range(len(data["scene"])):
        a, b = frames["start"][i], frames["end"][i]
        row = {"scene": int(data["scene"][i]), "policy": str(data["policy"][i]),
               "revealed": b["visible"] - a["visible"], "change": b["regions"] - a["regions"]}
        for k in ("visible", "regions", *TERMS, "missed_small"):
            row[f"{k}_start"], row[f"{k}_end"] = a[k], b[k]
        for k in TERMS:
            row[f"d_{k}"] = b[k] - a[k]
        rows.append(row)
    return rows


def summarise(rows: list[dict]) -> dict:
    """rho, the frames' mean terms, and over the episodes whose count change disagrees with the objects revealed
    (another sign, or the right sign with another size) the sum of each term's share of the error."""
    col = lambda k: np.array([r[k] for r in rows])
    revealed, change = col("revealed"), col("change")
    wrong = change != revealed
    signs = np.sign(change) != np.sign(revealed)
    error = {k: (-1 if k != "extra" else 1) * col(f"d_{k}") for k in TERMS}  # sums to change - revealed
    assert np.array_equal(sum(error.values()), change - revealed)
    frame = lambda k: float(np.concatenate([col(f"{k}_start"), col(f"{k}_end")]).mean())
    terms = lambda mask: {k: {"sum": int(error[k][mask].sum()), "abs_sum": int(np.abs(error[k][mask]).sum()),
                              "episodes": int((error[k][mask] != 0).sum())} for k in TERMS}
    return {"episodes": len(rows), "rho": spearman(change, revealed), "revealed_mean": float(revealed.mean()),
            "exact_episodes": int((~wrong).sum()), "wrong_sign_episodes": int(signs.sum()),
            "per_frame": {k: frame(k) for k in ("visible", "regions", *TERMS, "missed_small")},
            "error_of_wrong_sign": terms(signs), "error_of_all_wrong": terms(wrong)}


def panels(data, rows, plane, roi, cfg, path: Path, n: int) -> None:
    """The ``n`` episodes with the largest |change - revealed|: regions and segmentation, at the start and end."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    worst = sorted(range(len(rows)), key=lambda i: -abs(rows[i]["change"] - rows[i]["revealed"]))[:n]
    if not worst:
        return
    fig, axes = plt.subplots(len(worst), 4, figsize=(12, 2.4 * len(worst)), squeeze=False)
    for ax_row, i in zip(axes, worst):
        r = rows[i]
        for j, end in enumerate(("start", "end")):
            lab = depth_count.region_labels(data[f"depth_{end}"][i], plane, roi, cfg, data[f"rgb_{end}"][i])[0]
            ax_row[2 * j].imshow(np.where(lab > 0, lab, np.nan), cmap="tab20", interpolation="nearest")
            ax_row[2 * j].set_title(f"{end}: {r[f'regions_{end}']} regions (merged {r[f'merged_{end}']}, missed "
                                    f"{r[f'missed_{end}']}, extra {r[f'extra_{end}']})", fontsize=7)
            seg = data[f"seg_{end}"][i].astype(float)
            ax_row[2 * j + 1].imshow(np.where(seg >= 0, seg, np.nan), cmap="tab20", interpolation="nearest")
            ax_row[2 * j + 1].set_title(f"{end}: {r[f'visible_{end}']} visible (segmentation)", fontsize=7)
        for ax in ax_row:
            ax.axis("off")
        ax_row[0].text(0, -0.25, f"scene {r['scene']}, {r['policy']}: revealed {r['revealed']:+d}, "
                       f"count {r['change']:+d}", transform=ax_row[0].transAxes, fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None):
    a = parser().parse_args(argv)
    pick = cli.sizer(a.quick)
    scenes, size = pick(a.scenes, 4, 128), pick(a.size, (60, 80), (240, 320))
    out = Path(a.out)
    try:
        check_scenes(a, out, size, "diagnose")
        configs = [depth_count.DepthConfig(rise=a.rise, jump=a.jump, min_area=a.min_area, cut=k, colour=c).validate()
                   for k in a.cut for c in [None, *a.colour]]
    except ValueError as e:
        cli.fail(PROG, e)
    env = multi_env(a, pick, scenes)
    t0 = time.perf_counter()
    with BatchRenderer(env, RenderConfig(*size)) as renderer:
        plane, roi = depth_count.table_depth(renderer.model, renderer.camera, *size), renderer.table_roi()
        data = episodes(env, renderer, jax.random.PRNGKey(a.seed), scenes, a.batch, rgb=True, segmentation=True)
        splits = [split(data, plane, roi, cfg, renderer.n_objects, renderer.min_pixels) for cfg in configs]
    summary = {"device": jax.devices()[0].device_kind, "size": list(size), "seed": a.seed, "scenes": scenes,
               "episode_length": env.episode_length, "seconds": time.perf_counter() - t0,
               "configs": [{"config": dataclasses.asdict(cfg), **summarise(rows)}
                           for cfg, rows in zip(configs, splits)]}
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["cut", "colour", *splits[0][0]])
        w.writeheader()
        for cfg, rows in zip(configs, splits):
            w.writerows({"cut": cfg.cut, "colour": cfg.colour, **r} for r in rows)
    out.with_suffix(".json").write_text(json.dumps(summary, indent=1))
    print(f"{summary['configs'][0]['episodes']} episodes of {scenes} training scenes; per frame, regions = visible "
          "- missed - merged + extra; then, over the episodes whose count moved against the objects revealed, the "
          "signed error of each term (and how many episodes it touches)")
    print(f"{'cut':>5} {'colour':>7} {'rho':>6} {'visible':>7} {'regions':>7} {'missed':>6} {'(small)':>7} "
          f"{'merged':>6} {'extra':>6} {'wrong':>5}  " + "  ".join(f"{'d ' + k:>12}" for k in TERMS))
    for cfg, s_, rows in zip(configs, summary["configs"], splits):
        pf, ws = s_["per_frame"], s_["error_of_wrong_sign"]
        label = "none" if cfg.colour is None else f"{cfg.colour:g}"
        print(f"{cfg.cut:>5} {label:>7} {s_['rho']:>6.3f} {pf['visible']:>7.2f} {pf['regions']:>7.2f} "
              f"{pf['missed']:>6.2f} {pf['missed_small']:>7.2f} {pf['merged']:>6.2f} {pf['extra']:>6.2f} "
              f"{s_['wrong_sign_episodes']:>5d}  "
              + "  ".join(f"{ws[k]['sum']:>+6d} ({ws[k]['episodes']:>3d})" for k in TERMS))
        panels(data, rows, plane, roi, cfg, out.parent / f"{out.name}_{cfg.cut}_{label}.png", a.panels)
    print(f"{PROG}: wrote {out.with_suffix('.json')}, .csv and a PNG per config ({summary['seconds']:.0f} s)")


if __name__ == "__main__":
    main()
