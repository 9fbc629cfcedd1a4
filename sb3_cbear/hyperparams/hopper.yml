# Hopper-v5 — offline hyperparameters, rl-zoo style: one key per algorithm, each a mapping of
# constructor keyword arguments (sb3_cbear.CBEAR / BEAR / HybridBEAR). `sb3-cbear train --env Hopper-v5`
# reads this file; `--hyperparams FILE` replaces it.
#
# Values are the papers' defaults unless commented: Classification-BEAR §5.1 (uniform across all
# environments, chosen by grid search on Pendulum): Adam lr 3e-4, batch 256, gradient clipping 1.0 for
# Q / classifier and 0.5 for the policy, tau_Eq5 = 0.5, label smoothing 0.1, lambda = 1.0, beta = 0.01,
# target update 0.005, gamma 0.99, MLPs [256, 256] (Q, policy) and [256, 256, 128] (classifier); Hybrid
# weights lambda1 = 0.8, lambda2 = 0.5 (§5.1). BEAR (Kumar et al. 2019, authors' code): laplacian kernel,
# sigma 20, MMD threshold 0.05.

cbear:
  learning_rate: 3.0e-4
  batch_size: 256
  tau: 0.005
  gamma: 0.99
  critic_max_grad_norm: 1.0
  actor_max_grad_norm: 0.5
  classifier_temperature: 0.5
  label_smoothing: 0.1
  quality_weight: 1.0  # paper App. B.5: Hopper did best with lambda = 1.0
  entropy_weight: 0.01
  actor_objective: filtered_bc  # not the paper's Eq. 7: classifier-filtered cloning (issue 13; README "CBEAR's default objective")
  pairing: knn  # not the paper's epsilon-neighbors (§4.2.3): dataset-action pairs of the k nearest states (issue 13)
  max_neighbors: 10  # k of pairing=knn
  actor_weight_decay: 1.0  # not in the paper: AdamW decay of the cloning actor, against its long-run decay (issue 13)
  classifier_max_grad_norm: 1.0

bear:
  learning_rate: 3.0e-4
  batch_size: 256
  tau: 0.005
  gamma: 0.99
  mmd_kernel: laplacian  # the BEAR authors' advice for Hopper (aviralkumar2907/BEAR#8)
  mmd_sigma: 20.0
  mmd_threshold: 0.05
  n_mmd_samples: 10  # authors' code
  alpha_learning_rate: 1.0e-3  # Lagrange multiplier (authors)
  actor_learning_rate: 1.0e-4  # rlkit / d3rlpy
  warmup_steps: 40000  # rlkit / d3rlpy (actor on MMD only)

hybrid:
  learning_rate: 3.0e-4
  batch_size: 256
  tau: 0.005
  gamma: 0.99
  critic_max_grad_norm: 1.0
  actor_max_grad_norm: 0.5
  classifier_temperature: 0.5
  label_smoothing: 0.1
  quality_weight: 0.8  # lambda1 of the Hybrid baseline (§5.1)
  mmd_weight: 0.5  # lambda2 of the Hybrid baseline (§5.1)
  entropy_weight: 0.01
  mmd_kernel: laplacian  # the BEAR authors' advice for Hopper (aviralkumar2907/BEAR#8)
  mmd_sigma: 20.0
  n_mmd_samples: 10
  pairing: neighbor
  neighbor_epsilon: 0.01
