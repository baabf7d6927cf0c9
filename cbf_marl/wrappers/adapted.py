"""The safety filter on an env this library did not make, through a dynamics adapter.

:class:`AdaptedShield` is what :class:`~cbf_marl.wrappers.SafetyFilter` holds for such an env:
its :class:`~cbf_marl.shield.CBFShield` (configuration), the adapter (no env reference) and the
episode's totals, all plain data, so the filter copies and pickles with the env it wraps. Each
step it reads the robots' state through the adapter, filters the actions' accelerations with
every robot's QP, writes the filtered accelerations back as actions, and afterwards measures
the closest approach of every pair in the env's own positions (the straight segment between the
two samples, which is the path of MPE's Euler step).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from cbf_marl import cbf
from cbf_marl._formulas import distance, witness
from cbf_marl.adapters import DynamicsAdapter
from cbf_marl.engine import Sensed
from cbf_marl.errors import GuaranteeWarning, InvalidArgumentError
from cbf_marl.params import CBFParams, collision_limit
from cbf_marl.report import ShieldReport
from cbf_marl.shield import CBFShield, step_report
from cbf_marl.sources import SpeedLimit
from cbf_marl.stats import ShieldStats

__all__ = ["DEFAULT_GAMMA", "AdaptedShield", "obstacle_gap", "segment_nearest"]

DEFAULT_GAMMA = 2.0
"""The class-K gain of an adapted env's filter when no ``params`` are given, 1/s."""

_UNSUPPORTED = ("liveness", "predict_delay", "u_max", "cost_every", "intervention_penalty")


