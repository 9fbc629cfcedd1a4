from sb3_cbear.cbear.cbear import CBEAR
from sb3_cbear.cbear.policies import CBEARPolicy, MlpPolicy

__all__ = ["CBEAR", "CBEARPolicy", "MlpPolicy"]
