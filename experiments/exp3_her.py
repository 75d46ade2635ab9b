"""Experiment 3: HER relabelling future vs episode vs random vs final (thesis Figures 8.7-8.8), `single`.

    python experiments/exp3_her.py --quick
    python experiments/exp3_her.py                        # -> docs/results/exp3_her
"""
import common

VARIANTS = {s: ["--her", s] for s in ("future", "episode", "random", "final")}

if __name__ == "__main__":
    common.sweep("exp3_her", __doc__, "HER strategies (Figures 8.7-8.8), single", ["--preset", "single"], VARIANTS)
