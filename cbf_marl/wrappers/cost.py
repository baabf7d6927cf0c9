"""``with_cost``: the Safety-Gymnasium convention, a per-agent safety cost returned beside the reward."""

from __future__ import annotations

from pettingzoo import ParallelEnv
from pettingzoo.utils.wrappers import BaseParallelWrapper

from cbf_marl.envs.rendezvous import RendezvousEnv
from cbf_marl.errors import InvalidArgumentError


class CostTuple(BaseParallelWrapper):
    """``step`` returns ``(observations, rewards, costs, terminations, truncations, infos)``.

    The six-tuple of Safety-Gymnasium's multi-agent environments, which safe-RL libraries
    (OmniSafe, MAPPO-Lagrangian, MACPO) read: ``costs[agent]`` is ``infos[agent]["cost"]``, 1.0 on
    a step where the robot collides (its closest approach over the step below ``r_s``, to
    round-off), else 0.0. Everything else is the wrapped env's, unchanged (``infos`` keep
    ``"cost"`` too). Because it changes ``step``'s arity this is not a PettingZoo env any more:
    make it the outermost wrapper, over :class:`~cbf_marl.wrappers.SafetyFilter` if the env is
    filtered. Make one with :func:`with_cost`.
    """

    def step(self, actions):  # type: ignore[override]
        observations, rewards, terminations, truncations, infos = self.env.step(actions)
        costs = {agent: float(info["cost"]) for agent, info in infos.items()}
        return observations, rewards, costs, terminations, truncations, infos


def with_cost(env) -> CostTuple:
    """``env`` (a ``rendezvous_v0`` parallel env, filtered or not) with :class:`CostTuple`'s
    six-tuple ``step``."""
    if not isinstance(env, ParallelEnv) or not isinstance(env.unwrapped, RendezvousEnv):
        raise InvalidArgumentError(
            f"env must be a rendezvous_v0 parallel env (possibly wrapped), got {type(env).__name__}"
        )
    return CostTuple(env)
