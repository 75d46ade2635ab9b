"""Ground truth for the thesis's question: does the learned policy make hidden objects visible?

Metric: ground-truth visible objects (segmentation render, render.py; arm hidden) at episode end minus at
episode start, on held-out `multi` scenes (keys from HELD_OUT_KEY; train runs draw theirs from
PRNGKey(--seed), seeds 0-2 in experiments/, so no scene is shared). Four policies play the same scenes: the
trained declutter policy (--checkpoint), a uniformly random policy, a scripted sweep across the table
(rollout.sweep_policy) and no-op. Reports a table with 95% bootstrap confidence intervals, the paired
differences against the trained policy, and a plot.

    python experiments/objects_revealed.py --quick --checkpoint DIR   # toy: 4 scenes, 4 steps, 60x80, CPU
    python experiments/objects_revealed.py --checkpoint runs/declutter-multi-seed0   # 128 scenes x 50 steps
                                                                      # -> docs/results/objects_revealed
    python experiments/objects_revealed.py --pretrained declutter-camera   # a shipped policy -> objects_revealed-NAME

Without --checkpoint only the three baselines run. The aim (issue 5): trained >= 2x random, and > sweep; each
part counts as met only where its paired 95% CI (trained - 2 x random, trained - sweep) lies above 0.
--baselines DIR reuses the random/sweep/noop rows of an earlier run's folder instead of playing them again; that
run must have played the same scenes (scenes, scene key, preset, episode length, render size and registered
objects). --scene-key K draws another set of held-out scenes from root K, independent of the default one: a
replication of a result on scenes nobody has looked at yet.

A policy trained on measured counts (perception on, no --ray-count: HED contours, or a camera-only count such as
depth_regions) began each measured training episode with that count in its observation. Its held-out episodes
begin the same way: the start is measured with the run's count source and written with set_contours before the
first step (checkpoint.measured_count; card.json's trained_start_count). The baselines read no count.
"""
from __future__ import annotations

import csv
import json
import os
import sys
import time

import common
from mjx_declutter import checkpoint, cli, config, pretrained, rollout
from mjx_declutter.ddpg_her import make_policy

PROG = "experiments/objects_revealed.py"
HELD_OUT_KEY = 0x5EED_0B5  # root of the evaluation scenes; never a training --seed
POLICIES = ("trained", "random", "sweep", "noop")
SCENES_CARD = ("scenes", "scene_batches", "preset", "episode_length", "render", "held_out_key")  # scenes_card
COLUMNS = ("visible_start", "visible_end", "contours_start", "contours_end", "blowup", "off_table")  # per scene


def _integer(text: str) -> int:
    """argparse type: an integer in any base Python reads (0x5EED0B5, 99)."""
    return int(text, 0)


_integer.__name__ = "int"
scene_key = cli.at_least(0, _integer)  # argparse type of --scene-key: a PRNG seed, so not negative


def parser():
    p = cli.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", metavar="DIR", help="logdir of the trained declutter run")
    p.add_argument("--epoch", type=cli.at_least(1), default=None, help="the checkpoint's epoch (default: the newest)")
    pretrained.add_flag(p)
    p.add_argument("--quick", action="store_true", help="toy size on CPU (smoke test)")
    p.add_argument("--out", default=None, help="output folder (default docs/results/objects_revealed; with "
                                               "--pretrained NAME, objects_revealed-NAME)")
    p.add_argument("--scenes", type=cli.at_least(2), default=None,
                   help="held-out scenes, at least 2 for a confidence interval (default 128, quick 4)")
    p.add_argument("--policies", nargs="+", choices=POLICIES, default=POLICIES,
                   help="policies to compare (trained needs --checkpoint)")
    p.add_argument("--batch", type=cli.at_least(1), default=128, help="scenes rolled out at once (vmapped)")
    p.add_argument("--scene-key", type=scene_key, default=HELD_OUT_KEY,
                   help=f"root key of the held-out scenes (default {HELD_OUT_KEY:#x}); another draws other scenes")
    p.add_argument("--baselines", metavar="DIR", help="reuse the baseline rows of an earlier run's folder "
                                                       "(same scenes) instead of playing them again")
    p.add_argument("--preset", default="multi", choices=config.PRESETS, help="EnvConfig preset of the scenes")
    p.add_argument("--episode-length", type=cli.at_least(1), default=None,
                   help="steps per episode (default: the preset's, quick 4)")
    p.add_argument("--render-height", type=cli.at_least(8), default=None, help="render rows (default 240, quick 60)")
    p.add_argument("--render-width", type=cli.at_least(8), default=None,
                   help="render columns (default 320, quick 80)")
    return p


