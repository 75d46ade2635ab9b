"""Choose the depth count's thresholds on training scenes, then test the choice on held-out ones (issue 32).

depth_count.DepthConfig's defaults were set by reasoning about the scene (the smallest object's step at 45°, a
sensor's noise). This bench asks the data instead, without touching the held-out scenes while choosing:

1. `--scenes` training `multi` scenes (PRNGKey(--seed), never objects_revealed's held-out key) are played once by
   the scripted sweep and once by a uniformly random policy; the start and both ends are rendered (depth and
   segmentation, the arm hidden), as in bench/count_tracking.py.
2. Every (rise, jump, min_area) of the grid counts those depth images; the config whose count change has the
   highest Spearman rho against the objects revealed (segmentation) is chosen. Ties keep the earlier config, and
   the defaults come first.
3. The default and the chosen config are then scored once on `--heldout` held-out scenes (count_tracking's scenes
   for the same --batch), with the scene-bootstrap 95% interval of rho.

It writes a CSV of the grid on the training scenes and a JSON of the choice and its held-out test.

    python bench/tune_depth_count.py --out docs/results/count_tracking/tune_regions     # 128 + 256 scenes
    python bench/tune_depth_count.py --quick --out /tmp/tune                            # a smoke run
"""
from __future__ import annotations

import csv
import dataclasses
import itertools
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

import objects_revealed  # noqa: E402
from contours_vs_visible import spearman  # noqa: E402
from count_tracking import _blowup, scene_bootstrap, sign_agreement  # noqa: E402

from mjx_declutter import cli, config, depth_count, rollout  # noqa: E402
from mjx_declutter.env import DeclutterEnv  # noqa: E402
from mjx_declutter.render import BatchRenderer, RenderConfig  # noqa: E402

PROG = "tune_depth_count"
DEFAULT = depth_count.DepthConfig()
FIELDS = ("rise", "jump", "min_area", "cut", "colour")  # the grid's DepthConfig fields, the CSV's first columns


def scene_flags(p) -> None:
    """The training scenes' flags, which bench/depth_misses.py shares."""
    p.add_argument("--scenes", type=cli.at_least(2), default=None, help="training scenes (default 128, quick 4)")
    p.add_argument("--batch", type=cli.at_least(1), default=64, help="scenes rolled out at once")
    p.add_argument("--seed", type=cli.at_least(0), default=2, help="root key of the training scenes")
    p.add_argument("--size", type=cli.parse_size, default=None, help="render HxW (default 240x320, quick 60x80)")
    p.add_argument("--episode-length", type=cli.at_least(1), default=None, help="default: the preset's (quick 4)")
    p.add_argument("--quick", action="store_true", help="toy size on CPU (smoke test)")


def check_scenes(a, out: Path, size, verb: str) -> None:
    """ValueError unless --out can be written, the render size is valid and --seed is not the held-out key."""
    cli.check_writable(str(out.with_suffix(".json")), "--out")
    RenderConfig(*size).validate()
    if a.seed == objects_revealed.HELD_OUT_KEY:
        raise ValueError(f"--seed {a.seed} is objects_revealed's held-out key: {verb} on other scenes")


def multi_env(a, pick, n: int) -> DeclutterEnv:
    """The `multi` env of the scenes, --batch of them at once (at most n)."""
    length = pick(a.episode_length, 4, None)
    return DeclutterEnv(config.preset("multi", **({"episode_length": length} if length else {})),
                        num_envs=min(a.batch, n))


