"""``"cbf_marl/rendezvous-v0"`` in PettingZoo's registry, from ``import cbf_marl`` on.

Registration names the env by its import path, so it loads nothing of the env itself; it
happens where the installed PettingZoo has a registry (1.27+).
"""

from __future__ import annotations

ENV_ID = "cbf_marl/rendezvous-v0"
"""The id for ``pettingzoo.make("parallel", ENV_ID)`` and ``pettingzoo.make("aec", ENV_ID)``."""


def register_with_pettingzoo() -> None:
    """Register :data:`ENV_ID` (parallel and AEC) once, if PettingZoo has a registry."""
    try:
        import pettingzoo
    except ImportError:  # pragma: no cover - pettingzoo is a dependency
        return
    if not (hasattr(pettingzoo, "register") and hasattr(pettingzoo, "parallel_registry")):
        return  # pragma: no cover - an older PettingZoo
    if ENV_ID not in pettingzoo.parallel_registry:
        pettingzoo.register("parallel", ENV_ID, "cbf_marl.envs.rendezvous:parallel_env")
        pettingzoo.register("aec", ENV_ID, "cbf_marl.envs.rendezvous:env")
