from sb3_pomp.pomp.policies import MlpPolicy, POMPPolicy
from sb3_pomp.pomp.pomp import POMP

__all__ = ["POMP", "MlpPolicy", "POMPPolicy"]
