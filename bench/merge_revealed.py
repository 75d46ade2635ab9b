"""One objects-revealed table from folders that played the same scenes with different policies.

experiments/objects_revealed.py writes its CSV only at the end, so a device call cut short loses every policy it
played. Session 13 played the trained policy and the sweep in one call and random and no-op in the next, on the
same 512 scenes and card. This checks that the folders' cards name the same scenes, checkpoint and card, and
that every policy's start counts agree scene by scene. It then writes the joint table, paired CIs and verdict
with objects_revealed.report into OUT, under the parts' own card.

    python bench/merge_revealed.py OUT PART [PART ...]
"""
import argparse, csv, json, sys
sys.path.insert(0, "experiments")
import numpy as np
import objects_revealed as rev
from mjx_declutter import config
from mjx_declutter.env import DeclutterEnv
out, parts = sys.argv[1], sys.argv[2:]
cards = [json.load(open(f"{p}/card.json")) for p in parts]
keys = ("scenes", "scene_batches", "preset", "episode_length", "render", "held_out_key", "policy_view",
        "checkpoint", "checkpoint_epoch", "device", "jax")
for c in cards[1:]:
    for k in keys:
        if c[k] != cards[0][k]:
            sys.exit(f"bench/merge_revealed.py: error: the parts played other scenes: {k} {c[k]} != {cards[0][k]}")
results = {}
for p in parts:
    rows = list(csv.DictReader(open(f"{p}/objects_revealed.csv")))
    for name in dict.fromkeys(r["policy"] for r in rows):
        results[name] = rev.read_policy(rows, name)
assert all(np.array_equal(r["visible_start"], results["trained"]["visible_start"]) for r in results.values())
results = {k: results[k] for k in rev.POLICIES if k in results}
c = cards[0]
a = argparse.Namespace(preset=c["preset"], quick=False, batch=c["scenes"] // c["scene_batches"],
                       scene_key=c["held_out_key"], checkpoint=c["checkpoint"], epoch=c["checkpoint_epoch"],
                       baselines=None)
env = DeclutterEnv(config.preset(c["preset"], **c["policy_view"]))
# the parts' card, not this machine's
rev.common.card = lambda: {k: c[k] for k in ("device", "platform", "device_count", "jax", "date")}
rev.report(out, results, a, c["scenes"], tuple(c["render"]), env)
