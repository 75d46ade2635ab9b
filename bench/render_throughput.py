"""Render throughput: MuJoCo's EGL renderer (env by env, as the perception loop does) against MJX's Warp batch
renderer (all envs in one call), RGB + segmentation, robot hidden, the perception camera.

    python bench/render_throughput.py --out bench/results/render_h100.json     # GPU: 64 and 4096 envs
    python bench/render_throughput.py --num-envs 2 --size 60x80 --iters 1      # a CPU smoke run
    python bench/render_throughput.py --num-envs 8 --compare docs/results/render_egl_vs_mjx.png  # agreement

EGL is timed on at most --egl-envs states of each batch (its cost is per env, so frames/s does not depend on
the batch size). The mjx column needs warp-lang (`pip install -e '.[warp]'`); without it the run says so and
times EGL alone. "mjx" is the whole call the perception loop makes (render on the device, then the RGB and
object maps to the host); "mjx dev" stops at the device (block_until_ready). --compare also writes a panel
(EGL | mjx | abs diff x4) and prints per-image mean abs diff, segmentation agreement, visible objects and,
when the HED weights are cached, the HED float32 contour counts of both renderers.
"""
from __future__ import annotations

import json
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing
from mjx_declutter import cli, config  # noqa: E402
from mjx_declutter.cli import parse_size  # noqa: E402
from mjx_declutter.env import make_env  # noqa: E402
from mjx_declutter.render import BatchRenderer, MjxBatchRenderer, RenderConfig  # noqa: E402


def take(states, n: int):
    return jax.tree.map(lambda x: x[:n] if np.shape(x)[:1] == np.shape(states.done) else x, states)


def time_egl(env, states, rcfg: RenderConfig, iters: int) -> float:
    """Frames/s of BatchRenderer.render (RGB + segmentation) on these states."""
    n = int(np.shape(states.done)[0])
    with BatchRenderer(env, rcfg) as r:
        r.render(take(states, 1))
        t = time.perf_counter()
        for _ in range(iters):
            r.render(states)
        return n * iters / (time.perf_counter() - t)


def time_mjx(r: MjxBatchRenderer, states, iters: int) -> tuple[float, float, float]:
    """(first call s, frames/s to the host, frames/s on the device) of the Warp batch render."""
    n = int(np.shape(states.done)[0])
    t = time.perf_counter()
    r.render(states)  # builds the render context and compiles
    first = time.perf_counter() - t
    t = time.perf_counter()
    for _ in range(iters):
        r.render(states)
    host = n * iters / (time.perf_counter() - t)
    fn = r._render_fn(n)  # pylint: disable=protected-access
    t = time.perf_counter()
    for _ in range(iters):
        out = fn(states)
    jax.block_until_ready(out)
    return first, host, n * iters / (time.perf_counter() - t)


def compare(env, states, rcfg: RenderConfig, png: str) -> dict:
    """EGL against mjx on the same states: image diff, segmentation, visible objects, HED contour counts."""
    import cv2

    with BatchRenderer(env, rcfg) as egl:
        rgb_e, seg_e = egl.render(states)
        vis_e = egl.visible_objects(seg_e)
    mjx_r = MjxBatchRenderer(env, rcfg)
    rgb_m, seg_m = mjx_r.render(states)
    vis_m = mjx_r.visible_objects(seg_m)
    diff = np.abs(rgb_e.astype(np.int16) - rgb_m.astype(np.int16))
    out = {"mean_abs_diff": diff.mean(axis=(1, 2, 3)).round(3).tolist(),
           "pixels_over_30": (diff.max(-1) > 30).mean(axis=(1, 2)).round(4).tolist(),
           "seg_agreement": (seg_e == seg_m).mean(axis=(1, 2)).round(5).tolist(),
           "visible_egl": vis_e.tolist(), "visible_mjx": vis_m.tolist()}
    rows = [np.concatenate([rgb_e[i], rgb_m[i], np.minimum(4 * diff[i], 255).astype(np.uint8)], 1)
            for i in range(min(4, len(rgb_e)))]
    Path(png).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(png, cv2.cvtColor(np.concatenate(rows, 0), cv2.COLOR_RGB2BGR))
    try:
        from mjx_declutter import hed_flax
        from mjx_declutter.perception import Perception, PerceptionConfig

        params = hed_flax.load_params()
    except Exception as e:  # noqa: BLE001 - no weights: the counts are left out, the rest stands
        out["counts"] = f"not measured: {type(e).__name__}: {e}"
        return out
    for name in ("egl", "mjx"):
        p = Perception(env, PerceptionConfig(render_height=rcfg.height, render_width=rcfg.width, renderer=name,
                                             hed_dtype="float32", hed_batch=min(8, len(rgb_e))), params)
        try:
            out[f"counts_{name}"] = p.measure(states).counts.tolist()
        finally:
            p.close()
    return out


