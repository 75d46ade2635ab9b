"""Experiment 4: exploration noise: none vs Gaussian vs NoisyNet independent vs factorised (thesis Figures
8.9-8.10), `single`.

    python experiments/exp4_noise.py --quick
    python experiments/exp4_noise.py                      # -> docs/results/exp4_noise
"""
import common

VARIANTS = {n: ["--noise", n] for n in ("none", "gaussian", "noisy-independent", "noisy-factorised")}

if __name__ == "__main__":
    common.sweep("exp4_noise", __doc__, "Exploration noise (Figures 8.9-8.10), single", ["--preset", "single"],
                 VARIANTS)
