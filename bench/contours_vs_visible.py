"""Edge counts against ground truth on scenes of rising clutter (thesis §8.3, issue 3's evidence).

For each clutter level (objects on the table; a quarter of them in stacks, with objects hidden behind stacks
where the preset allows), it resets `--scenes` random `multi`-style scenes, renders them from the scene camera
with the robot hidden, and counts per scene:

- ground-truth objects on the table, and objects visible in the segmentation render (render.py's rule);
- HED contours (hed_flax + contours.py defaults);
- a Canny baseline: cv2.Canny on the grey image, then the same findContours / min_area rule.

It writes a CSV (one row per scene), a scatter PNG of both counts against visible objects with Spearman's ρ,
and one panel (camera | HED map | HED contours | segmentation) of the most occluded scene.

    python bench/contours_vs_visible.py --out docs/results/contours_vs_visible
    python bench/contours_vs_visible.py --levels 3 6 --scenes 2 --out /tmp/cv     # a smoke run
    python bench/contours_vs_visible.py --randomize none light full --out /tmp/dr  # each appearance level
                                      # (appearance.py) on the same scenes: Spearman per level, and how far the
                                      # look moves each scene's HED count
"""
from __future__ import annotations

import csv
import dataclasses
import json
import sys
import time
from pathlib import Path

import cv2
import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mjx_declutter import cli, config, contours, hed_flax, scene  # noqa: E402
from mjx_declutter.env import DeclutterEnv  # noqa: E402
from mjx_declutter.render import BatchRenderer, RenderConfig  # noqa: E402


PROG = "contours_vs_visible"


def _args(argv=None):
    p = cli.ArgumentParser(prog=PROG, description=__doc__.split("\n")[0])
    p.add_argument("--levels", nargs="+", type=cli.at_least(1), default=[3, 6, 9, 12, 18, 24, 30],
                   help="objects per scene")
    p.add_argument("--scenes", type=cli.at_least(1), default=12, help="random scenes per level")
    p.add_argument("--height", type=cli.at_least(8), default=240)
    p.add_argument("--width", type=cli.at_least(8), default=320)
    p.add_argument("--canny", nargs=2, type=cli.at_least(0), default=[50, 150], help="Canny low/high thresholds")
    p.add_argument("--seed", type=cli.at_least(0), default=0)
    p.add_argument("--randomize", nargs="+", choices=config.RANDOMIZE, default=["none"],
                   help="appearance levels (appearance.py), each on the same scenes: a paired comparison")
    p.add_argument("--cache-dir", default=None, help="HED weight cache (see hed_flax)")
    p.add_argument("--out", default="docs/results/contours_vs_visible", help="output prefix (.csv, .png, ...)")
    args = p.parse_args(argv)
    for n in args.levels:
        try:
            cfg = level_config(n).validate()
            if cfg.stack_cover or cfg.n_behind:  # the layout DeclutterEnv tiles (env.py): a preset that cannot fit
                scene.tiling(cfg)
        except ValueError as e:
            p.error(f"--levels {n}: {e}")
    try:
        cli.check_writable(str(Path(args.out).with_suffix(".csv")), "--out")
    except ValueError as e:
        p.error(str(e))
    return args


def level_config(n: int) -> config.EnvConfig:
    """n objects: up to 12 on the `multi` layout (n // 4 stacks of two), more on the `dense` one (n // 5 stacks of
    three); one object hidden behind each stack where there are free objects to spare."""
    name, height, stacks = ("multi", 2, n // 4) if n <= 12 else ("dense", 3, n // 5)
    free = n - height * stacks
    return config.preset(name, n_objects=n, n_stacks=stacks, n_behind=min(stacks, free),
                         n_registered=min(3, n), n_registered_occluded=min(2, stacks * (height - 1)))


def canny_counts(rgb: np.ndarray, low: int, high: int, cfg: contours.ContourConfig, roi) -> np.ndarray:
    """Contours of Canny edges, counted with the same region, findContours mode and min_area as HED's."""
    edges = np.stack([cv2.Canny(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), low, high) for im in rgb])
    return contours.count_contours(edges.astype(np.float32) / 255.0, cfg, roi)


