"""A stopping rule for a training run: choose its epoch on validation scenes, then report it on others.

A run's last epoch need not be its best (bench/RESULTS.md, session 12: a fine-tuning stage revealed +0.898
objects at epoch 18 and +0.531 at 27), and choosing the best epoch by its score on the report's own scenes
overstates it. This plays each candidate epoch's policy (`logdir/policy` keeps every epoch) on held-out scenes
drawn from a validation key, with experiments/objects_revealed.py, and chooses the epoch with the most objects
revealed (on a tie, the earliest). Report the chosen epoch with objects_revealed.py --epoch E and another
--scene-key: those scenes played no part in the choice.

    python experiments/select_epoch.py --checkpoint runs/tune --scene-key 20261215 --out OUT   # every kept epoch
    python experiments/select_epoch.py --checkpoint runs/a:16-18 runs/b:25-27 --scene-key 20261215 --out OUT

Each candidate's evaluation goes into OUT/<run>-epoch<E>/ (objects_revealed's files), and one that is already
there, played on the same scenes, is read back rather than played again: a stopped selection goes on where it
stopped. OUT gets select_epoch.csv, .md, .png and card.json, and the chosen epoch is the last line printed.
"""
from __future__ import annotations

import json
import os
import sys

import common
import objects_revealed as rev
from mjx_declutter import checkpoint, cli

PROG = "experiments/select_epoch.py"


def candidates(spec: str) -> tuple[str, list[int]]:
    """'DIR' (every epoch it keeps) or 'DIR:16-18,25' -> (DIR, epochs); ValueError naming the problem."""
    logdir, _, epochs = spec.partition(":") if not os.path.isdir(spec) else (spec, "", "")
    if not os.path.isdir(logdir):
        raise ValueError(f"--checkpoint {logdir}: no such directory")
    kept = sorted(set(checkpoint.saved_epochs(logdir)) | set(checkpoint.saved_epochs(logdir, checkpoint.POLICY)))
    if not epochs:
        if not kept:
            raise ValueError(f"--checkpoint {logdir} holds no checkpoint (--checkpoint takes a train run's logdir)")
        return logdir, kept
    out = []
    for part in epochs.split(","):
        try:
            a, _, b = part.partition("-")
            out += range(int(a), int(b or a) + 1)
        except ValueError:
            raise ValueError(f"--checkpoint {spec}: epochs must read like 16-18,25, got {epochs!r}") from None
    missing = sorted(set(out) - set(kept))
    if missing:
        raise ValueError(f"--checkpoint {spec}: {logdir} keeps no epoch {', '.join(map(str, missing))}")
    return logdir, sorted(set(out))


def parser():
    p = cli.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", nargs="+", required=True, metavar="DIR[:EPOCHS]",
                   help="train logdirs, each with the epochs to consider (default every kept epoch)")
    p.add_argument("--scene-key", type=rev.scene_key, required=True,
                   help="root of the validation scenes; report the chosen epoch on another")
    p.add_argument("--scenes", type=cli.at_least(2), default=128,
                   help="validation scenes per candidate, at least 2 for a confidence interval")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--quick", action="store_true", help="toy size on CPU (smoke test)")
    return p


def played(folder: str, epoch: int, scenes: int, key: int, quick: bool) -> bool:
    """Whether objects_revealed already left its evaluation of this epoch on these scenes in ``folder``."""
    try:
        with open(os.path.join(folder, "card.json")) as f:
            card = json.load(f)
    except (OSError, ValueError):
        return False
    seen = tuple(card.get(k) for k in ("checkpoint_epoch", "scenes", "held_out_key", "quick"))
    return seen == (epoch, scenes, key, quick) \
        and "trained" in card.get("table", {})


