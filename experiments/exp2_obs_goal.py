"""Experiment 2: the observation/goal structures 1-3 of thesis Table 7.2 on the `single` preset (§8.1.2).

The measured episodes are counted after every step (`--measure step`). With the default one count per episode,
previous and max are both the starting count on every stored transition, so structures 2 and 3 train on the
same goals bit for bit (session 14's CPU grid, docs/results/README.md).

    python experiments/exp2_obs_goal.py --quick
    python experiments/exp2_obs_goal.py                   # -> docs/results/exp2_obs_goal
"""
import common

VARIANTS = {f"structure{i}": ["--obs-goal", str(i)] for i in (1, 2, 3)}

if __name__ == "__main__":
    common.sweep("exp2_obs_goal", __doc__, "Observation/goal structures (Table 7.2), single",
                 ["--preset", "single", "--measure", "step"], VARIANTS)
