"""Dynamics adapters: what :class:`~cbf_marl.wrappers.SafetyFilter` needs to guard an env it
did not make (PettingZoo's multi-particle envs, your own).

An adapter tells the filter, for the live agents of an env, in ``env.agents`` order:

* :meth:`DynamicsAdapter.dynamics`: how the env moves a robot over one step
  (:class:`Dynamics`: ``dt``, the linear damping, the integrator);
* :meth:`DynamicsAdapter.state`: each robot's position and velocity;
* :meth:`DynamicsAdapter.to_input` / :meth:`DynamicsAdapter.to_action`: how an action maps to
  the robot's acceleration ``u / m`` (m/s^2) and back;
* :meth:`DynamicsAdapter.input_limit`: the accelerations the action space can express (a box
  or disc per robot, :class:`~cbf_marl.sources.RobotInputLimits`), or None;
* :meth:`DynamicsAdapter.safe_distance`: the distance between centres the filter keeps.

The filter works on accelerations (``mass = 1`` in its rows), so robots of different masses
need nothing more: the adapter divides by each robot's mass. An adapter holds no reference to
an env (every method takes the unwrapped env), so it copies and pickles with the filter.

:func:`find` picks the adapter of an env: the shipped ones (``mpe2``'s envs,
:class:`~cbf_marl.adapters.mpe.MPEAdapter`), or the env's own ``cbf_adapter()`` method.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbf_marl.errors import InvalidArgumentError
from cbf_marl.params import INTEGRATORS, CBFParams
from cbf_marl.sources import InputLimit, RobotInputLimits

__all__ = ["Dynamics", "DynamicsAdapter", "find", "require"]


@dataclass(frozen=True)
class Dynamics:
    """How an env moves each robot over one step (the same for every robot).

    Attributes:
        dt: the step, s.
        damping: the fraction of its velocity a robot loses each step, in [0, 1) (MPE and
            VMAS: ``v <- (1 - damping) v + a dt``).
        integrator: one of :data:`cbf_marl.params.INTEGRATORS` (``"euler"`` for MPE,
            ``"semi_implicit"`` for VMAS, ``"hold"`` for an exact zero-order hold).
        substeps: the semi-implicit integrator's substeps per step.
    """

    dt: float
    damping: float = 0.0
    integrator: str = "hold"
    substeps: int = 1

    def params(self, gamma: float, t_c: float | None, r_s: float) -> CBFParams:
        """The filter's :class:`~cbf_marl.params.CBFParams` on these dynamics (``mass = 1``: the
        rows are on accelerations; ``t_c`` None: ``dt``, the smallest the proof allows)."""
        if self.integrator not in INTEGRATORS:
            raise InvalidArgumentError(f"integrator must be one of {INTEGRATORS}, got {self.integrator!r}")
        return CBFParams(
            gamma=gamma, t_c=self.dt if t_c is None else t_c, r_s=r_s, mass=1.0, dt=self.dt,
            damping=self.damping, integrator=self.integrator, substeps=self.substeps,
        )  # fmt: skip


class DynamicsAdapter:
    """The protocol a filtered env's adapter implements (subclass it; every method takes the
    unwrapped env and the live agents' names in order). See docs/adapters.md for a recipe."""

    name = "adapter"

    def check(self, env) -> None:
        """Raise :class:`~cbf_marl.errors.InvalidArgumentError` naming what ``env`` lacks (default: nothing)."""

    def robots(self, env, agents: list[str]) -> list[str]:
        """The agents of ``agents`` the filter guards, in order (default: all of them; an adapter
        leaves out agents that do not move, whose actions pass unchanged)."""
        return list(agents)

    def dynamics(self, env) -> Dynamics:
        """How ``env`` moves a robot over a step."""
        raise NotImplementedError(f"{type(self).__name__}.dynamics")

    def state(self, env, agents: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """``(positions (N, 2), velocities (N, 2))`` of ``agents``, m and m/s."""
        raise NotImplementedError(f"{type(self).__name__}.state")

    def to_input(self, env, agents: list[str], actions: dict) -> np.ndarray:
        """``(N, 2)`` the acceleration each agent's action asks for, m/s^2."""
        raise NotImplementedError(f"{type(self).__name__}.to_input")

    def to_action(self, env, agents: list[str], inputs: np.ndarray, actions: dict) -> dict:
        """The actions that make ``agents`` accelerate by ``inputs (N, 2)``, keeping the parts of
        ``actions`` that do not move a robot (e.g. communication)."""
        raise NotImplementedError(f"{type(self).__name__}.to_action")

    def input_limit(self, env, agents: list[str]) -> InputLimit | RobotInputLimits | None:
        """The accelerations the action space can express (None: any)."""
        return None

    def safe_distance(self, env, agents: list[str]) -> float:
        """The distance between robot centres the filter keeps by default, m."""
        raise NotImplementedError(f"{type(self).__name__}.safe_distance (or pass params with r_s)")

    def max_speed(self, env, agents: list[str]) -> np.ndarray | None:
        """``(N,)`` each robot's speed cap in the env's physics (m/s, ``inf``: none), or None."""
        return None

    def obstacles(self, env, agents: list[str]):
        """The env's static obstacles this episode as a :class:`~cbf_marl.sources.Obstacles`, or None."""
        return None

    def __eq__(self, other) -> bool:
        return type(self) is type(other) and self.__dict__ == other.__dict__

    def __hash__(self) -> int:
        return hash(type(self))


def require(env, *names: str, what: str) -> None:
    """Raise :class:`~cbf_marl.errors.InvalidArgumentError` naming the first of the dotted
    attribute paths ``names`` that ``env`` lacks (``what``: the adapter, for the message)."""
    for name in names:
        obj = env
        for part in name.split("."):
            if not hasattr(obj, part):
                raise InvalidArgumentError(
                    f"env: {what} needs the attribute {name!r}, which {type(env).__name__} lacks"
                )
            obj = getattr(obj, part)


def find(env) -> DynamicsAdapter:
    """The adapter of the unwrapped env ``env``: its own ``cbf_adapter()``, or a shipped one.

    Raises :class:`~cbf_marl.errors.InvalidArgumentError` saying how to give one."""
    own = getattr(env, "cbf_adapter", None)
    if callable(own):
        adapter = own()
        if not isinstance(adapter, DynamicsAdapter):
            raise InvalidArgumentError(
                f"env.cbf_adapter() must return a cbf_marl.adapters.DynamicsAdapter, got {type(adapter).__name__}"
            )
        return adapter
    if type(env).__module__.split(".")[0] == "mpe2":
        from cbf_marl.adapters.mpe import MPEAdapter

        return MPEAdapter()
    raise InvalidArgumentError(
        f"env: no dynamics adapter for {type(env).__module__}.{type(env).__name__}; pass "
        "SafetyFilter(env, adapter=...) (a cbf_marl.adapters.DynamicsAdapter, docs/adapters.md) or give the "
        "env a cbf_adapter() method"
    )
