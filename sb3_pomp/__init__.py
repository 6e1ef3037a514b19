"""sb3_pomp: POMP (Policy Optimization with Model Planning) and the D3P planner for Stable-Baselines3."""

from sb3_pomp.decision_rule import DecisionSettings
from sb3_pomp.planned import PlannedAgent
from sb3_pomp.pomp import POMP, MlpPolicy, POMPPolicy
from sb3_pomp.version import __version__

__all__ = ["POMP", "DecisionSettings", "MlpPolicy", "POMPPolicy", "PlannedAgent", "__version__"]
