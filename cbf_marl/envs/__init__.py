"""The batched rendezvous engine and its PettingZoo view."""

from cbf_marl.envs.engine import RendezvousEngine, RewardWeights, Sensed, StepResult

__all__ = ["RendezvousEngine", "RewardWeights", "Sensed", "StepResult"]