# EnvConfig fields that shape the policy's observation and goal: taken from the checkpoint's run.
# What the trained policy saw in training, so the evaluation env gives it the same observation: ray_count feeds
# the contour entry of the observation at every step (0 would be a count it never saw), obs_time adds an entry.
POLICY_VIEW = ("obs_goal", "goal_side", "n_registered", "n_registered_occluded", "reward", "near_threshold",
               "ray_count", "obs_time")
SCENE_FIELDS = ("n_registered", "n_registered_occluded")  # the POLICY_VIEW fields that also shape the scenes


def bootstrap_ci(x, n_boot: int = 10000, seed: int = 0):
    """Mean and 95% percentile-bootstrap interval of the mean."""
    import numpy as np
    x = np.asarray(x, float)
    idx = np.random.default_rng(seed).integers(0, len(x), (n_boot, len(x)))
    means = x[idx].mean(1)
    return float(x.mean()), float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def _blowup_and_off(states):
    """What evaluate() keeps of every step: each env's blowup flag and the objects it parked off the table."""
    return states.info["blowup"], states.metrics["off_table"]


def evaluate(env, act, perception, n: int, batch: int, scene_key: int = HELD_OUT_KEY, starts: dict | None = None,
             start_count: str | None = None):
    """Per scene: visible objects and contour counts at start and end, whether the episode blew up and how
    many objects left the table (the env parks them out of view; docs/design.md). ``starts`` keeps each batch's
    start measurement for the next policy's call: the scenes' keys, and so their start, are the same.
    ``start_count`` (a count source: checkpoint.measured_count) writes that count of the start into the states
    before the first step, as the policy's measured training episodes began."""
    import jax
    import numpy as np
    keys = jax.random.split(jax.random.PRNGKey(scene_key), (n + batch - 1) // batch)
    out = {k: [] for k in COLUMNS}
    seen = {}  # the seed's measurement of the start: its render is the table's start too

    def seed(s):
        seen["start"] = perception.measure(s, count_source=start_count)
        return seen["start"].source(start_count)

    for i, key in enumerate(keys):
        m = min(batch, n - i * batch)
        start, end, (blown, off) = rollout.rollout(env, act, key, m, record=_blowup_and_off,
                                                   start_count=seed if start_count else None)
        blown, off = np.asarray(blown).any(0), np.asarray(off).sum(0)
        a = starts.get(i) if starts is not None else None
        if a is None:
            a = seen.pop("start", None) or perception.measure(start)
            if starts is not None:
                starts[i] = a
        b = perception.measure(end)
        out["visible_start"] += a.visible.tolist()
        out["visible_end"] += b.visible.tolist()
        out["contours_start"] += a.counts.tolist()
        out["contours_end"] += b.counts.tolist()
        out["blowup"] += blown.tolist()
        out["off_table"] += off.tolist()
    return {k: np.asarray(v) for k, v in out.items()}


def scenes_card(n: int, batch: int, preset: str, env, size, scene_key: int = HELD_OUT_KEY) -> dict:
    """The card.json fields that name the scenes played: report() writes them, --baselines checks them. The
    scenes' keys are split per batch (evaluate), so the number of batches names them too."""
    return dict(zip(SCENES_CARD, (n, -(-n // batch), preset, env.episode_length, list(size), scene_key)))


def read_policy(rows: list[dict], name: str) -> dict:
    """One policy's per-scene columns from objects_revealed.csv rows, in scene order, as evaluate() returns them."""
    import numpy as np
    rs = sorted((r for r in rows if r["policy"] == name), key=lambda r: int(r["scene"]))
    return {k: np.array([r[k] == "True" if k == "blowup" else int(r[k]) for r in rs]) for k in COLUMNS}


def load_baselines(folder: str, want: dict, scene_view: dict) -> dict:
    """The baseline policies' per-scene results in an earlier output folder, as evaluate() returns them;
    ValueError unless that run played the scenes described by ``want`` (card.json fields)."""
    try:
        with open(os.path.join(folder, "card.json")) as f:
            card = json.load(f)
        with open(os.path.join(folder, "objects_revealed.csv")) as f:
            rows = list(csv.DictReader(f))
    except (OSError, ValueError) as e:
        raise ValueError(f"--baselines {folder}: cannot read its card.json and objects_revealed.csv ({e})") from None
    seen = {**{k: card.get(k) for k in want}, **{k: card.get("policy_view", {}).get(k) for k in scene_view}}
    if seen["scene_batches"] is None:  # cards before the field: every run used the default --batch, = --scenes
        seen["scene_batches"] = 1
    for k, v in {**want, **scene_view}.items():
        if seen[k] != v:
            raise ValueError(f"--baselines {folder} played other scenes: its {k} is {seen[k]}, this run's {v}")
    out = {}
    for name in POLICIES[1:]:
        got = read_policy(rows, name)
        if len(got["blowup"]) == want["scenes"]:
            out[name] = got
    if not out:
        raise ValueError(f"--baselines {folder} holds no baseline policy of {want['scenes']} scenes")
    return out


def main(argv=None):
    p = parser()
    a = p.parse_args(argv)
    from mjx_declutter import hed_flax
    from mjx_declutter.env import DeclutterEnv
    from mjx_declutter.perception import Perception, PerceptionConfig
    pick = cli.sizer(a.quick)
    n, h, w = pick(a.scenes, 4, 128), pick(a.render_height, 60, 240), pick(a.render_width, 80, 320)
    # a shipped policy's figures are the package's (its card): its new ones go to the working directory
    out = a.out or (f"objects_revealed-{a.pretrained}" if a.pretrained else os.path.join("docs", "results",
                                                                                         "objects_revealed"))
    try:
        pretrained.checkpoint_of(a)
        for flag, folder in (("--checkpoint", a.checkpoint), ("--baselines", a.baselines)):
            if folder and not os.path.isdir(folder):
                raise ValueError(f"{flag} {folder}: no such directory")
        if "trained" in a.policies and a.policies != POLICIES and not a.checkpoint:
            raise ValueError("--policies trained needs --checkpoint DIR")
        cli.check_writable(out, "--out", folder=True)
        length = {"episode_length": pick(a.episode_length, 4, None)} if a.quick or a.episode_length else {}
        a.start_count = None
        if a.checkpoint:  # the scenes are the preset's; what the policy sees follows the run it was trained in
            trained_env, train_cfg, ts, a.epoch = checkpoint.load_checkpoint(a.checkpoint, a.epoch)  # the card names it
            a.start_count = checkpoint.measured_count(a.checkpoint, a.epoch)
            length.update({k: getattr(trained_env.cfg, k) for k in POLICY_VIEW})
        env = DeclutterEnv(config.preset(a.preset, **length), num_envs=min(a.batch, n))
        # The baselines never read the count, and ray-casting it every step is most of a CPU rollout's time: they
        # play the same scenes and physics without it (test_baselines_play_the_same_episodes_without_ray_counts).
        blind = (DeclutterEnv(config.preset(a.preset, **{**length, "ray_count": 0}), num_envs=env.num_envs)
                 if env.cfg.ray_count else env)
        policies = {"random": (blind, rollout.random_policy(blind)), "sweep": (blind, rollout.sweep_policy(blind)),
                    "noop": (blind, rollout.noop_policy(blind))}
        if a.checkpoint:
            if (trained_env.obs_size, trained_env.goal_size) != (env.obs_size, env.goal_size):
                raise ValueError(f"the checkpoint's policy takes obs/goal sizes {trained_env.obs_size}/"
                                 f"{trained_env.goal_size}, the {a.preset} scenes give {env.obs_size}/{env.goal_size}")
            policies = {"trained": (env, make_policy(env, train_cfg).mean(ts)), **policies}
        policies = {k: v for k, v in policies.items() if k in a.policies}
        results = {}
        if a.baselines:
            loaded = load_baselines(a.baselines, scenes_card(n, a.batch, a.preset, env, (h, w), a.scene_key),
                                    {k: getattr(env.cfg, k) for k in SCENE_FIELDS})
            results = {k: v for k, v in loaded.items() if k in a.policies}
            policies = {k: v for k, v in policies.items() if k not in results}
        perception = Perception(env, PerceptionConfig(render_height=h, render_width=w)) if policies else None
    except (ValueError, hed_flax.WeightsError) as e:
        cli.fail(PROG, e)
    starts = {}  # every policy starts from the same scenes: each batch's start is measured once
    try:
        for i, (name, (penv, act)) in enumerate(policies.items(), 1):
            t0 = time.perf_counter()
            results[name] = evaluate(penv, act, perception, n, min(a.batch, n), a.scene_key, starts,
                                     a.start_count if name == "trained" else None)
            r = results[name]
            print(f"{PROG}: {name}: revealed {(r['visible_end'] - r['visible_start']).mean():+.3f} "
                  f"(start {r['visible_start'].mean():.2f}), blowups {r['blowup'].mean():.2f}, "
                  f"off the table {(r['off_table'] > 0).mean():.2f}; {time.perf_counter() - t0:.0f} s with its compile",
                  file=sys.stderr, flush=True)
            # the table so far, after every policy: a run cut short (a device call's timeout) keeps what it played;
            # the last one is the whole table, printed
            report(out, ordered(results), a, n, (h, w), env, quiet=i < len(policies))
    finally:
        if perception is not None:
            perception.close()
    if not policies:  # every policy came from --baselines
        report(out, ordered(results), a, n, (h, w), env)


def ordered(results: dict) -> dict:
    """The table's order of POLICIES, for the policies played or loaded."""
    return {k: results[k] for k in POLICIES if k in results}


def report(out, results, a, n, size, env, quiet: bool = False):
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "objects_revealed.csv"), "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["policy", "scene", "visible_start", "visible_end", "revealed", "contours_start",
                     "contours_end", "blowup", "off_table"])
        for name, r in results.items():
            for i in range(n):
                wr.writerow([name, i, int(r["visible_start"][i]), int(r["visible_end"][i]),
                             int(r["visible_end"][i] - r["visible_start"][i]), int(r["contours_start"][i]),
                             int(r["contours_end"][i]), bool(r["blowup"][i]), int(r["off_table"][i])])
    rev = {k: r["visible_end"] - r["visible_start"] for k, r in results.items()}
    table = {k: {"revealed": bootstrap_ci(v),
                 "contour_gain": bootstrap_ci(results[k]["contours_end"] - results[k]["contours_start"]),
                 "visible_start": float(results[k]["visible_start"].mean()),
                 "blowup_rate": float(results[k]["blowup"].mean()),
                 "off_table_rate": float((results[k]["off_table"] > 0).mean()),
                 "off_table_objects": float(results[k]["off_table"].mean())} for k, v in rev.items()}
    paired = {}
    if "trained" in rev:
        for k in rev:
            if k != "trained":
                paired[f"trained - {k}"] = bootstrap_ci(rev["trained"] - rev[k])
    verdict = None
    if {"trained", "random", "sweep"} <= set(rev):
        # Met only where the paired 95% CI lies above 0: a ratio of two means near 0 says nothing by itself.
        r = rev["random"].mean()
        over_2x = bootstrap_ci(rev["trained"] - 2 * rev["random"])
        over_sweep = paired["trained - sweep"]
        verdict = {"trained_over_random": float(rev["trained"].mean() / r) if r > 0 else None,
                   "trained_minus_2x_random": over_2x, "aim_2x_random": bool(over_2x[1] > 0),
                   "aim_beats_sweep": bool(over_sweep[1] > 0)}
    lines = [f"# Objects revealed: {n} held-out `{a.preset}` scenes, {env.episode_length} steps, "
             f"{size[0]}x{size[1]}", "",
             "Revealed = ground-truth visible objects (segmentation) at episode end minus at start; "
             "mean [95% bootstrap CI].", "",
             "Off the table: share of episodes where an object left the table (parked out of view), and "
             "objects per episode.", "",
             "| policy | revealed | contour gain | visible at start | blowup rate | off the table |",
             "|---|---|---|---|---|---|"]
    fmt = lambda c: f"{c[0]:+.3f} [{c[1]:+.3f}, {c[2]:+.3f}]"
    for k, v in table.items():
        lines.append(f"| {k} | {fmt(v['revealed'])} | {fmt(v['contour_gain'])} | {v['visible_start']:.2f} | "
                     f"{v['blowup_rate']:.2f} | {v['off_table_rate']:.2f} ({v['off_table_objects']:.2f}) |")
    if paired:
        lines += ["", "| paired difference (same scenes) | revealed |", "|---|---|"]
        lines += [f"| {k} | {fmt(c)} |" for k, c in paired.items()]
    if verdict:
        met = lambda ok: "met" if ok else "missed"
        lines += ["", "Aim, met where the paired 95% CI lies above 0: trained >= 2x random, "
                      f"trained - 2 x random {fmt(verdict['trained_minus_2x_random'])}: "
                      f"**{met(verdict['aim_2x_random'])}**; beats the sweep, trained - sweep "
                      f"{fmt(over_sweep)}: **{met(verdict['aim_beats_sweep'])}**."]
    card = {**common.card(), "quick": a.quick, **scenes_card(n, a.batch, a.preset, env, size, a.scene_key),
            "checkpoint": a.checkpoint, "checkpoint_epoch": a.epoch, "pretrained": a.pretrained,
            "baselines_from": a.baselines,
            "trained_start_count": getattr(a, "start_count", None),
            "policy_view": {k: getattr(env.cfg, k) for k in POLICY_VIEW}}
    lines += ["", f"Card: {card['device']} ({card['platform']}), jax {card['jax']}, {card['date']}."]
    with open(os.path.join(out, "objects_revealed.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(os.path.join(out, "card.json"), "w") as f:
        json.dump({**card, "table": table, "paired": paired, "verdict": verdict}, f, indent=1)
    plot(os.path.join(out, "objects_revealed.png"), table, n, a.preset)
    if not quiet:
        print("\n".join(lines))


def plot(path, table, n, preset):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = list(table)
    mu = [table[k]["revealed"][0] for k in names]
    err = [[m - table[k]["revealed"][1] for k, m in zip(names, mu)],
           [table[k]["revealed"][2] - m for k, m in zip(names, mu)]]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.bar(names, mu, yerr=err, capsize=4, color=["C0", "C1", "C2", "C7"][:len(names)])
    ax.axhline(0, color="k", lw=0.8)
    ax.set(ylabel="objects revealed (end - start)", title=f"{n} held-out {preset} scenes, 95% CI")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
