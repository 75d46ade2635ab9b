"""HED throughput against the card's measured matmul rate, plus contour (and render) ms/frame.

    python bench/hed_throughput.py --out bench/hed_throughput.json          # the GPU run: batch 64, six sizes
    python bench/hed_throughput.py --sizes 64x96 --batch 2 --iters 1        # a tiny smoke run on CPU

For each size (thesis Table 7.3's five, plus our default 240x320) and each dtype it reports images/s for
a batch, the network's FLOPs counted from the layer shapes, the achieved TFLOP/s and its share of the
card's dense matmul rate (a big jnp.dot, measured in the same run, same dtype): the "roofline" here is
that measured rate, not the datasheet's. The input batch sits on the device before timing, so host
transfers are not counted; the output is waited for with block_until_ready.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing
from mjx_declutter import cli, contours, hed_flax  # noqa: E402
from mjx_declutter.cli import parse_size  # noqa: E402

SIZES = ("240x320", "360x420", "420x560", "560x720", "720x1080", "1080x2060")
SCENE_PNG = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "hed" / "scene.png"


def hed_flops(h: int, w: int) -> int:
    """FLOPs (2 per multiply-add) of one HED forward pass at h x w: convolutions, side outputs and fuse.

    Pools use SAME padding (sizes round up); the bilinear resizes, pools and ReLUs are left out (< 0.1%).
    """
    flops, cin = 0, 3
    for b, (width, depth) in enumerate(hed_flax.VGG_BLOCKS):
        if b:
            h, w = -(-h // 2), -(-w // 2)
        for _ in range(depth):
            flops += 2 * h * w * 9 * cin * width
            cin = width
        flops += 2 * h * w * width  # side output: 1x1 conv to one channel
    return flops


def fuse_flops(h: int, w: int) -> int:
    return 2 * h * w * 5


def matmul_rate(dtype, n: int, iters: int, precision=None) -> float:
    """Measured FLOP/s of an n x n x n jnp.dot in dtype, at the precision HED's convs use."""
    ka, kb = jax.random.split(jax.random.key(0))
    a = jax.random.normal(ka, (n, n), dtype)
    b = jax.random.normal(kb, (n, n), dtype)
    dot = jax.jit(lambda a, b: jnp.dot(a, b, precision=precision, preferred_element_type=dtype))
    dot(a, b).block_until_ready()
    t = time.perf_counter()
    for _ in range(iters):
        out = dot(a, b)
    out.block_until_ready()
    return 2 * n**3 * iters / (time.perf_counter() - t)


def test_images(batch: int, h: int, w: int) -> np.ndarray:
    """A rendered table scene resized to h x w (representative edges for the contour timing)."""
    import cv2

    if SCENE_PNG.exists():
        img = cv2.cvtColor(cv2.imread(str(SCENE_PNG)), cv2.COLOR_BGR2RGB)
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
    else:
        img = np.random.default_rng(0).integers(0, 256, (h, w, 3), np.uint8)
    return np.broadcast_to(img, (batch, h, w, 3)).copy()


