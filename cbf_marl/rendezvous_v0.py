"""PettingZoo entry module of the rendezvous task: ``parallel_env()``, ``env()``, ``raw_env()``.

Importing it also registers ``"cbf_marl/rendezvous-v0"`` with PettingZoo's registry where the
installed PettingZoo has one (1.27+): ``pettingzoo.make("parallel", "cbf_marl/rendezvous-v0")``.
"""

import pettingzoo

from cbf_marl.envs.rendezvous import env, parallel_env, raw_env

ENV_ID = "cbf_marl/rendezvous-v0"

_has_registry = hasattr(pettingzoo, "register") and hasattr(pettingzoo, "parallel_registry")
if _has_registry and ENV_ID not in pettingzoo.parallel_registry:
    pettingzoo.register("parallel", ENV_ID, "cbf_marl.envs.rendezvous:parallel_env")
    pettingzoo.register("aec", ENV_ID, "cbf_marl.envs.rendezvous:env")

__all__ = ["ENV_ID", "env", "parallel_env", "raw_env"]
