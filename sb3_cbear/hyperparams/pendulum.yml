# Pendulum-v1: offline hyperparameters, rl-zoo style: one key per algorithm, each a mapping of constructor keyword
# arguments (sb3_cbear.CBEAR / BEAR / HybridBEAR). `sb3-cbear train --env Pendulum-v1` reads this file; `--hyperparams
# FILE` replaces it, `-params key:value` overrides single values.
#
# Only what differs from the constructors' defaults is written here. The defaults are the papers' values
# (Classification-BEAR §5.1, uniform across environments: Adam 3e-4, batch 256, clipping 1.0 for Q / classifier and
# 0.5 for the policy, Eq. 5's tau 0.5, label smoothing 0.1, lambda 1.0, beta 0.01, target update 0.005, gamma 0.99;
# Hybrid lambda1 0.8, lambda2 0.5. BEAR: Kumar et al.'s code, docs/bear-reference.md), except where the class
# docstrings and README say the package departs from them (CBEAR's default objective).

cbear: {}

bear:
  warmup_steps: 1000  # deviation: rlkit/d3rlpy's 40K warm-up (4% of their 1M-step runs) would be the
                      # whole of `sb3-cbear train`'s 5K default budget on this small task; 1K is 20%
                      # of that budget and 2% of a 50K run

hybrid: {}
