"""Which camera-only count tracks the objects a push reveals? (issue 32, the tracking benchmark)

On `--scenes` held-out `multi` scenes (experiments/objects_revealed.py's held-out key and batches, so the same
scenes as its table), each policy plays one episode per scene: the scripted sweep, a uniformly random policy and,
with --checkpoint DIR or --pretrained NAME, a trained one, whose episodes begin with the count it trained on
(checkpoint.measured_count) as objects_revealed's do (the CSV's seen_start: the count in the policy's first
observation, empty where none was measured). The start and the end of every episode are rendered from the scene
camera with the arm hidden (RGB, depth and segmentation), and each count source reads them:

- hed@HxW: HED contours (hed_flax, contours.py's rule) at each --hed-sizes render size (Table 7.3's scales);
- canny: Canny edges of the grey image, counted by the same rule (contours_vs_visible's baseline);
- depth_regions, depth_edges, depth_regions_fine: depth_count.py's counts of MuJoCo's depth render (a Fetch head
  camera is RGB-D), each with its config (perception.DEPTH_SOURCES); the paired bootstrap of a depth source's rho
  minus depth_regions' says whether it tracks better on the same episodes;
- learned: with --counter FILE, the frozen learned counter (counter.py, trained by bench/train_counter.py on
  training scenes only) on the base render's RGB-D.

The truth is the segmentation's visible objects (render.py's rule); `revealed` = visible at the end minus at the
start. Per source it reports Spearman's rho of the count's change against revealed (over every episode, and per
policy), the sign agreement (the share of episodes that changed the visible objects whose count moved the same
way), the mean change per policy and the host milliseconds per image. It writes a CSV (one row per episode), a
JSON summary and a scatter PNG per source (change against revealed, coloured by policy).

    python bench/count_tracking.py --out docs/results/count_tracking                   # 256 scenes, 240x320
    python bench/count_tracking.py --hed-sizes 240x320 360x420 720x1080 --out /tmp/ct  # Table 7.3's scales
    python bench/count_tracking.py --quick --out /tmp/ct                               # a smoke run
    python bench/count_tracking.py --redraw --out /tmp/ct   # statistics and plots again from /tmp/ct.csv and .json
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
sys.path.insert(0, str(ROOT / "experiments"))  # objects_revealed: the held-out scenes and how a policy is loaded

import objects_revealed  # noqa: E402
from contours_vs_visible import canny_counts, spearman  # noqa: E402

from mjx_declutter import (checkpoint, cli, config, contours, counter, depth_count, hed_flax, pretrained,  # noqa: E402
                           rollout)
from mjx_declutter.perception import DEPTH_SOURCES, count_depth  # noqa: E402
from mjx_declutter.ddpg_her import make_policy  # noqa: E402
from mjx_declutter.env import DeclutterEnv  # noqa: E402
from mjx_declutter.render import BatchRenderer, RenderConfig  # noqa: E402

PROG = "count_tracking"
POLICIES = ("sweep", "random", "trained")
BASE = ("canny", *DEPTH_SOURCES)  # the sources read from the base-size render


def parser():
    p = cli.ArgumentParser(prog=PROG, description=__doc__.split("\n")[0])
    p.add_argument("--scenes", type=cli.at_least(2), default=None, help="held-out scenes (default 256, quick 4)")
    p.add_argument("--batch", type=cli.at_least(1), default=64, help="scenes rolled out at once")
    p.add_argument("--policies", nargs="+", choices=POLICIES, default=None,
                   help="policies to play (default sweep random, and trained with --checkpoint)")
    p.add_argument("--checkpoint", metavar="DIR", help="logdir of a trained declutter run (the trained policy)")
    p.add_argument("--epoch", type=cli.at_least(1), default=None, help="the checkpoint's epoch (default: newest)")
    pretrained.add_flag(p)
    p.add_argument("--size", type=cli.parse_size, default=None,
                   help="the base render, HxW (default 240x320, quick 60x80): segmentation, depth and the base sources")
    p.add_argument("--hed-sizes", type=cli.parse_size, nargs="+", default=None,
                   help="HED render sizes (default: --size)")
    p.add_argument("--episode-length", type=cli.at_least(1), default=None,
                   help="steps per episode (default: the preset's, quick 4)")
    p.add_argument("--counter", metavar="FILE", help="a learned counter (bench/train_counter.py): source 'learned'")
    p.add_argument("--scene-key", type=objects_revealed.scene_key, default=objects_revealed.HELD_OUT_KEY,
                   help="root key of the held-out scenes (objects_revealed's)")
    p.add_argument("--quick", action="store_true", help="toy size on CPU (smoke test)")
    p.add_argument("--redraw", action="store_true",
                   help="plays nothing: the statistics, table and plots again from --out's CSV and JSON")
    p.add_argument("--out", default="docs/results/count_tracking", help="output prefix (.csv, .json, _<source>.png)")
    return p


def _policies(a, env_kwargs):
    """{name: (env, act)} of the asked policies; the trained one sees what its run saw (objects_revealed)."""
    names = a.policies or (("sweep", "random", "trained") if a.checkpoint else ("sweep", "random"))
    if "trained" in names and not a.checkpoint:
        raise ValueError("--policies trained needs --checkpoint DIR")
    kwargs = dict(env_kwargs)
    a.start_count = None
    if a.checkpoint:
        trained_env, train_cfg, ts, a.epoch = checkpoint.load_checkpoint(a.checkpoint, a.epoch)
        kwargs.update({k: getattr(trained_env.cfg, k) for k in objects_revealed.POLICY_VIEW})
        a.start_count = checkpoint.measured_count(a.checkpoint, a.epoch)  # what its episodes began with
        if a.start_count not in (None, "visible", *DEPTH_SOURCES):
            raise ValueError(f"the checkpoint's policy began its episodes with the {a.start_count!r} count, which "
                             "this bench does not give its start: measure it with experiments/objects_revealed.py")
    n = min(a.batch, a.scenes)
    env = DeclutterEnv(config.preset("multi", **kwargs), num_envs=n)
    blind = DeclutterEnv(config.preset("multi", **{**kwargs, "ray_count": 0}), num_envs=n) if env.cfg.ray_count \
        else env  # the scripted policies never read the count (objects_revealed)
    out = {"sweep": (blind, rollout.sweep_policy(blind)), "random": (blind, rollout.random_policy(blind))}
    if "trained" in names:
        if (trained_env.obs_size, trained_env.goal_size) != (env.obs_size, env.goal_size):
            raise ValueError(f"the checkpoint's policy takes obs/goal sizes {trained_env.obs_size}/"
                             f"{trained_env.goal_size}, the multi scenes give {env.obs_size}/{env.goal_size}")
        out["trained"] = (env, make_policy(env, train_cfg).mean(ts))
    return {k: out[k] for k in names}, blind


class Sources:
    """Every count source of the bench for a batch of states: renders at the base size (RGB-D and segmentation)
    and at each HED size, then counts. ``seconds`` accumulates host time per source and for the renders, and
    ``images`` the images counted, both from the second call on: the first call compiles HED and the counters
    and opens the renderers, which is not a cost per image."""

    def __init__(self, env, base: tuple[int, int], hed_sizes, params, learned=None):
        self.base = BatchRenderer(env, RenderConfig(*base))
        self.hed_renderers = {s: (self.base if s == base else BatchRenderer(env, RenderConfig(*s)))
                              for s in hed_sizes}
        self.rois = {s: r.table_roi() for s, r in self.hed_renderers.items()}
        self.roi = self.base.table_roi()
        self.plane = depth_count.table_depth(self.base.model, self.base.camera, *base)
        self.hed = hed_flax.make_hed_fn(params)
        self.rule = contours.ContourConfig()
        self.names = [f"hed@{h}x{w}" for h, w in hed_sizes] + list(BASE) + (["learned"] if learned else [])
        self.learned = counter.make_count_fn(*learned)[0] if learned else None
        self.seconds = dict.fromkeys(self.names + ["render"], 0.0)
        self.images = 0
        self.calls = 0

    def close(self):
        for r in {id(r): r for r in (self.base, *self.hed_renderers.values())}.values():
            r.close()

    def _timed(self, name, fn, *args):
        t0 = time.perf_counter()
        out = fn(*args)
        if self.calls:
            self.seconds[name] += time.perf_counter() - t0
        return out

    def __call__(self, states) -> dict[str, np.ndarray]:
        out = self._count(states)
        self.calls += 1
        return out

    def _count(self, states) -> dict[str, np.ndarray]:
        rgb, seg, depth = self._timed("render", self.base.render_rgbd, states)
        self.images += len(rgb) if self.calls else 0
        out = {"visible": self.base.visible_objects(seg)}
        for (h, w), r in self.hed_renderers.items():
            img = rgb if r is self.base else self._timed("render", lambda: r.render(states, segmentation=False)[0])
            prob = self._timed(f"hed@{h}x{w}", lambda: np.asarray(jax.block_until_ready(self.hed(img))))
            out[f"hed@{h}x{w}"] = self._timed(f"hed@{h}x{w}", contours.count_contours, prob, self.rule,
                                              self.rois[(h, w)])
        out["canny"] = self._timed("canny", canny_counts, rgb, 50, 150, self.rule, self.roi)
        for name in DEPTH_SOURCES:
            out[name] = self._timed(name, count_depth, name, depth, self.plane, self.roi, rgb)
        if self.learned:
            out["learned"] = self._timed("learned", self.learned, rgb, depth, self.plane, self.roi)
        return out


def _blowup(states):
    return states.info["blowup"]


def sign_agreement(change, revealed) -> float:
    """Among episodes whose visible objects changed, the share whose count changed the same way (a count that
    stayed put disagrees); nan if no episode changed them."""
    change, revealed = np.asarray(change), np.asarray(revealed)
    moved = revealed != 0
    return float(np.mean(np.sign(change[moved]) == np.sign(revealed[moved]))) if moved.any() else float("nan")


def scene_bootstrap(rows: list[dict], key: str, n_boot: int = 2000, seed: int = 0, minus: str | None = None
                    ) -> list[float]:
    """95% percentile interval of Spearman's rho of ``key`` against revealed, resampling the scenes with
    replacement and keeping each scene's episodes (one per policy) together; with ``minus``, of rho(key) minus
    rho(minus) on each resample (paired: the same episodes); [nan, nan] when every resample's rho is undefined
    (a constant count)."""
    scenes = sorted({r["scene"] for r in rows})
    by_scene = {s: [] for s in scenes}
    for r in rows:
        by_scene[r["scene"]].append((r[key], r["revealed"], r[minus or key]))
    pairs = [np.array(by_scene[s], float) for s in scenes]
    rng = np.random.default_rng(seed)
    rhos = []
    for _ in range(n_boot):
        xy = np.concatenate([pairs[i] for i in rng.integers(0, len(scenes), len(scenes))])
        rhos.append(spearman(xy[:, 0], xy[:, 1]) - (spearman(xy[:, 2], xy[:, 1]) if minus else 0.0))
    rhos = np.array(rhos)
    rhos = rhos[np.isfinite(rhos)]
    return [float(np.percentile(rhos, 2.5)), float(np.percentile(rhos, 97.5))] if rhos.size else [np.nan] * 2


def summarise(rows: list[dict], names: list[str], seconds: dict, images: int) -> dict:
    """Per source: Spearman of its change against revealed (all episodes, with its scene-bootstrap 95% interval,
    and per policy), sign agreement, the mean change per policy, and host ms per image."""
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    col = lambda key, pol=None: np.array([r[key] for r in rows if pol is None or r["policy"] == pol], float)
    out = {"revealed": {p: float(col("revealed", p).mean()) for p in policies}, "sources": {}}
    for name in names:
        ch = f"{name}_change"
        out["sources"][name] = {
            "spearman": spearman(col(ch), col("revealed")),
            "spearman_ci95": scene_bootstrap(rows, ch),
            "spearman_per_policy": {p: spearman(col(ch, p), col("revealed", p)) for p in policies},
            "sign_agreement": sign_agreement(col(ch), col("revealed")),
            "mean_change": {p: float(col(ch, p).mean()) for p in policies},
            "ms_per_image": 1e3 * seconds[name] / max(images, 1)}
        if name in DEPTH_SOURCES and name != "depth_regions" and "depth_regions" in names:
            out["sources"][name]["minus_depth_regions_ci95"] = scene_bootstrap(rows, ch, minus="depth_regions_change")
    out["render_ms_per_image"] = 1e3 * seconds["render"] / max(images, 1)
    return out


def scatter(rows, name: str, stats: dict, path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5.2, 4.2))
    rng = np.random.default_rng(0)
    for pol, marker in zip(dict.fromkeys(r["policy"] for r in rows), "o^sx"):
        mine = [r for r in rows if r["policy"] == pol]
        x = np.array([r["revealed"] for r in mine]) + rng.uniform(-0.15, 0.15, len(mine))
        y = np.array([r[f"{name}_change"] for r in mine]) + rng.uniform(-0.15, 0.15, len(mine))
        ax.scatter(x, y, s=10, marker=marker, alpha=0.6, label=f"{pol} (ρ = {stats['spearman_per_policy'][pol]:.2f})")
    ax.axhline(0, c="gray", lw=0.6)
    ax.axvline(0, c="gray", lw=0.6)
    ax.set_xlabel("objects revealed (segmentation, end − start)")
    ax.set_ylabel(f"{name}: change of the count")
    ax.set_title(f"{title}\n{name}: ρ = {stats['spearman']:.2f}, sign agreement {stats['sign_agreement']:.2f}",
                 fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    a = parser().parse_args(argv)
    if a.redraw:
        return redraw(Path(a.out))
    pick = cli.sizer(a.quick)
    a.scenes, a.size = pick(a.scenes, 4, 256), pick(a.size, (60, 80), (240, 320))
    hed_sizes = list(dict.fromkeys(a.hed_sizes or [a.size]))
    out = Path(a.out)
    try:
        cli.check_writable(str(out.with_suffix(".csv")), "--out")
        for size in (a.size, *hed_sizes):
            RenderConfig(*size).validate()
        learned = counter.load(a.counter) if a.counter else None
        pretrained.checkpoint_of(a)
        length = pick(a.episode_length, 4, None)
        policies, env = _policies(a, {"episode_length": length} if length else {})
        params = hed_flax.load_params()
    except (ValueError, hed_flax.WeightsError) as e:
        cli.fail(PROG, e)
    sources = Sources(env, a.size, hed_sizes, params, learned)
    keys = jax.random.split(jax.random.PRNGKey(a.scene_key), -(-a.scenes // a.batch))  # objects_revealed's
    rows = []
    try:
        for i, key in enumerate(keys):
            m = min(a.batch, a.scenes - i * a.batch)
            start = None  # every policy starts from the batch's same scenes: measured once
            for name, (penv, act) in policies.items():
                t0 = time.perf_counter()
                seen = {}  # a trained policy's start count, as objects_revealed gives it: its counts are the start's

                def seed(s, seen=seen):
                    seen["start"] = sources(s)
                    return seen["start"][a.start_count]

                s0, s1, blown = rollout.rollout(penv, act, key, m, record=_blowup, start_count=seed if (
                    name == "trained" and a.start_count) else None)
                start = start or seen.get("start") or sources(s0)
                end = sources(s1)
                blown = np.asarray(blown).any(0)
                seen_start = np.where(np.asarray(s0.info["contours_measured"]), np.asarray(s0.info["contours"]),
                                      np.nan)
                for j in range(m):
                    row = {"policy": name, "scene": i * a.batch + j, "blowup": bool(blown[j]),
                           "visible_start": int(start["visible"][j]), "visible_end": int(end["visible"][j]),
                           "seen_start": "" if np.isnan(seen_start[j]) else int(seen_start[j])}  # in its obs
                    row["revealed"] = row["visible_end"] - row["visible_start"]
                    for src in sources.names:
                        row[f"{src}_start"], row[f"{src}_end"] = int(start[src][j]), int(end[src][j])
                        row[f"{src}_change"] = row[f"{src}_end"] - row[f"{src}_start"]
                    rows.append(row)
                print(f"{PROG}: batch {i + 1} of {len(keys)}, {name}: {m} episodes in {time.perf_counter() - t0:.0f} s",
                      file=sys.stderr, flush=True)
    finally:
        sources.close()
    kept = [r for r in rows if not r["blowup"]]  # a blown-up scene's render says nothing about decluttering
    summary = summarise(kept, sources.names, sources.seconds, sources.images)
    summary.update(device=jax.devices()[0].device_kind, scenes=a.scenes, episodes=len(rows), blowups=len(rows) -
                   len(kept), size=list(a.size), hed_sizes=[list(s) for s in hed_sizes],
                   episode_length=env.episode_length, scene_key=a.scene_key, policies=list(policies),
                   checkpoint=a.checkpoint, epoch=a.epoch,
                   depth_configs={k: dataclasses.asdict(c) for k, (_, c) in DEPTH_SOURCES.items()},
                   counter=a.counter and {"file": a.counter, **learned[1]})
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    report(kept, summary, out)


def redraw(out: Path) -> None:
    """The statistics, plots and table of an earlier run again, from its CSV and JSON (the run's timings, device
    and settings are kept): for a result whose plots did not come back, or statistics added since."""
    try:
        with open(out.with_suffix(".csv"), newline="") as f:
            rows = list(csv.DictReader(f))
        old = json.loads(out.with_suffix(".json").read_text())
    except (OSError, ValueError) as e:
        cli.fail(PROG, f"--redraw needs the CSV and JSON of an earlier run at --out {out}: {e}")
    cli.check_writable(str(out.with_suffix(".json")), "--out")
    for r in rows:
        r["blowup"] = r["blowup"] == "True"
        for k in r:
            if k not in ("policy", "blowup"):
                r[k] = int(r[k]) if r[k] != "" else None  # seen_start: empty where nothing was measured
    kept = [r for r in rows if not r["blowup"]]
    names = list(old["sources"])
    per = {n: old["sources"][n]["ms_per_image"] for n in names} | {"render": old["render_ms_per_image"]}
    summary = {**old, **summarise(kept, names, {k: v / 1e3 for k, v in per.items()}, 1)}
    report(kept, summary, out)


def report(kept: list[dict], summary: dict, out: Path) -> None:
    """The JSON summary, a scatter PNG per source and the printed table."""
    out.with_suffix(".json").write_text(json.dumps(summary, indent=1))
    title = f"{summary['scenes']} held-out multi scenes, {summary['episode_length']} steps, {summary['device']}"
    for name, stats in summary["sources"].items():
        scatter(kept, name, stats, out.with_name(f"{out.name}_{name.replace('@', '_')}.png"), title)
    pols = summary["policies"]
    print("revealed per episode: " + ", ".join(f"{p} {summary['revealed'][p]:+.2f}" for p in pols))
    w = max(len(n) for n in summary["sources"])
    print(f"{'source':<{w}} {'Spearman':>8} {'95% scene bootstrap':>19} " + " ".join(f"{'rho ' + p:>13}" for p in pols)
          + f" {'sign agr.':>9} " + " ".join(f"{'change ' + p:>13}" for p in pols) + f" {'ms/image':>9}")
    for name, s in summary["sources"].items():
        lo, hi = s["spearman_ci95"]
        print(f"{name:<{w}} {s['spearman']:>8.3f} {f'[{lo:.3f}, {hi:.3f}]':>19} "
              + " ".join(f"{s['spearman_per_policy'][p]:>13.3f}" for p in pols)
              + f" {s['sign_agreement']:>9.2f} " + " ".join(f"{s['mean_change'][p]:>+13.2f}" for p in pols)
              + f" {s['ms_per_image']:>9.1f}")
    for name, s in summary["sources"].items():
        if "minus_depth_regions_ci95" in s:
            lo, hi = s["minus_depth_regions_ci95"]
            d = s["spearman"] - summary["sources"]["depth_regions"]["spearman"]
            print(f"{name} - depth_regions: rho {d:+.3f} [{lo:+.3f}, {hi:+.3f}] (paired scene bootstrap)")
    print(f"render {summary['render_ms_per_image']:.1f} ms per image (every size); {summary['blowups']} blown-up "
          f"episodes left out; wrote {out.with_suffix('.json')} and a PNG per source")


if __name__ == "__main__":
    main()
