"""Train the learned object counter (mjx_declutter/counter.py) on rendered training scenes, then freeze it.

Scenes: `multi` scenes from PRNGKey(--seed) (never objects_revealed's held-out key), each played by the scripted
sweep and by a uniformly random policy; the start and every --every-th step are rendered from the scene camera with
the arm hidden (RGB, depth, segmentation at --size). Labels: the segmentation's visible objects (render.py's
rule). On `multi` alone 89% of the frames show 9 objects, and a counter fitted to them learns that constant
(bench/RESULTS.md, "Camera-only counts"); --levels N ... trains on contours_vs_visible's clutter levels instead
(N objects on the table, stacks and hidden objects as there), --episodes episodes per policy of each level. A
tenth of the scenes (whole episodes) is kept apart to validate; the script prints the validation error and
writes the counter (.npz) and a JSON report beside it. bench/count_tracking.py --counter FILE then reads it as
the `learned` count source on the held-out scenes.

    python bench/train_counter.py --out docs/results/counter/counter.npz     # 512 episodes, 120x160 inputs
    python bench/train_counter.py --levels 3 6 9 12 18 24 --episodes 64 --out /tmp/counter/levels.npz
    python bench/train_counter.py --quick --out /tmp/counter.npz             # a smoke run
"""
from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mjx_declutter import cli, config, counter, depth_count, rollout  # noqa: E402
from mjx_declutter.env import DeclutterEnv  # noqa: E402
from mjx_declutter.render import BatchRenderer, RenderConfig, written  # noqa: E402
from contours_vs_visible import level_config  # noqa: E402  (bench/ is on the path: this script's folder)

PROG = "train_counter"


def parser():
    p = cli.ArgumentParser(prog=PROG, description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=cli.at_least(2), default=None, help="episodes per policy (and per level; "
                   "default 256, quick 4)")
    p.add_argument("--levels", nargs="+", type=cli.at_least(1), default=None, metavar="N",
                   help="clutter levels, objects on the table (contours_vs_visible's scenes; default: `multi` only)")
    p.add_argument("--batch", type=cli.at_least(1), default=64, help="scenes rolled out at once")
    p.add_argument("--every", type=cli.at_least(1), default=10, help="render every this many steps (and the start)")
    p.add_argument("--size", type=cli.parse_size, default=(240, 320), help="render HxW (count_tracking's base)")
    p.add_argument("--input-size", type=cli.parse_size, default=None, help="the network's input HxW "
                   "(default 120x160, quick 30x40)")
    p.add_argument("--steps", type=cli.at_least(1), default=None, help="Adam steps (default 3000, quick 20)")
    p.add_argument("--episode-length", type=cli.at_least(1), default=None, help="default: the preset's (quick 4)")
    p.add_argument("--seed", type=cli.at_least(0), default=1, help="root of the training scenes and the init")
    p.add_argument("--quick", action="store_true", help="toy size on CPU (smoke test)")
    p.add_argument("--out", required=True, help="the counter file (.npz); a .json report goes beside it")
    return p


def frames(env, policies, renderer, key, n: int, every: int):
    """Inputs and labels of n episodes of each policy from ``key``'s scenes: the start and every ``every``-th step,
    as (rgb, depth, visible, episode index)."""
    rgb, depth, visible, episode = [], [], [], []
    for p, act in enumerate(policies):
        start, _, trace = rollout.rollout(env, act, key, n, record=written)
        picked = [written(start)] + [jax.tree.map(lambda x, t=t: x[t], trace)
                                     for t in range(every - 1, env.episode_length, every)]
        for w in picked:
            c, s, d = renderer.render_rgbd(w)
            rgb.append(c)
            depth.append(d)
            visible.append(renderer.visible_objects(s))
            episode.append(np.arange(n) + p * n)
    return np.concatenate(rgb), np.concatenate(depth), np.concatenate(visible), np.concatenate(episode)


