"""PettingZoo's multi-particle envs (``mpe2``: ``simple_spread_v4``, ``simple_tag_v4``, ...).

MPE moves every agent by explicit Euler with linear damping (``mpe2`` 1.2,
``World.integrate_state``): ``p <- p + v dt``, then ``v <- (1 - damping) v + (F / m) dt``, with
``dt = 0.1`` s and ``damping = 0.25``. A continuous action ``a`` in ``[0, 1]^5`` (then the
communication part, for agents that speak) gives the force
``F = sensitivity (a[2] - a[1], a[4] - a[3])`` (``sensitivity`` the agent's ``accel``, 5 when
unset): the box ``|F_x|, |F_y| <= sensitivity``. The adapter reads positions and velocities
from ``env.unwrapped.world`` and writes a filtered force back as the action whose
``a[1..4]`` give it (``a[0]``, which moves nothing, and the communication part kept).

What holds in MPE's own physics (docs/adapters.md): the rows (10-D) are exact for its
integrator, so between agents the guarantee is the library's, with two things the rows do not
know: MPE's soft contact forces (``contact_force log(1 + exp(-(d - d_min) / k)) k`` with
``k = 1e-3`` m, about ``2e-10`` N at the default safe distance ``d_min + 0.02`` m), and an agent's
``max_speed`` cap (the filter warns when its speed set reaches it). Landmarks that collide
(``simple_tag``'s obstacles) become obstacle rows (:class:`~cbf_marl.sources.Obstacles`).
"""

from __future__ import annotations

import warnings

import numpy as np

from cbf_marl.adapters import Dynamics, DynamicsAdapter, require
from cbf_marl.errors import GuaranteeWarning, InvalidArgumentError
from cbf_marl.sources import Obstacles, RobotInputLimits

__all__ = ["CONTACT_MARGINS", "MPEAdapter", "pd_actions"]

CONTACT_MARGINS = 20
"""The default safe distance is the two largest agents' sizes plus this many of MPE's
``contact_margin`` (1e-3 m): its soft contact force is ``e^-20`` of its value at contact there."""


class MPEAdapter(DynamicsAdapter):
    """The dynamics adapter of ``mpe2``'s envs with ``continuous_actions=True``."""

    name = "mpe2"

    def check(self, env) -> None:
        require(env, "world.agents", "world.dt", "world.damping", "continuous_actions", what="the mpe2 adapter")
        noisy = [body.name for body in env.world.agents if body.u_noise]
        if noisy:
            warnings.warn(
                f"agents {noisy} have u_noise: MPE adds noise to their forces, which the rows do not know",
                GuaranteeWarning,
                stacklevel=4,
            )
        if not env.continuous_actions:
            raise InvalidArgumentError(
                "env: the safety filter needs continuous actions (a force to correct); make the mpe2 env with "
                "continuous_actions=True"
            )
        if env.world.dim_p != 2:
            raise InvalidArgumentError(f"env: the filter moves robots in the plane, got world.dim_p={env.world.dim_p}")

    def _bodies(self, env, agents):
        by_name = {agent.name: agent for agent in env.world.agents}
        missing = [name for name in agents if name not in by_name]
        if missing:
            raise InvalidArgumentError(f"agents: {missing} are not agents of the env's world")
        bodies = [by_name[name] for name in agents]
        still = [body.name for body in bodies if not body.movable]
        if still:
            raise InvalidArgumentError(f"agents: {still} cannot move (movable=False); the filter guards moving agents")
        return bodies

    def robots(self, env, agents):
        movable = {body.name for body in env.world.agents if body.movable}
        return [name for name in agents if name in movable]

    def dynamics(self, env) -> Dynamics:
        return Dynamics(dt=float(env.world.dt), damping=float(env.world.damping), integrator="euler")

    def state(self, env, agents):
        bodies = self._bodies(env, agents)
        positions = np.array([body.state.p_pos for body in bodies], dtype=np.float64)
        velocities = np.array([body.state.p_vel for body in bodies], dtype=np.float64)
        return positions, velocities

    @staticmethod
    def _scale(bodies) -> np.ndarray:
        """``(N,)`` each agent's acceleration per unit of action: ``sensitivity / mass``."""
        return np.array([(5.0 if body.accel is None else body.accel) / body.mass for body in bodies])

    def to_input(self, env, agents, actions):
        bodies = self._bodies(env, agents)
        moves = np.array([np.asarray(actions[name], dtype=np.float64)[:5] for name in agents])
        force = np.stack([moves[:, 2] - moves[:, 1], moves[:, 4] - moves[:, 3]], axis=-1)
        return force * self._scale(bodies)[:, None]

    def to_action(self, env, agents, inputs, actions):
        bodies = self._bodies(env, agents)
        unit = np.clip(inputs / self._scale(bodies)[:, None], -1.0, 1.0)  # inside by the limit's rows
        out = {}
        for k, name in enumerate(agents):
            action = np.array(actions[name], dtype=np.float64)
            action[1:5] = np.maximum([-unit[k, 0], unit[k, 0], -unit[k, 1], unit[k, 1]], 0.0)
            out[name] = action.astype(env.action_space(name).dtype)  # the space's own (float32: round-off 6e-8)
        return out

    def input_limit(self, env, agents):
        return RobotInputLimits(self._scale(self._bodies(env, agents)), box=True)

    def safe_distance(self, env, agents):
        sizes = sorted(body.size for body in self._bodies(env, agents))
        largest_two = sizes[-1] + (sizes[-2] if len(sizes) > 1 else sizes[-1])
        return float(largest_two + CONTACT_MARGINS * env.world.contact_margin)

    def max_speed(self, env, agents):
        bodies = self._bodies(env, agents)
        return np.array([np.inf if body.max_speed is None else float(body.max_speed) for body in bodies])

    def obstacles(self, env, agents):
        walls = [mark for mark in env.world.landmarks if mark.collide and not mark.movable]
        if not walls:
            return None
        colliding = [body.size for body in self._bodies(env, agents) if body.collide]
        if not colliding:
            return None
        circles = [(*np.asarray(mark.state.p_pos, dtype=np.float64), float(mark.size)) for mark in walls]
        return Obstacles(circles=circles, r_o=max(colliding) + CONTACT_MARGINS * env.world.contact_margin)


def pd_actions(env, target=(0.0, 0.0), k: float = 3.0, c: float = 1.0) -> dict:
    """Every live agent's MPE action for the PD push ``k (target - p) - c v`` (m/s^2, clipped to
    its action box): a nominal policy that drives agents into each other, for examples and
    benchmarks. ``env``: an mpe2 parallel env (wrapped or not)."""
    base, adapter = env.unwrapped, MPEAdapter()
    agents = list(base.agents)
    positions, velocities = adapter.state(base, agents)
    bound = adapter.input_limit(base, agents).u_max[:, None]
    u = np.clip(k * (np.asarray(target, dtype=np.float64) - positions) - c * velocities, -bound, bound)
    zeros = {name: np.zeros(env.action_space(name).shape, env.action_space(name).dtype) for name in agents}
    return adapter.to_action(base, agents, u, zeros)