def spearman(x, y) -> float:
    """Spearman's rank correlation with average ranks for ties."""
    def ranks(v):
        v = np.asarray(v, np.float64)
        order = np.argsort(v, kind="mergesort")
        r = np.empty_like(v)
        r[order] = np.arange(len(v))
        for u in np.unique(v):  # average the ranks of ties
            r[v == u] = r[v == u].mean()
        return r
    rx, ry = ranks(x), ranks(y)
    if rx.std() == 0 or ry.std() == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def panel(rgb, prob, overlay, seg, path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 4, figsize=(13, 2.9))
    for ax, im, name in zip(axes, (rgb, prob, overlay, seg), ("camera", "HED", "HED contours", "segmentation")):
        ax.imshow(im, cmap="gray" if name == "HED" else ("tab20" if name == "segmentation" else None))
        ax.set_title(name, fontsize=9)
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def scatter(rows, rho_hed, rho_canny, path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    vis = np.array([r["visible"] for r in rows])
    jitter = np.random.default_rng(0).uniform(-0.15, 0.15, len(vis))
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    ax.scatter(vis + jitter, [r["hed_contours"] for r in rows], s=12, label=f"HED contours (ρ = {rho_hed:.2f})")
    ax.scatter(vis + jitter, [r["canny_contours"] for r in rows], s=12, marker="x",
               label=f"Canny contours (ρ = {rho_canny:.2f})")
    lim = max(vis.max(), 1) + 1
    ax.plot([0, lim], [0, lim], ls=":", c="gray", lw=1, label="count = visible")
    ax.set_xlabel("ground-truth visible objects (segmentation)")
    ax.set_ylabel("contours counted")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _per_look(rows, args, out: Path, device: str) -> dict:
    """Per appearance level: Spearman of HED and Canny counts against visible objects (a scatter PNG each), the
    mean HED count, and for the levels after the first the mean |change| of each scene's HED count from it."""
    looks = {}
    for look in args.randomize:
        mine = [r for r in rows if r["randomize"] == look]
        vis = [r["visible"] for r in mine]
        rho_hed, rho_canny = spearman(vis, [r["hed_contours"] for r in mine]), spearman(
            vis, [r["canny_contours"] for r in mine])
        path = out.with_suffix(".png") if len(args.randomize) == 1 else out.with_name(f"{out.name}_{look}.png")
        scatter(mine, rho_hed, rho_canny, path, f"{len(mine)} scenes, {args.height}×{args.width}, look {look}, "
                                                f"HED float32 on {device}")
        looks[look] = {"spearman_hed_vs_visible": rho_hed, "spearman_canny_vs_visible": rho_canny,
                       "hed_mean": float(np.mean([r["hed_contours"] for r in mine]))}
        if look != args.randomize[0]:  # the same scenes, the first look's counts: how far the look moves each
            first = [r["hed_contours"] for r in rows if r["randomize"] == args.randomize[0]]
            looks[look]["hed_mean_abs_change"] = float(np.mean(np.abs(np.subtract([r["hed_contours"] for r in mine],
                                                                                   first))))
    return looks


def main(argv=None):
    args = _args(argv)
    try:
        params = hed_flax.load_params(args.cache_dir)
    except hed_flax.WeightsError as e:
        sys.exit(f"contours_vs_visible: error: {e}")
    hed = hed_flax.make_hed_fn(params)
    ccfg = contours.ContourConfig()
    rcfg = RenderConfig(height=args.height, width=args.width)
    rows, worst, render_s, hed_s, n_frames = [], None, 0.0, 0.0, 0
    key = jax.random.PRNGKey(args.seed)
    for n, look in [(n, look) for n in args.levels for look in args.randomize]:
        env = DeclutterEnv(dataclasses.replace(level_config(n), randomize=look), num_envs=args.scenes)
        if look == args.randomize[0]:  # every look sees the same scenes (appearance.py)
            key, sub = jax.random.split(key)
        states = jax.jit(jax.vmap(env.reset))(jax.random.split(sub, args.scenes))
        with BatchRenderer(env, rcfg) as renderer:
            t0 = time.perf_counter()
            rgb, seg = renderer.render(states)
            render_s += time.perf_counter() - t0
            n_frames += len(rgb)
            visible = renderer.visible_objects(seg)
            roi = renderer.table_roi()
        t0 = time.perf_counter()
        prob = np.asarray(jax.block_until_ready(hed(rgb)))
        hed_s += time.perf_counter() - t0
        hed_n = contours.count_contours(prob, ccfg, roi)
        canny_n = canny_counts(rgb, *args.canny, ccfg, roi)
        for i in range(args.scenes):
            rows.append({"objects": n, "scene": i, "randomize": look, "visible": int(visible[i]),
                         "hidden": n - int(visible[i]), "hed_contours": int(hed_n[i]),
                         "canny_contours": int(canny_n[i])})
            if look == args.randomize[0] and (worst is None or n - visible[i] > worst[0]):
                worst = (n - int(visible[i]), n, rgb[i], prob[i], seg[i], roi)
        print(f"objects {n:>3}, look {look:<5}: visible {visible.mean():5.2f}  hidden {n - visible.mean():5.2f}  "
              f"HED {hed_n.mean():5.2f}  Canny {canny_n.mean():5.2f}", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    device = jax.devices()[0].device_kind
    looks = _per_look(rows, args, out, device)
    rho_hed, rho_canny = (looks[args.randomize[0]][k] for k in ("spearman_hed_vs_visible",
                                                                 "spearman_canny_vs_visible"))
    hidden, n, rgb, prob, seg, roi = worst
    overlay = contours.draw_overlay(rgb, contours.find_contours(prob, ccfg, roi))
    panel(rgb, prob, overlay, np.where(seg < 0, np.nan, seg), out.with_name(out.name + "_panel.png"),
          f"{n} objects, {hidden} hidden from the camera")
    summary = {"device": device, "scenes": len(rows), "levels": args.levels, "size": [args.height, args.width],
               "spearman_hed_vs_visible": rho_hed, "spearman_canny_vs_visible": rho_canny,
               "render_ms_per_frame": 1e3 * render_s / n_frames, "hed_ms_per_frame": 1e3 * hed_s / n_frames,
               "contour_config": vars(ccfg) if hasattr(ccfg, "__dict__") else str(ccfg), "canny": args.canny,
               "looks": looks}
    out.with_suffix(".json").write_text(json.dumps(summary, indent=1, default=str))
    print(f"{'look':<6} {'Spearman HED':>12} {'Canny':>6} {'HED mean':>8} {'|change|':>8}")
    for look, v in looks.items():
        print(f"{look:<6} {v['spearman_hed_vs_visible']:>12.3f} {v['spearman_canny_vs_visible']:>6.3f} "
              f"{v['hed_mean']:>8.2f} {v.get('hed_mean_abs_change', float('nan')):>8.2f}")
    print(f"render {summary['render_ms_per_frame']:.1f} ms/frame (RGB + segmentation)")
    print(f"wrote {out.with_suffix('.csv')}, {out.with_suffix('.png')}, {out.name}_panel.png, .json")


if __name__ == "__main__":
    main()