def main(argv=None):
    a = parser().parse_args(argv)
    try:
        if a.scene_key == rev.HELD_OUT_KEY:
            raise ValueError(f"--scene-key {a.scene_key:#x} is objects_revealed's default report scenes; choose the "
                             "epoch on another key")
        runs = [candidates(s) for s in a.checkpoint]
        cli.check_writable(a.out, "--out", folder=True)
    except ValueError as e:
        cli.fail(PROG, e)
    rows = []
    for logdir, epochs in runs:
        name = os.path.basename(os.path.normpath(logdir))
        for epoch in epochs:
            folder = os.path.join(a.out, f"{name}-epoch{epoch}")
            if played(folder, epoch, a.scenes, a.scene_key, a.quick):
                print(f"{PROG}: {name} epoch {epoch}: read back from {folder}", file=sys.stderr, flush=True)
            else:
                print(f"{PROG}: {name} epoch {epoch}: playing {a.scenes} scenes", file=sys.stderr, flush=True)
                rev.main(["--checkpoint", logdir, "--epoch", str(epoch), "--policies", "trained", "--scenes",
                          str(a.scenes), "--scene-key", str(a.scene_key), "--out", folder]
                         + (["--quick"] if a.quick else []))
            with open(os.path.join(folder, "card.json")) as f:
                t = json.load(f)["table"]["trained"]
            rows.append({"run": name, "logdir": logdir, "epoch": epoch, "revealed": t["revealed"][0],
                         "ci_low": t["revealed"][1], "ci_high": t["revealed"][2],
                         "contour_gain": t["contour_gain"][0], "off_table_rate": t["off_table_rate"]})
    best = max(rows, key=lambda r: (r["revealed"], -r["epoch"]))  # the most revealed; on a tie the earliest
    report(a, rows, best)
    print(f"{PROG}: chosen: {best['logdir']} epoch {best['epoch']} (revealed {best['revealed']:+.3f} on "
          f"{a.scenes} validation scenes, key {a.scene_key})")
    return best


def report(a, rows, best):
    os.makedirs(a.out, exist_ok=True)
    common.write_csv(os.path.join(a.out, "select_epoch.csv"), rows)
    lines = [f"# Epoch selection: {a.scenes} validation `multi` scenes, scene key {a.scene_key}", "",
             "Revealed = ground-truth visible objects at episode end minus at start; mean [95% bootstrap CI]. "
             "Chosen: the most revealed (on a tie, the earliest epoch).", "",
             "| run | epoch | revealed | contour gain | off the table |", "|---|---|---|---|---|"]
    for r in rows:
        mark = " **chosen**" if r is best else ""
        lines.append(f"| {r['run']} | {r['epoch']}{mark} | {r['revealed']:+.3f} [{r['ci_low']:+.3f}, "
                     f"{r['ci_high']:+.3f}] | {r['contour_gain']:+.3f} | {r['off_table_rate']:.2f} |")
    card = {**common.card(), "quick": a.quick, "scenes": a.scenes, "held_out_key": a.scene_key,
            "candidates": [{k: r[k] for k in ("logdir", "epoch", "revealed")} for r in rows],
            "chosen": {"logdir": best["logdir"], "epoch": best["epoch"]}}
    lines += ["", f"Card: {card['device']} ({card['platform']}), jax {card['jax']}, {card['date']}."]
    with open(os.path.join(a.out, "select_epoch.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(os.path.join(a.out, "card.json"), "w") as f:
        json.dump(card, f, indent=1)
    plot(os.path.join(a.out, "select_epoch.png"), rows, best, a.scenes)
    print("\n".join(lines))


def plot(path, rows, best, scenes):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    for i, run in enumerate(dict.fromkeys(r["run"] for r in rows)):
        rs = [r for r in rows if r["run"] == run]
        x = [r["epoch"] for r in rs]
        mu = [r["revealed"] for r in rs]
        ax.errorbar(x, mu, yerr=[[m - r["ci_low"] for m, r in zip(mu, rs)], [r["ci_high"] - m for m, r in
                                                                               zip(mu, rs)]],
                    fmt="o-", capsize=3, color=f"C{i}", label=run)
    ax.plot([best["epoch"]], [best["revealed"]], "k*", ms=14, label="chosen")
    ax.axhline(0, color="k", lw=0.8)
    ax.set(xlabel="epoch", ylabel="objects revealed (end - start)",
           title=f"{scenes} validation scenes per epoch, 95% CI")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
