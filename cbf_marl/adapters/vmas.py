"""VMAS: the shield on its batched tensors, where they live.

VMAS (``vmas.make_env("navigation", num_envs=B, ...)``) steps ``B`` worlds at once on torch
tensors and is not a PettingZoo env, so its filter is its own thin wrapper,
:class:`VMASSafetyFilter`, with VMAS's ``reset``/``step`` (a list of ``(B, 2)`` action tensors
in, VMAS's ``(obs, rewards, dones, infos)`` out). Each step it reads every agent's
``state.pos`` and ``state.vel``, turns the actions into accelerations
(``u_multiplier * action / mass``, VMAS's holonomic dynamics), filters them with
:func:`cbf_marl.torch.filter_inputs` on the env's device (no copy to numpy), and hands VMAS the
actions that give the filtered accelerations.

VMAS moves bodies by semi-implicit Euler: the world's drag once per step, then ``substeps``
steps of ``v <- v + a h``, ``p <- p + v h`` (``h = dt / substeps``): the filter's rows are built
for exactly that (``CBFParams(integrator="semi_implicit")``, docs/guarantees.md, "Damped
robots"). What the rows do not know: VMAS's soft collision forces
(``collision_force k log(1 + exp((d_min - d) / k))`` with ``k = contact_margin``, about
``2e-7`` N at the default safe distance ``d_min + 0.02`` m), its float32 arithmetic (the
positions round to about 1e-7 m), and linear friction, speed caps and world bounds where a
scenario sets them (each a warning).
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from cbf_marl.adapters import Dynamics
from cbf_marl.errors import GuaranteeWarning, InvalidArgumentError
from cbf_marl.params import CBFParams
from cbf_marl.sources import RobotInputLimits
from cbf_marl.torch import filter_inputs, lowest_h

__all__ = ["CONTACT_MARGINS", "VMASSafetyFilter", "nearest_pair", "pd_actions"]

CONTACT_MARGINS = 20
"""The default safe distance is the two largest agents' radii plus this many of VMAS's
``contact_margin`` (1e-3 m), where its soft collision force is ``e^-20`` of its value at contact."""


class VMASSafetyFilter:
    """Every agent's action through its decentralized CBF QP, on VMAS's tensors.

    Args:
        env: a VMAS ``Environment`` with continuous actions and holonomic agents.
        scheme: a registered scheme (default ``"asymmetric"``).
        params: CBF gains and distance (``gamma``, ``t_c``, ``r_s``); None: gamma 2,
            ``t_c = dt`` and the safe distance below. The dynamics come from the env.
        dtype: the filter's arithmetic, ``torch.float64`` (default) or ``torch.float32``.
        on_infeasible: ``"brake"`` (default) or ``"nominal"``.
        tol: the no-solution threshold on the unit rows (VMAS's float32 state rounds a pair on the
            set's boundary to just outside it: 1e-6 by default, as the library's).

    After each :meth:`step` the infos of every agent gain ``cbf_feasible`` ``(B,)`` (its QP had a
    solution), ``cbf_correction`` ``(B,)`` (``|u - u_nom|``, m/s^2) and ``nearest_distance``
    ``(B,)`` (the closest any other agent came, from VMAS's own positions at the step's end).
    """

    def __init__(self, env, scheme: str = "asymmetric", params: CBFParams | None = None, *,
                 dtype: torch.dtype = torch.float64, on_infeasible: str = "brake", tol: float = 1e-6):  # fmt: skip
        for name in ("agents", "world", "continuous_actions"):
            if not hasattr(env, name):
                raise InvalidArgumentError(f"env: the VMAS filter needs the attribute {name!r} of a vmas Environment")
        world = env.world
        if not env.continuous_actions:
            raise InvalidArgumentError(
                "env: the filter needs continuous actions; make_env(..., continuous_actions=True)"
            )
        kinds = {type(agent.dynamics).__name__ for agent in env.agents}
        if kinds != {"Holonomic"}:
            raise InvalidArgumentError(f"env: the filter takes holonomic agents (force = action), got {sorted(kinds)}")
        drags = {world._drag if agent.drag is None else agent.drag for agent in env.agents}
        if len(drags) > 1:
            raise InvalidArgumentError(f"env: the agents' drags differ ({sorted(drags)}); the rows take one damping")
        self.env = env
        self.dynamics = Dynamics(dt=float(world.dt), damping=float(drags.pop()), integrator="semi_implicit",
                                 substeps=int(world._substeps))  # fmt: skip
        radii = sorted(float(agent.shape.radius) for agent in env.agents)
        safe = radii[-1] + radii[-2] + CONTACT_MARGINS * float(world._contact_margin)
        self.params = (
            self.dynamics.params(2.0, None, safe) if params is None
            else self.dynamics.params(params.gamma, params.t_c, params.r_s)
        )  # fmt: skip
        self.scheme, self.dtype, self.on_infeasible, self.tol = scheme, dtype, on_infeasible, float(tol)
        gain = np.array(
            [np.broadcast_to(np.asarray(a.action.u_multiplier, dtype=float), 2) / a.mass for a in env.agents]
        )
        self._gain = torch.as_tensor(gain, dtype=dtype, device=env.device)  # acceleration per unit of action, (N, 2)
        ranges = np.array([np.broadcast_to(np.asarray(agent.u_range, dtype=float), 2) for agent in env.agents])
        bound = ranges * self._gain.cpu().numpy()
        if not np.allclose(bound[:, 0], bound[:, 1]):
            raise InvalidArgumentError("env: the filter takes one action range per agent for both axes")
        self.limit = RobotInputLimits(bound[:, 0], box=True)
        self._warn(env, world)

    def _warn(self, env, world) -> None:
        notes = []
        if getattr(world, "_linear_friction", 0.0) or any(agent.linear_friction for agent in env.agents):
            notes.append("linear friction")
        if any(agent.max_speed is not None or agent.v_range is not None for agent in env.agents):
            notes.append("a speed cap")
        if world._x_semidim is not None or world._y_semidim is not None:
            notes.append("world bounds that clamp positions")
        if any(np.any(np.asarray(agent.u_noise)) for agent in env.agents):
            notes.append("action noise")
        if notes:
            warnings.warn(f"env: VMAS applies {', '.join(notes)}, which the rows do not know", GuaranteeWarning,
                          stacklevel=3)  # fmt: skip

    def __getattr__(self, name):
        if name.startswith("_") or name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    def state(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(positions, velocities)``, each ``(B, N, 2)`` in the filter's dtype, on the env's device."""
        positions = torch.stack([agent.state.pos for agent in self.env.agents], dim=1).to(self.dtype)
        velocities = torch.stack([agent.state.vel for agent in self.env.agents], dim=1).to(self.dtype)
        return positions, velocities

    def reset(self, *args, **kwargs):
        return self.env.reset(*args, **kwargs)

    def in_safe_set(self) -> torch.Tensor:
        """``(B,)`` every pair of the env in the safe set of Theorem 2, ``h >= 0`` (8), where the
        guarantee starts (the report's ``in_safe_set``)."""
        return (lowest_h(*self.state(), self.params) >= 0.0).all(dim=-1)

    def filter(self, actions: list[torch.Tensor]):
        """``(filtered actions, the filter's output, the nominal accelerations (B, N, 2))`` for
        VMAS's list of ``(B, 2)`` actions."""
        if len(actions) != len(self.env.agents):
            raise InvalidArgumentError(
                f"actions: one (B, 2) tensor per agent ({len(self.env.agents)}), got {len(actions)}"
            )
        stacked = torch.stack([torch.as_tensor(a, device=self.env.device) for a in actions], dim=1)
        if stacked.shape[-1] != 2 or not torch.isfinite(stacked).all():
            raise InvalidArgumentError(
                f"actions: finite (B, 2) tensors, got shape {tuple(stacked.shape)} or non-finite"
            )
        positions, velocities = self.state()
        u_nominal = stacked.to(self.dtype) * self._gain
        out = filter_inputs(positions, velocities, u_nominal, self.params, scheme=self.scheme, limit=self.limit,
                            on_infeasible=self.on_infeasible, tol=self.tol)  # fmt: skip
        bound = torch.as_tensor(self.limit.u_max, dtype=self.dtype, device=self.env.device)[:, None] / self._gain
        filtered = torch.clamp(out.u / self._gain, -bound, bound).to(stacked.dtype)
        return [filtered[:, k] for k in range(filtered.shape[1])], out, u_nominal

    def step(self, actions):
        filtered, out, u_nominal = self.filter(actions)
        obs, rewards, dones, infos = self.env.step(filtered)
        nearest = _nearest(self.state()[0])  # (B, N)
        correction = torch.linalg.vector_norm(out.u - u_nominal, dim=-1)
        infos = infos if isinstance(infos, list) else [dict() for _ in self.env.agents]
        for k, info in enumerate(infos):
            info["cbf_feasible"] = out.feasible[:, k]
            info["cbf_correction"] = correction[:, k]
            info["nearest_distance"] = nearest[:, k]
        return obs, rewards, dones, infos


def pd_actions(env, k: float = 2.0, c: float = 1.0) -> list[torch.Tensor]:
    """Every agent's action for the PD push ``k (goal - p) - c v`` to its own ``agent.goal``
    (VMAS's navigation), clipped to the action range: a nominal policy for examples and benchmarks."""
    return [(k * (a.goal.state.pos - a.state.pos) - c * a.state.vel).clamp(-a.u_range, a.u_range) for a in env.agents]


def _nearest(positions: torch.Tensor) -> torch.Tensor:
    """``(B, N)`` each agent's distance to its nearest other, from ``(B, N, 2)`` positions, m."""
    gaps = torch.cdist(positions, positions)
    eye = torch.eye(positions.shape[1], dtype=torch.bool, device=positions.device)
    return torch.where(eye, torch.full_like(gaps, float("inf")), gaps).amin(dim=-1)


def nearest_pair(env) -> torch.Tensor:
    """``(B,)`` each env's closest two agents, from VMAS's own positions (float64), m."""
    return _nearest(torch.stack([a.state.pos for a in env.agents], dim=1).double()).amin(dim=-1)
