"""PettingZoo entry module of the rendezvous task: ``parallel_env()``, ``env()``, ``raw_env()``.

``"cbf_marl/rendezvous-v0"`` is registered with PettingZoo's registry (1.27+) by ``import
cbf_marl``: ``pettingzoo.make("parallel", "cbf_marl/rendezvous-v0")``.
"""

from cbf_marl._registration import ENV_ID, register_with_pettingzoo
from cbf_marl.envs.rendezvous import env, parallel_env, raw_env

register_with_pettingzoo()

__all__ = ["ENV_ID", "env", "parallel_env", "raw_env"]
