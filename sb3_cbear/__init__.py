"""sb3-cbear: Classification-BEAR, BEAR and HybridBEAR offline RL for Stable-Baselines3."""

from sb3_cbear.bear import BEAR
from sb3_cbear.cbear import CBEAR
from sb3_cbear.common.evaluation import evaluate_policy, normalized_score
from sb3_cbear.common.offline_algorithm import DivergenceError, OfflineAlgorithm
from sb3_cbear.data import DatasetError, OfflineDataset, load_dataset
from sb3_cbear.hybrid import HybridBEAR

__version__ = "0.1.0"

__all__ = [
    "BEAR",
    "CBEAR",
    "DatasetError",
    "DivergenceError",
    "HybridBEAR",
    "OfflineAlgorithm",
    "OfflineDataset",
    "evaluate_policy",
    "load_dataset",
    "normalized_score",
    "__version__",
]
