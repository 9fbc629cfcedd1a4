from sb3_cbear.hybrid.hybrid_bear import HybridBEAR
from sb3_cbear.hybrid.policies import HybridBEARPolicy, MlpPolicy

__all__ = ["HybridBEAR", "HybridBEARPolicy", "MlpPolicy"]
