"""Experiment 1: the reward functions exp1 ... exp6 of thesis Table 7.1 on the `single` preset (§8.1.1).

    python experiments/exp1_rewards.py --quick            # CPU smoke test
    python experiments/exp1_rewards.py                    # 6 rewards x 3 seeds x 100 epochs
                                                          # -> docs/results/exp1_rewards
"""
import common

VARIANTS = {f"exp{i}": ["--reward", f"exp{i}"] for i in range(1, 7)}

if __name__ == "__main__":
    common.sweep("exp1_rewards", __doc__, "Reward functions (Table 7.1), single", ["--preset", "single"], VARIANTS)
