"""The PettingZoo environment: the batch-of-one view of :class:`cbf_marl.engine.RendezvousEngine`."""

from cbf_marl.envs.rendezvous import RendezvousEnv

__all__ = ["RendezvousEnv"]