def main(argv=None) -> int:
    p = cli.ArgumentParser(prog="render_throughput", description=__doc__.split("\n\n")[0])
    p.add_argument("--num-envs", nargs="+", type=cli.at_least(1), default=[64, 4096], help="batch sizes")
    p.add_argument("--preset", default="multi", choices=config.PRESETS)
    p.add_argument("--size", type=parse_size, default=(240, 320), help="HxW (default 240x320, the perception's)")
    p.add_argument("--iters", type=cli.at_least(1), default=3, help="timed calls per batch size")
    p.add_argument("--egl-envs", type=cli.at_least(1), default=256, help="EGL is timed on at most this many states")
    p.add_argument("--compare", default=None, help="write the EGL | mjx | diff panel here (first batch size)")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)
    try:
        for flag, path in (("--compare", args.compare), ("--out", args.out)):
            if path:
                cli.check_writable(path, flag)
    except ValueError as e:
        p.error(str(e))

    dev = jax.devices()[0]
    warp = config.warp_installed()
    impl = "warp" if warp else "jax"
    h, w = args.size
    rcfg = RenderConfig(h, w)
    wdev = None
    if warp:
        import warp as wp
        wdev = str(wp.get_device())
    print(f"device: {dev.device_kind} ({dev.platform}); warp device: {wdev}; preset {args.preset}, {h}x{w}")
    if not warp:
        print("mjx renderer skipped: warp-lang not installed (pip install -e '.[warp]'); timing EGL alone")
    rows = []
    print(f"{'envs':>6} {'egl f/s':>9} {'mjx f/s':>9} {'mjx dev f/s':>11} {'mjx first s':>11} {'speed-up':>8}")
    cmp = None
    for n in args.num_envs:
        env = make_env(config.preset(args.preset, impl=impl), num_envs=n)
        states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
        egl = time_egl(env, take(states, min(n, args.egl_envs)), rcfg, args.iters)
        row = {"num_envs": n, "egl_fps": egl, "egl_envs_timed": min(n, args.egl_envs)}
        if warp:
            first, host, on_dev = time_mjx(MjxBatchRenderer(env, rcfg), states, args.iters)
            row.update(mjx_fps=host, mjx_device_fps=on_dev, mjx_first_call_s=first)
            print(f"{n:>6} {egl:>9.1f} {host:>9.1f} {on_dev:>11.1f} {first:>11.1f} {host / egl:>7.1f}x", flush=True)
            if args.compare and cmp is None:
                cmp = compare(env, states, rcfg, args.compare)
        else:
            print(f"{n:>6} {egl:>9.1f} {'-':>9} {'-':>11} {'-':>11} {'-':>8}", flush=True)
        rows.append(row)
    if cmp:
        print(f"EGL vs mjx (panel {args.compare}):")
        for k, v in cmp.items():
            print(f"  {k}: {v}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        card = {"device": dev.device_kind, "platform": dev.platform, "warp_device": wdev, "jax": jax.__version__,
                "host": platform.node(), "date": time.strftime("%Y-%m-%d %H:%M"), "preset": args.preset,
                "size": [h, w], "iters": args.iters, "mjx_skipped": None if warp else "warp-lang not installed",
                "rows": rows, "compare": cmp}
        Path(args.out).write_text(json.dumps(card, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