def level_frames(env, root, n: int, a, size, first: int, label) -> list:
    """(inputs, visible, episode) of n episodes per policy on ``env``'s scenes from ``root``, in batches; episode
    indices from ``first``."""
    parts = []
    policies = (rollout.sweep_policy(env), rollout.random_policy(env))  # made once: one compiled rollout each
    with BatchRenderer(env, RenderConfig(*a.size)) as renderer:
        plane, roi = depth_count.table_depth(renderer.model, renderer.camera, *a.size), renderer.table_roi()
        keys = jax.random.split(root, -(-n // a.batch))
        for i, key in enumerate(keys):
            m = min(a.batch, n - i * a.batch)
            rgb, dep, vis, ep = frames(env, policies, renderer, key, m, a.every)
            parts.append((counter.inputs(rgb, dep, plane, roi, size), vis, ep + first + len(policies) * i * a.batch))
            where = "" if label is None else f"level {label}: "
            print(f"{PROG}: {where}scenes {i + 1} of {len(keys)}: {len(vis)} frames, visible {vis.min()}-"
                  f"{vis.max()}", file=sys.stderr, flush=True)
    return parts


def main(argv=None):
    a = parser().parse_args(argv)
    pick = cli.sizer(a.quick)
    n, steps, size = pick(a.episodes, 4, 256), pick(a.steps, 20, 3000), pick(a.input_size, (30, 40), (120, 160))
    out = Path(a.out)
    try:
        cli.check_writable(str(out), "--out")
        RenderConfig(*a.size).validate()
        if min(size) < 8:  # the network's four stride-2 convolutions
            raise ValueError(f"--input-size must be at least 8x8, got {size[0]}x{size[1]}")
    except ValueError as e:
        cli.fail(PROG, e)
    length = pick(a.episode_length, 4, None)
    over = {"episode_length": length} if length else {}
    try:
        scenes = [(None, config.preset("multi", **over))] if a.levels is None else [
            (k, dataclasses.replace(level_config(k), **over).validate()) for k in a.levels]
    except ValueError as e:
        cli.fail(PROG, f"--levels: {e}")
    t0 = time.perf_counter()
    parts = []
    for k, cfg in scenes:  # one env (shapes) per level; `multi` alone keeps PRNGKey(seed)'s scenes of old
        root = jax.random.PRNGKey(a.seed) if k is None else jax.random.fold_in(jax.random.PRNGKey(a.seed), k)
        parts += level_frames(DeclutterEnv(cfg, num_envs=min(a.batch, n)), root, n, a, size,
                              first=int(parts[-1][2].max()) + 1 if parts else 0, label=k)
        jax.clear_caches()  # each level's compiled rollouts: seven levels' worth ran LLVM out of memory at 24 GiB
    x, y, ep = (np.concatenate(v) for v in zip(*parts))
    data_s = time.perf_counter() - t0
    held = np.random.default_rng(a.seed).random(ep.max() + 1) < 0.1  # whole episodes kept apart
    held[ep[0]] = False  # at least one episode to train on
    val, train = held[ep], ~held[ep]
    card = {"size": list(size), "channels": [16, 32, 64, 64], "hidden": 64, "render": list(a.size),
            "seed": a.seed, "episodes": int(ep.max() + 1), "frames": int(train.sum()), "every": a.every,
            "episode_length": scenes[0][1].episode_length, "levels": a.levels}
    t1 = time.perf_counter()
    params = counter.fit(x[train], y[train], card, steps, seed=a.seed,
                         log=lambda s, loss: print(f"{PROG}: step {s} of {steps}: loss {loss:.3f}",
                                                   file=sys.stderr, flush=True))
    fit_s = time.perf_counter() - t1
    _, predict = counter.make_count_fn(params, card)
    mae = lambda mask: float(np.abs(predict(x[mask]) - y[mask]).mean()) if mask.any() else None
    exact = float((predict(x[val]) == y[val]).mean()) if val.any() else None
    mode = int(np.bincount(y[train]).argmax())  # the constant guess the counter must beat
    constant = float(np.abs(mode - y[val]).mean()) if val.any() else None
    report = {**card, "device": jax.devices()[0].device_kind, "steps": steps, "data_s": data_s, "fit_s": fit_s,
              "validation_frames": int(val.sum()), "validation_mae": mae(val), "validation_exact": exact,
              "train_mae": mae(train), "constant": mode, "constant_validation_mae": constant,
              "label_mean": float(y.mean()), "label_std": float(y.std()),
              "label_range": [int(y.min()), int(y.max())]}
    counter.save(str(out), params, card)
    out.with_suffix(".json").write_text(json.dumps(report, indent=1))
    print(f"{PROG}: {len(y)} frames ({data_s:.0f} s), fitted in {fit_s:.0f} s; MAE train {report['train_mae']}, "
          f"validation {report['validation_mae']} on {report['validation_frames']} frames (exact "
          f"{report['validation_exact']}; always {mode}: MAE {constant}; labels {y.mean():.2f} ± {y.std():.2f}); "
          f"wrote {out} and its .json")


if __name__ == "__main__":
    main()
