from sb3_cbear.bear.bear import BEAR
from sb3_cbear.bear.policies import BEARPolicy, MlpPolicy

__all__ = ["BEAR", "BEARPolicy", "MlpPolicy"]
