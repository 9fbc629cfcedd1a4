# Search spaces of `sb3-cbear train --optimize` (Optuna), one key per algorithm, each a mapping of constructor
# keyword arguments (sb3_cbear.CBEAR / BEAR / HybridBEAR) to a distribution. A trial trains with the env's
# hyperparameter file (and -params) and these keys replaced by the sampled values; the best trial's full set is
# written as a YAML that `train --hyperparams FILE` reads. `--search-space FILE` replaces this file (same layout).
#
# A distribution is one of
#   {type: float, low: L, high: H, log: true|false}        trial.suggest_float (log: sampled on a log scale)
#   {type: int, low: L, high: H, step: S, log: true|false}  trial.suggest_int
#   {type: categorical, choices: [a, b, ...]}               trial.suggest_categorical (scalars only)
# and an int or float distribution with `scale: n_timesteps` reads low and high as fractions of the trial's
# gradient-step budget (-n): BEAR's warm-up cannot be ranged in absolute steps for every budget.
#
# Not a file of the papers: ranges around the values of Classification-BEAR §5.1 (lambda 1.0, beta 0.01, tau 0.5,
# label smoothing 0.1, Adam 3e-4) and of BEAR (epsilon 0.05, sigma 20, rlkit's warm-up of 4% of the run).

cbear:
  quality_weight: {type: float, low: 0.0, high: 2.0}  # lambda: weight of the classifier's quality term
  entropy_weight: {type: float, low: 1.0e-4, high: 0.1, log: true}  # beta
  classifier_temperature: {type: float, low: 0.1, high: 2.0, log: true}  # tau of Eq. 5
  label_smoothing: {type: float, low: 0.0, high: 0.3}  # alpha of Eq. 6
  learning_rate: {type: float, low: 3.0e-5, high: 1.0e-3, log: true}  # critics and classifier
  actor_learning_rate: {type: float, low: 3.0e-5, high: 1.0e-3, log: true}
  q_weight: {type: float, low: 0.0, high: 2.5}  # TD3+BC-style -Q term (0: off)

bear:
  mmd_threshold: {type: float, low: 0.01, high: 0.3, log: true}  # epsilon of MMD <= epsilon
  mmd_sigma: {type: float, low: 1.0, high: 50.0, log: true}  # kernel bandwidth
  warmup_steps: {type: int, low: 0.0, high: 0.4, scale: n_timesteps}  # actor on MMD only, as a share of -n
  learning_rate: {type: float, low: 3.0e-5, high: 1.0e-3, log: true}
  actor_learning_rate: {type: float, low: 1.0e-5, high: 1.0e-3, log: true}

hybrid:
  quality_weight: {type: float, low: 0.0, high: 2.0}  # lambda1
  mmd_weight: {type: float, low: 0.0, high: 2.0}  # lambda2
  entropy_weight: {type: float, low: 1.0e-4, high: 0.1, log: true}
  classifier_temperature: {type: float, low: 0.1, high: 2.0, log: true}
  label_smoothing: {type: float, low: 0.0, high: 0.3}
  mmd_sigma: {type: float, low: 1.0, high: 50.0, log: true}
  learning_rate: {type: float, low: 3.0e-5, high: 1.0e-3, log: true}
