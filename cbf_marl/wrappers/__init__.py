"""PettingZoo wrappers: the CBF safety filter, and the safe-RL six-tuple."""

from cbf_marl.wrappers.cost import CostTuple, with_cost
from cbf_marl.wrappers.safety_filter import SafetyFilter

__all__ = ["CostTuple", "SafetyFilter", "with_cost"]
