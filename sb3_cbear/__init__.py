"""sb3-cbear: Classification-BEAR, BEAR and HybridBEAR offline RL for Stable-Baselines3.

The public names are exported lazily (PEP 562): ``import sb3_cbear`` imports neither torch nor
Stable-Baselines3, so that ``sb3-cbear --help`` starts at once; ``from sb3_cbear import CBEAR`` and
``sb3_cbear.CBEAR`` import the defining module on first use.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# public name -> the module that defines it
_EXPORTS: dict[str, str] = {
    "BEAR": "sb3_cbear.bear",
    "CBEAR": "sb3_cbear.cbear",
    "DatasetError": "sb3_cbear.data",
    "DivergenceError": "sb3_cbear.common.offline_algorithm",
    "FQE": "sb3_cbear.ope",
    "FQEDivergenceError": "sb3_cbear.ope",
    "HybridBEAR": "sb3_cbear.hybrid",
    "OfflineAlgorithm": "sb3_cbear.common.offline_algorithm",
    "OfflineDataset": "sb3_cbear.data",
    "OffPolicyEvalCallback": "sb3_cbear.common.callbacks",
    "evaluate_policy": "sb3_cbear.common.evaluation",
    "load_dataset": "sb3_cbear.data",
    "normalized_score": "sb3_cbear.common.evaluation",
    "split_episodes": "sb3_cbear.ope",
    "train_seeds": "sb3_cbear.common.seeds",
}

#: algorithm name (the hyperparameter files' keys, the command line's ``--algo``) -> the public class it names
ALGORITHMS: dict[str, str] = {"cbear": "CBEAR", "bear": "BEAR", "hybrid": "HybridBEAR"}

__all__ = sorted(_EXPORTS) + ["ALGORITHMS", "__version__", "algorithm_class"]

if TYPE_CHECKING:  # static analysers and IDEs see the real names
    # (``X as X``: an explicit re-export, as ``__all__`` is computed and linters cannot read it)
    from sb3_cbear.bear import BEAR as BEAR
    from sb3_cbear.cbear import CBEAR as CBEAR
    from sb3_cbear.common.callbacks import OffPolicyEvalCallback as OffPolicyEvalCallback
    from sb3_cbear.common.evaluation import evaluate_policy as evaluate_policy
    from sb3_cbear.common.evaluation import normalized_score as normalized_score
    from sb3_cbear.common.offline_algorithm import DivergenceError as DivergenceError
    from sb3_cbear.common.offline_algorithm import OfflineAlgorithm as OfflineAlgorithm
    from sb3_cbear.common.seeds import train_seeds as train_seeds
    from sb3_cbear.data import DatasetError as DatasetError
    from sb3_cbear.data import OfflineDataset as OfflineDataset
    from sb3_cbear.data import load_dataset as load_dataset
    from sb3_cbear.hybrid import HybridBEAR as HybridBEAR
    from sb3_cbear.ope import FQE as FQE
    from sb3_cbear.ope import FQEDivergenceError as FQEDivergenceError
    from sb3_cbear.ope import split_episodes as split_episodes


def __getattr__(name: str) -> Any:
    """Import the module defining the public ``name`` on first access, and cache the object here.

    :param name: the attribute asked for
    :raises AttributeError: ``name`` is not a public name of the package
    """
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups no longer reach __getattr__
    return value


def algorithm_class(name: str) -> type:
    """The class an algorithm name stands for: ``"cbear"`` -> CBEAR, ``"bear"`` -> BEAR, ``"hybrid"`` -> HybridBEAR.

    :param name: a key of :data:`ALGORITHMS`
    :raises ValueError: an unknown name (the message lists the known ones)
    """
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}; expected one of {list(ALGORITHMS)}")
    return __getattr__(ALGORITHMS[name])


def __dir__() -> list[str]:
    """The module's attributes, the not yet imported public names included (for ``dir()`` and completion)."""
    return sorted(set(globals()) | set(__all__))