def parser():
    p = cli.ArgumentParser(prog=PROG, description=__doc__.split("\n")[0])
    p.add_argument("--source", choices=depth_count.SOURCES, default="regions", help="the depth count to tune")
    scene_flags(p)
    p.add_argument("--heldout", type=cli.at_least(2), default=None, help="held-out scenes (default 256, quick 4)")
    p.add_argument("--rise", type=cli.at_least(0.0, float), nargs="+", default=[DEFAULT.rise, 0.005, 0.02],
                   help="metres above the table plane for an object pixel")
    p.add_argument("--jump", type=cli.at_least(0.0, float), nargs="+", default=[DEFAULT.jump, 0.01, 0.02, 0.03],
                   help="metres of depth step that part two surfaces")
    p.add_argument("--min-area", type=cli.at_least(0.0, float), nargs="+", default=[DEFAULT.min_area, 10.0, 40.0],
                   help="px^2 at 240x320 of the smallest counted region")
    p.add_argument("--cut", choices=depth_count.CUTS, nargs="+", default=[DEFAULT.cut],
                   help="which side of a depth step is cut (depth_count.DepthConfig.cut)")
    p.add_argument("--colour", type=cli.at_least(0.0, float), nargs="+", default=[],
                   help="chromaticity steps that also part two surfaces (the RGB-D count), each tried beside "
                   "depth alone")
    p.add_argument("--out", required=True, help="output prefix (.csv of the grid, .json of the choice)")
    return p


def grid(a) -> list[depth_count.DepthConfig]:
    """DepthConfig's defaults, then every other config of the flags' values."""
    out = [depth_count.DepthConfig(rise=r, jump=j, min_area=m, cut=k, colour=c)
           for r, j, m, k, c in itertools.product(a.rise, a.jump, a.min_area, a.cut, [None, *a.colour])]
    return list(dict.fromkeys([DEFAULT, *out]))



