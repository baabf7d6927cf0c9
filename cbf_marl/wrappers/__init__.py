"""PettingZoo wrappers: the CBF safety filter."""

from cbf_marl.wrappers.safety_filter import SafetyFilter

__all__ = ["SafetyFilter"]
