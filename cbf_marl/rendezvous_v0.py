"""PettingZoo entry module of the rendezvous task: ``parallel_env()``, ``env()``, ``raw_env()``."""

from cbf_marl.envs.rendezvous import env, parallel_env, raw_env

__all__ = ["env", "parallel_env", "raw_env"]