def episodes(env, renderer, key, scenes: int, batch: int, rgb: bool = False,
             segmentation: bool = False) -> dict[str, np.ndarray]:
    """Depth at the start and at each policy's end, and visible objects, of ``scenes`` scenes from ``key`` (one
    key per batch, objects_revealed's layout), blown-up episodes left out. One row per (scene, policy); with
    ``rgb`` the start's and end's colour images too (rgb_start, rgb_end), with ``segmentation`` their
    segmentations (seg_start, seg_end: int16 object indices)."""
    policies = {"sweep": rollout.sweep_policy(env), "random": rollout.random_policy(env)}
    rows = {k: [] for k in ("scene", "policy", "depth_start", "depth_end", "visible_start", "visible_end",
                            *(("rgb_start", "rgb_end") if rgb else ()),
                            *(("seg_start", "seg_end") if segmentation else ()))}
    for i, k in enumerate(jax.random.split(key, -(-scenes // batch))):
        m = min(batch, scenes - i * batch)
        start = None
        for name, act in policies.items():
            s0, s1, blown = rollout.rollout(env, act, k, m, record=_blowup)
            if start is None:
                rgb0, seg0, depth0 = renderer.render_rgbd(s0)
                start = {"depth_start": depth0, "visible_start": renderer.visible_objects(seg0),
                         "seg_start": seg0.astype(np.int16), "rgb_start": rgb0}
            colour, seg, depth = renderer.render_rgbd(s1)
            keep = ~np.asarray(blown).any(0)
            got = {**start, "scene": np.arange(m) + i * batch, "policy": np.full(m, name), "depth_end": depth,
                   "visible_end": renderer.visible_objects(seg), "seg_end": seg.astype(np.int16), "rgb_end": colour}
            for key_ in rows:
                rows[key_].append(np.asarray(got[key_])[keep])
        print(f"{PROG}: scenes {i * batch + m} of {scenes}", file=sys.stderr, flush=True)
    return {k: np.concatenate(v) for k, v in rows.items()}


def choose(rhos) -> int:
    """Index of the highest rho; the earliest of equals (the defaults come first); an undefined rho ranks last."""
    return max(range(len(rhos)), key=lambda i: (np.nan_to_num(rhos[i], nan=-2.0), -i))


def score(data: dict, source: str, plane, roi, cfg) -> dict:
    """rho (with its scene-bootstrap interval), sign agreement and level error of one config's count."""
    start = depth_count.count(source, data["depth_start"], plane, roi, cfg, data.get("rgb_start"))
    end = depth_count.count(source, data["depth_end"], plane, roi, cfg, data.get("rgb_end"))
    revealed = data["visible_end"] - data["visible_start"]
    change = end - start
    rows = [{"scene": int(s), "change": int(c), "revealed": int(r)}
            for s, c, r in zip(data["scene"], change, revealed)]
    return {"rho": spearman(change, revealed), "rho_ci95": scene_bootstrap(rows, "change"),
            "sign_agreement": sign_agreement(change, revealed),
            "level_mae": float(np.abs(np.concatenate([start - data["visible_start"],
                                                      end - data["visible_end"]])).mean())}


def main(argv=None):
    a = parser().parse_args(argv)
    pick = cli.sizer(a.quick)
    scenes, heldout, size = pick(a.scenes, 4, 128), pick(a.heldout, 4, 256), pick(a.size, (60, 80), (240, 320))
    out = Path(a.out)
    try:
        check_scenes(a, out, size, "choose")
        configs = [c.validate() for c in grid(a)]
    except ValueError as e:
        cli.fail(PROG, e)
    env = multi_env(a, pick, max(scenes, heldout))
    t0 = time.perf_counter()
    with BatchRenderer(env, RenderConfig(*size)) as renderer:
        plane, roi = depth_count.table_depth(renderer.model, renderer.camera, *size), renderer.table_roi()
        train = episodes(env, renderer, jax.random.PRNGKey(a.seed), scenes, a.batch, rgb=bool(a.colour))
        table = []
        for cfg in configs:
            table.append({**{k: getattr(cfg, k) for k in FIELDS}, **score(train, a.source, plane, roi, cfg)})
        best = choose([r["rho"] for r in table])
        chosen = configs[best]
        test = episodes(env, renderer, jax.random.PRNGKey(objects_revealed.HELD_OUT_KEY), heldout, a.batch,
                        rgb=chosen.colour is not None)
        held = {"default": score(test, a.source, plane, roi, configs[0]),
                "chosen": score(test, a.source, plane, roi, chosen)}
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[*FIELDS, "rho", "rho_lo", "rho_hi", "sign_agreement", "level_mae"])
        w.writeheader()
        for r in table:
            w.writerow({**{k: v for k, v in r.items() if k != "rho_ci95"}, "rho_lo": r["rho_ci95"][0],
                        "rho_hi": r["rho_ci95"][1]})
    report = {"source": a.source, "device": jax.devices()[0].device_kind, "size": list(size),
              "seed": a.seed, "training_episodes": len(train["scene"]), "heldout_episodes": len(test["scene"]),
              "scene_key": objects_revealed.HELD_OUT_KEY, "batch": a.batch, "episode_length": env.episode_length,
              "default": dataclasses.asdict(configs[0]), "chosen": dataclasses.asdict(chosen),
              "training": {"default": table[0], "chosen": table[best]}, "heldout": held,
              "seconds": time.perf_counter() - t0}
    out.with_suffix(".json").write_text(json.dumps(report, indent=1))
    print(f"{'config (rise/jump/min_area/cut)':<34} {'rho train':>9} {'rho held-out':>12} {'95% scene bootstrap':>19} "
          f"{'sign agr.':>9}")
    for name, cfg, tr in (("default", configs[0], table[0]), ("chosen", chosen, table[best])):
        h = held[name]
        label = (f"{name} {cfg.rise:g}/{cfg.jump:g}/{cfg.min_area:g}/{cfg.cut}"
                 + (f"/colour {cfg.colour:g}" if cfg.colour is not None else ""))
        lo, hi = h["rho_ci95"]
        print(f"{label:<34} {tr['rho']:>9.3f} {h['rho']:>12.3f} {f'[{lo:.3f}, {hi:.3f}]':>19} "
              f"{h['sign_agreement']:>9.2f}")
    print(f"{PROG}: {len(configs)} configs on {len(train['scene'])} training episodes, tested on "
          f"{len(test['scene'])} held-out ones; wrote {out.with_suffix('.csv')} and .json")


if __name__ == "__main__":
    main()