def segment_nearest(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """``(N,)`` each robot's closest approach to any other over a step in which every robot
    moves on the straight segment from ``before`` to ``after`` (``(N, 2)``, m): the nearest point
    of each pair's relative segment to the origin (:func:`~cbf_marl._formulas.witness`)."""
    p = before[None, :, :] - before[:, None, :]
    step = (after[None, :, :] - after[:, None, :]) - p
    qx, qy = witness(p[..., 0], p[..., 1], step[..., 0], step[..., 1], 1.0, 1.0)
    gaps = distance(qx, qy)
    np.fill_diagonal(gaps, np.inf)
    return gaps.min(axis=-1)


def obstacle_gap(obstacles, positions: np.ndarray, params: CBFParams) -> np.ndarray:
    """``(N,)`` each robot's smallest distance to an obstacle minus the clearance
    (:meth:`~cbf_marl.sources.Obstacles.distances`: negative inside a disc), m: where the start
    check of the library's own env refuses a start, it is negative."""
    return (obstacles.distances(positions) - obstacles.clearance(params)).min(axis=-1)


class AdaptedShield:
    """The filter's state for an adapted env (see the module's docstring).

    Args:
        adapter: the env's :class:`~cbf_marl.adapters.DynamicsAdapter`.
        env: the unwrapped env (read here, never kept).
        scheme, params, shield_options: as :class:`~cbf_marl.wrappers.SafetyFilter` takes them;
            the dynamics (``dt``, damping, integrator) always come from the adapter, and
            ``params`` None takes ``gamma`` :data:`DEFAULT_GAMMA`, ``t_c = dt`` and the adapter's
            safe distance.
    """

    def __init__(self, adapter: DynamicsAdapter, env, scheme: str, params: CBFParams | None, shield_options: dict):
        if not isinstance(adapter, DynamicsAdapter):
            raise InvalidArgumentError(
                f"adapter must be a cbf_marl.adapters.DynamicsAdapter, got {type(adapter).__name__}"
            )
        adapter.check(env)
        given = sorted(set(shield_options) & set(_UNSUPPORTED))
        if given:
            raise InvalidArgumentError(
                f"{', '.join(given)}: not available on an adapted env ({adapter.name}); the input limit comes "
                "from the env's action space"
            )
        agents = adapter.robots(env, list(env.possible_agents))
        if not agents:
            raise InvalidArgumentError(f"env: none of its agents moves ({adapter.name}): there is nothing to filter")
        dynamics = adapter.dynamics(env)
        safe = adapter.safe_distance(env, agents)
        if params is None:
            params = dynamics.params(DEFAULT_GAMMA, None, safe)
        elif isinstance(params, CBFParams):
            params = dynamics.params(params.gamma, params.t_c, params.r_s)
            if params.r_s < safe:
                warnings.warn(
                    f"params: r_s = {params.r_s:g} m is below the {safe:g} m the env's bodies need ({adapter.name}): "
                    "the filter keeps centres r_s apart, so bodies may touch",
                    GuaranteeWarning,
                    stacklevel=4,
                )
        else:
            raise InvalidArgumentError(f"params must be a CBFParams or None, got {type(params).__name__}")
        self.adapter = adapter
        self.shield = CBFShield(scheme, params, u_max=adapter.input_limit(env, agents), **shield_options)
        self._active = self.shield
        self.stats = ShieldStats(1, len(agents))
        self.start_h = np.full((1, len(agents)), np.inf)
        self._check_speed(env, agents)

    def _check_speed(self, env, agents) -> None:
        """Warn when the speed set reaches a robot's speed cap (then the env's clip acts where the rows do not know)."""
        caps = self.adapter.max_speed(env, agents)
        if caps is None or not any(isinstance(s, SpeedLimit) for s in self.shield.sources):
            return
        # the speed set's corner: where the brake input reaches the limit's largest |u|
        reach = self.shield.input_bound(len(agents)) / self.shield.params.brake_gain
        over = reach > caps
        if over.any():
            k = int(np.argmax(over))
            warnings.warn(
                f"{agents[k]}: its speed set reaches {reach[k]:.3g} m/s, past the env's max_speed {caps[k]:g}: "
                "the env's speed clip is not in the rows",
                GuaranteeWarning,
                stacklevel=4,
            )

    @property
    def params(self) -> CBFParams:
        return self.shield.params

    def robots(self, env) -> list[str]:
        """The live agents the filter guards, in order (the adapter's choice among ``env.agents``)."""
        return self.adapter.robots(env, list(env.agents))

    def reset(self, env) -> tuple[ShieldReport, np.ndarray]:
        """Start an episode: the obstacles of this episode, the totals, the start's ``min_h``;
        returns the report at reset and each robot's distance to its nearest ``(N,)``."""
        agents = self.robots(env)
        obstacles = self.adapter.obstacles(env, agents)
        self._active = self.shield if obstacles is None else self.shield.with_sources([obstacles])
        self.stats = ShieldStats(1, len(agents))
        positions, velocities = self.adapter.state(env, agents)
        start_h = cbf.lowest_h(positions, velocities, self.params) if len(agents) > 1 else np.full(1, np.inf)
        if obstacles is not None:
            start_h = np.minimum(start_h, obstacle_gap(obstacles, positions, self.params))
        self.start_h = start_h[None]
        nearest = cbf.nearest_distance(positions[None], compute=self.shield.backend)[0]
        return ShieldReport.at_reset(self.start_h, self.shield.input_bound(len(agents))), nearest

    def filter(self, env, actions: dict) -> tuple[dict, tuple]:
        """The filtered actions of the live agents, and what :meth:`record` needs after the step
        (the shield's output, the positions before it, each env's lowest (10))."""
        missing = [name for name in env.agents if name not in actions]
        if missing:
            raise InvalidArgumentError(f"actions: no action for agents {missing}")
        agents = self.robots(env)
        for name in agents:
            value = np.asarray(actions[name])
            if value.dtype.kind not in "fiub" or not np.isfinite(value.astype(np.float64)).all():
                raise InvalidArgumentError(f"actions[{name!r}] must be finite numbers, got {actions[name]!r}")
        positions, velocities = self.adapter.state(env, agents)
        u_nominal = np.asarray(self.adapter.to_input(env, agents, actions), dtype=np.float64)[None]
        sensed = Sensed(positions[None], velocities[None], None, None, positions[None])
        out = self._active(sensed, u_nominal)
        margin = out.centralized_margin
        if margin is None:
            margin = cbf.centralized_margin(
                positions[None], velocities[None], out.u, self.params, compute=self.shield.backend,
                radius=self.shield.radius,
            )  # fmt: skip
        filtered = dict(actions)
        filtered.update(self.adapter.to_action(env, agents, out.u[0], actions))
        return filtered, (out, positions, margin)

    def record(self, env, agents: list[str], step: tuple) -> tuple[ShieldReport, np.ndarray]:
        """Count the step :meth:`filter` returned ``step`` for, which moved ``agents``: the
        totals, and each robot's closest approach over it in the env's own positions ``(N,)``."""
        out, before, margin = step
        after, _ = self.adapter.state(env, agents)
        nearest = segment_nearest(before, after) if len(agents) > 1 else np.full(1, math.inf)
        self.stats.update(out.result.feasible, out.fallback_used, margin, nearest[None], self.shield.tol, out.clipped)
        dt = self.params.dt
        assert dt is not None  # an adapted env's rows are always for its step
        report = step_report(out, self.shield, self.stats, margin, None, dt, self.start_h)
        return report, nearest

    def collided(self, nearest: np.ndarray) -> np.ndarray:
        """``(N,)`` robots whose closest approach went below ``r_s`` (the one collision test)."""
        return nearest < collision_limit(self.params.r_s)