def auto_chunk(batch: int, h: int, w: int, dtype) -> int:
    """Images per device call: keep the two full-resolution 64-channel activations under half the memory."""
    stats = jax.devices()[0].memory_stats() or {}
    limit = stats.get("bytes_limit")
    if not limit:
        return batch
    per_image = 3 * h * w * 64 * jnp.dtype(dtype).itemsize
    most = max(1, min(batch, limit // 2 // per_image))
    return -(-batch // -(-batch // most))  # equal chunks: one compiled shape, not a big one and a remainder


def time_hed(fn, images_dev, chunk: int, iters: int) -> tuple[float, int]:
    """Seconds per batch; halves the chunk on out-of-memory. Returns (seconds, chunk used)."""
    batch = images_dev.shape[0]
    while True:
        try:
            parts = [images_dev[i:i + chunk] for i in range(0, batch, chunk)]
            for p in parts:  # compile (both chunk shapes) and warm up
                fn(p).block_until_ready()
            t = time.perf_counter()
            for _ in range(iters):
                outs = [fn(p) for p in parts]
            jax.block_until_ready(outs)
            return (time.perf_counter() - t) / iters, chunk
        except Exception as e:  # XlaRuntimeError RESOURCE_EXHAUSTED; anything else re-raises
            if "RESOURCE_EXHAUSTED" not in str(e) and "out of memory" not in str(e).lower() or chunk == 1:
                raise
            chunk = max(1, chunk // 2)
            print(f"  out of memory; retrying with {chunk} images per call", flush=True)


def time_contours(prob: np.ndarray, cfg: contours.ContourConfig) -> tuple[float, float]:
    """(ms per frame, mean count) of the host contour pipeline on a batch of HED maps."""
    contours.count_contours(prob[:1], cfg)
    t = time.perf_counter()
    counts = contours.count_contours(prob, cfg)
    return 1e3 * (time.perf_counter() - t) / len(prob), float(counts.mean())


# ---- RENDER HOOK ---------------------------------------------------------------------------------------
# render.py is timed when it and the env import; until then (or on failure) the column says why it is empty.
@functools.lru_cache(maxsize=1)
def _render_env(frames: int):
    """The env and a batch of reset states, built (and the reset compiled) once for all sizes."""
    from mjx_declutter.config import preset
    from mjx_declutter.env import DeclutterEnv

    env = DeclutterEnv(preset("multi"), num_envs=frames)
    return env, jax.vmap(env.reset)(jax.random.split(jax.random.key(0), frames))


def time_render(h: int, w: int, frames: int) -> tuple[float | None, str]:
    try:
        from mjx_declutter import render

        env, states = _render_env(frames)
        with render.BatchRenderer(env, render.RenderConfig(height=h, width=w)) as r:
            r.render(states)
            t = time.perf_counter()
            r.render(states)
            return 1e3 * (time.perf_counter() - t) / frames, "render: multi preset, RGB + segmentation"
    except Exception as e:  # noqa: BLE001 - render.py or the env missing or failing just skips the column
        return None, f"render not timed: {type(e).__name__}: {e}"


# ---- END RENDER HOOK -----------------------------------------------------------------------------------


def _args(argv=None):
    p = cli.ArgumentParser(prog="hed_throughput", description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", nargs="+", type=parse_size, default=[parse_size(s) for s in SIZES],
                   help="image sizes HxW (default: 240x320 and thesis Table 7.3's five)")
    p.add_argument("--batch", type=cli.at_least(1), default=64, help="images per timed batch")
    p.add_argument("--iters", type=cli.at_least(1), default=5, help="timed batches per size and dtype")
    p.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"], choices=["float32", "bfloat16"])
    p.add_argument("--chunk", type=cli.at_least(1), default=None,
                   help="images per device call (default: as many as device memory holds)")
    p.add_argument("--matmul-n", type=cli.at_least(1), default=None,
                   help="matmul side for the rate (default: 8192 on a GPU, 1024 on a CPU)")
    p.add_argument("--render-frames", type=cli.at_least(0), default=16, help="frames for render ms/frame (0: skip)")
    p.add_argument("--precision", default=None, choices=["default", "high", "highest"],
                   help="lax precision of HED's convs and of the matmul (default: XLA's; TF32 for float32 "
                        "on recent NVIDIA GPUs)")
    p.add_argument("--cache-dir", default=None, help="HED weight cache (see hed_flax)")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)
    if args.out:
        try:
            cli.check_writable(args.out, "--out")
        except ValueError as e:
            p.error(str(e))
    return args


def main(argv=None) -> int:
    args = _args(argv)
    dev = jax.devices()[0]
    check = hed_flops(240, 320) + fuse_flops(240, 320)
    print(f"device: {dev.device_kind} ({dev.platform}); jax {jax.__version__}")
    print(f"HED FLOPs at 240x320: {check / 1e9:.2f} GFLOP (issue 3 states 47.0)")
    assert abs(check / 1e9 - 47.0) < 0.05, "FLOP count disagrees with the 47.0 GFLOP reference"

    n = args.matmul_n if args.matmul_n is not None else (8192 if dev.platform == "gpu" else 1024)
    rates = {d: matmul_rate(jnp.dtype(d), n, 10 if dev.platform == "gpu" else 2, args.precision)
             for d in args.dtypes}
    for d, r in rates.items():
        print(f"measured matmul rate {d}: {r / 1e12:.2f} TFLOP/s ({n}^3 jnp.dot)")

    params = hed_flax.load_params(args.cache_dir)
    fns = {d: hed_flax.make_hed_fn(params, jnp.dtype(d), args.precision) for d in args.dtypes}
    cfg = contours.ContourConfig()
    rows = []
    header = (f"{'size':>10} {'dtype':>9} {'chunk':>5} {'img/s':>9} {'GFLOP/img':>9} {'TFLOP/s':>8} "
              f"{'%roof':>6} {'contour ms':>10} {'render ms':>9}")
    print(header)
    for h, w in args.sizes:
        images = jax.device_put(test_images(args.batch, h, w))
        contour_ms = render_ms = None
        render_note = "render not timed: --render-frames 0"
        if args.render_frames:
            render_ms, render_note = time_render(h, w, args.render_frames)
        flops = hed_flops(h, w) + fuse_flops(h, w)
        for d in args.dtypes:
            chunk = args.chunk if args.chunk is not None else auto_chunk(args.batch, h, w, d)
            sec, chunk = time_hed(fns[d], images, min(chunk, args.batch), args.iters)
            if contour_ms is None:
                prob = np.asarray(fns[d](images[:min(args.batch, 16)]))
                contour_ms, mean_count = time_contours(prob, cfg)
            tflops = flops * args.batch / sec / 1e12
            row = dict(height=h, width=w, dtype=d, batch=args.batch, chunk=chunk, images_per_s=args.batch / sec,
                       gflop_per_image=flops / 1e9, tflop_per_s=tflops,
                       matmul_tflop_per_s=rates[d] / 1e12, roofline_pct=100 * tflops * 1e12 / rates[d],
                       contour_ms_per_frame=contour_ms, contour_mean_count=mean_count,
                       render_ms_per_frame=render_ms)
            rows.append(row)
            rms = "-" if render_ms is None else f"{render_ms:.2f}"
            print(f"{h:>4}x{w:<5} {d:>9} {chunk:>5} {row['images_per_s']:>9.1f} {flops / 1e9:>9.1f} "
                  f"{tflops:>8.2f} {row['roofline_pct']:>5.1f}% {contour_ms:>10.2f} {rms:>9}", flush=True)
        if render_ms is None:
            print(f"  ({render_note})")
    result = dict(device_kind=dev.device_kind, platform=dev.platform, jax=jax.__version__,
                  python=platform.python_version(), matmul_n=n, precision=args.precision,
                  matmul_tflop_per_s={d: r / 1e12 for d, r in rates.items()},
                  flops_240x320=check, contour_config=dataclasses.asdict(cfg), iters=args.iters, rows=rows,
                  render_note=render_note)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
