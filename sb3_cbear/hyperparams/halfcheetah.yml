# HalfCheetah-v5: offline hyperparameters, rl-zoo style: one key per algorithm, each a mapping of constructor keyword
# arguments (sb3_cbear.CBEAR / BEAR / HybridBEAR). `sb3-cbear train --env HalfCheetah-v5` reads this file; `--hyperparams
# FILE` replaces it, `-params key:value` overrides single values.
#
# Only what differs from the constructors' defaults is written here. The defaults are the papers' values
# (Classification-BEAR §5.1, uniform across environments: Adam 3e-4, batch 256, clipping 1.0 for Q / classifier and
# 0.5 for the policy, Eq. 5's tau 0.5, label smoothing 0.1, lambda 1.0, beta 0.01, target update 0.005, gamma 0.99;
# Hybrid lambda1 0.8, lambda2 0.5. BEAR: Kumar et al.'s code, docs/bear-reference.md), except where the class
# docstrings and README say the package departs from them (CBEAR's default objective).

# CBEAR on HalfCheetah: TD3+BC's actor and critic (Fujimoto & Gu 2021), with the classifier's weights on the cloning
# term (README "CBEAR's default objective"). Hopper and Walker2d keep the constructor's cloning with weight decay,
# which the TD3+BC forms lose to there (1200 s budget: the benchmark report).
cbear:
  backbone: td3              # TD3's critic and deterministic actor, as TD3+BC keeps them (its alpha 2.5 on the Q term,
                             # the cloning by squared error, no actor weight decay: the "td3" backbone's defaults)
  partners_in_batch: true    # the minibatch's second half is the first half's kNN partners: no second valuation of them
  actor_max_grad_norm: null  # TD3+BC clips neither the actor's gradient ...
  critic_max_grad_norm: null # ... nor the critic's
  learning_rate: 1.0e-3      # TD3's own rate (Fujimoto et al. 2018; TD3+BC took 3e-4): at the benchmark's 1200 s
                             # (33K steps) it climbs faster and ends higher (the benchmark report)

bear:
  mmd_kernel: gaussian  # not laplacian: the BEAR authors' advice for HalfCheetah (aviralkumar2907/BEAR#8)

hybrid:
  mmd_kernel: gaussian  # not laplacian: the BEAR authors' advice for HalfCheetah (aviralkumar2907/BEAR#8)
