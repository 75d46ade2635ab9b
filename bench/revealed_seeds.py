"""One recipe's seeds on the same held-out scenes: objects revealed and the paired gaps, as a mean over seeds.

Each FOLDER is experiments/objects_revealed.py's output for one seed's trained policy, played with the same
--baselines (so every folder holds the same random, sweep and no-op rows). Per seed the table gives the trained
policy's mean revealed and its mean paired gap to each baseline on those scenes; over seeds, the mean and the
95% confidence interval of the mean (Student's t over seeds, experiments/common.ci95). The scene-bootstrap
intervals of each folder's own table say how well one seed is measured; this one says how much the recipe
varies from seed to seed. The folders must have played the same scenes (card.json) from the same starts.

    python bench/revealed_seeds.py docs/results/objects_revealed/gpu_rays_clone9_5seeds/seeds \\
        docs/results/objects_revealed/gpu_rays_clone9_5seeds/seed*
"""
from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import common  # noqa: E402
import objects_revealed as rev  # noqa: E402
from mjx_declutter import cli  # noqa: E402

PROG = "bench/revealed_seeds.py"


def read(folder: str) -> tuple[dict, dict]:
    """A folder's card and its policies' per-scene columns; ValueError names what is missing."""
    try:
        card = json.loads(Path(folder, "card.json").read_text())
        with open(Path(folder, "objects_revealed.csv")) as f:
            rows = list(csv.DictReader(f))
    except (OSError, ValueError) as e:
        raise ValueError(f"{folder}: cannot read its card.json and objects_revealed.csv ({e})") from None
    names = list(dict.fromkeys(r["policy"] for r in rows))
    if "trained" not in names or len(names) < 2:
        raise ValueError(f"{folder}: needs the trained policy and a baseline, has {names}")
    return card, {n: rev.read_policy(rows, n) for n in names}


def summarise(folders: list[str]) -> dict:
    """Per seed and over seeds: the trained policy's mean revealed and its paired gap to each baseline that
    every folder played. ValueError where the folders played other scenes or other baselines."""
    parts = [read(f) for f in folders]
    card0, res0 = parts[0]
    baselines = [n for n in res0 if n != "trained" and all(n in r for _, r in parts)]
    for f, (card, res) in zip(folders[1:], parts[1:]):
        for k in rev.SCENES_CARD:
            if card.get(k) != card0.get(k):
                raise ValueError(f"{f} played other scenes: its {k} is {card.get(k)}, {folders[0]}'s {card0.get(k)}")
        for n in ["trained", *baselines]:
            if not np.array_equal(res[n]["visible_start"], res0["trained"]["visible_start"]):
                raise ValueError(f"{f}: its {n} started from other visible counts than {folders[0]}'s trained")
        for n in baselines:
            if not np.array_equal(res[n]["visible_end"], res0[n]["visible_end"]):
                raise ValueError(f"{f}: its {n} baseline differs from {folders[0]}'s: play both with one --baselines")
    revealed = lambda r: (r["visible_end"] - r["visible_start"]).astype(float)
    per_seed = {"trained": [revealed(r["trained"]).mean() for _, r in parts]}
    for n in baselines:
        per_seed[f"trained - {n}"] = [(revealed(r["trained"]) - revealed(r[n])).mean() for _, r in parts]
    over = {k: {"mean": float(np.mean(v)), "ci95": float(common.ci95(v)), "min": float(np.min(v)),
                "max": float(np.max(v))} for k, v in per_seed.items()}
    return {"folders": folders, "seeds": [c.get("checkpoint") for c, _ in parts],
            "scenes": {k: card0.get(k) for k in rev.SCENES_CARD},
            "baselines": {n: float(revealed(res0[n]).mean()) for n in baselines},
            "per_seed": {k: [float(x) for x in v] for k, v in per_seed.items()}, "over_seeds": over}


def table(s: dict) -> str:
    cols = list(s["per_seed"])
    lines = [f"# Objects revealed over {len(s['folders'])} seeds: {s['scenes']['scenes']} held-out "
             f"`{s['scenes']['preset']}` scenes (key {s['scenes']['held_out_key']})", "",
             "Per seed: the mean over scenes. Over seeds: mean [95% CI, Student's t over seeds].", "",
             "| seed | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for i, f in enumerate(s["folders"]):
        lines.append(f"| {Path(f).name} | " + " | ".join(f"{s['per_seed'][c][i]:+.3f}" for c in cols) + " |")
    o = s["over_seeds"]
    lines.append("| **mean** | " + " | ".join(f"**{o[c]['mean']:+.3f}** [{o[c]['mean'] - o[c]['ci95']:+.3f}, "
                                              f"{o[c]['mean'] + o[c]['ci95']:+.3f}]" for c in cols) + " |")
    lines += ["", "Baselines on these scenes: " + ", ".join(f"{n} {v:+.3f}" for n, v in s["baselines"].items())
              + "."]
    return "\n".join(lines) + "\n"


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 3:
        sys.exit(f"{PROG}: error: usage: {PROG} OUT FOLDER FOLDER [FOLDER ...] (at least two seeds)")
    out, folders = argv[0], argv[1:]
    try:
        cli.check_writable(out + ".md", "OUT")
        s = summarise(folders)
    except ValueError as e:
        cli.fail(PROG, e)
    text = table(s)
    Path(out + ".md").write_text(text)
    Path(out + ".json").write_text(json.dumps(s, indent=1))
    print(text + f"wrote {out}.md and {out}.json")


if __name__ == "__main__":
    main()
