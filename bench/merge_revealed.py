"""One objects-revealed table from folders that played the same scenes with different policies.

A device call has room for a few policies on many scenes: session 13 played the trained policy and the sweep in
one call and random and no-op in the next, on the same 512 scenes and card. This checks that the folders' cards
name the same scenes, checkpoint and card, and that every policy's start counts agree scene by scene. It then
writes the joint table, paired CIs and verdict with objects_revealed.report into OUT, under the parts' own card.
(experiments/objects_revealed.py rewrites its table after every policy, so a call cut short leaves a part too.)

    python bench/merge_revealed.py OUT PART [PART ...]
"""
import argparse
import csv
import json
import sys
sys.path.insert(0, "experiments")
import numpy as np
import objects_revealed as rev
from mjx_declutter import cli, config
from mjx_declutter.env import DeclutterEnv

PROG = "bench/merge_revealed.py"
KEYS = rev.SCENES_CARD + ("policy_view", "checkpoint", "checkpoint_epoch", "device", "jax")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 2:
        sys.exit(f"{PROG}: error: usage: {PROG} OUT PART [PART ...]")
    out, parts = argv[0], argv[1:]
    try:
        cli.check_writable(out, "OUT", folder=True)
    except ValueError as e:
        cli.fail(PROG, e)
    try:
        cards = [json.load(open(f"{p}/card.json")) for p in parts]
        tables = [list(csv.DictReader(open(f"{p}/objects_revealed.csv"))) for p in parts]
    except (OSError, ValueError) as e:
        sys.exit(f"{PROG}: error: cannot read a part's card.json and objects_revealed.csv ({e})")
    for p, c in zip(parts[1:], cards[1:]):
        for k in KEYS:
            if c.get(k) != cards[0].get(k):
                sys.exit(f"{PROG}: error: {p} played other scenes: its {k} is {c.get(k)}, "
                         f"{parts[0]}'s {cards[0].get(k)}")
    results = {}
    for p, rows in zip(parts, tables):
        for name in dict.fromkeys(r["policy"] for r in rows):
            if name in results:
                sys.exit(f"{PROG}: error: policy {name} is in two parts; merge each policy once")
            results[name] = rev.read_policy(rows, name)
            first = next(iter(results.values()))
            if not np.array_equal(results[name]["visible_start"], first["visible_start"]):
                sys.exit(f"{PROG}: error: {p}'s {name} started from other visible counts than the first policy's")
    c = cards[0]
    a = argparse.Namespace(preset=c["preset"], quick=c.get("quick", False), batch=c["scenes"] // c["scene_batches"],
                           scene_key=c["held_out_key"], checkpoint=c["checkpoint"], epoch=c["checkpoint_epoch"],
                           baselines=None, pretrained=c.get("pretrained"), start_count=c.get("trained_start_count"))
    env = DeclutterEnv(config.preset(c["preset"], episode_length=c["episode_length"], **c["policy_view"]))
    card = rev.common.card
    rev.common.card = lambda: {k: c[k] for k in ("device", "platform", "device_count", "jax", "date")}  # the parts'
    try:
        rev.report(out, rev.ordered(results), a, c["scenes"], tuple(c["render"]), env)
    finally:
        rev.common.card = card


if __name__ == "__main__":
    main()
