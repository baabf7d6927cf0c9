"""Liveness methods: what each robot asks its CBF QP for, so that robots behind a filter get somewhere.

A safety filter that freezes the swarm is safe the way a switched-off robot is safe. Behind the
asymmetric filter, robots that meet head-on stop: each robot's QP projects its nominal input
onto its rows, and when a neighbour sits straight ahead the projection of an input pointing at
it is zero (a *deadlock*: Grover, Liu, Sycara, "Deadlock analysis and resolution for
multi-robot systems", 2016/2020, show that such equilibria of CBF-QP controllers are the
states where the nominal input is balanced by the active constraints, and that they are
escaped by perturbing the reference). A liveness method maps the policy's actions to the
*reference input* each robot's QP is asked for; the rows are not touched.

**Safety is kept by construction.** A method returns only the reference ``u_ref``; the shield
then solves the same QP ``min |u - u_ref|^2 s.t. a_ij . u <= b_ij`` over the same rows, built
from the same sensed state. So (i) every property of the rows that does not depend on the
reference holds as without the method: with the asymmetric rows (42) (or any brake-certified
split, :func:`cbf_marl.schemes.need_share`), Theorem 2's brake input satisfies every row of
every robot whenever every distance is at least ``r_s``, so every QP has a solution; (ii) the
filtered input satisfies each robot's rows, and the two rows of a pair add up to twice the pair
condition (10), so (10) holds for every pair with rows. Nothing is dropped and nothing is
relaxed; the fallbacks, counts and reports are those of the scheme (tested on random states in
``tests/test_liveness.py``; the argument is in docs/liveness.md).

Methods are a registry, like the schemes: :func:`names`, :func:`get`, :func:`register`. A method
is a callable ``(sensed, u_nominal, params, radius) -> u_ref`` on ``(B, N, 2)`` arrays that
uses only what each robot senses: its neighbours' sensed positions (within the sensing radius
``radius``, None: every robot), its own velocity and its own nominal input (which points to its
goal); no global coordinator.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cbf_marl._validation import check_choice, check_number, check_positive
from cbf_marl.cbf import norm
from cbf_marl.engine import Sensed
from cbf_marl.errors import UnknownNameError
from cbf_marl.params import CBFParams

_PAIRS_PER_BLOCK = 1 << 20  # robot pairs per block of the right-hand rule (16 MiB of directions)

Reference = Callable[[Sensed, np.ndarray, CBFParams, "float | None"], np.ndarray]


@dataclass(frozen=True)
class Liveness:
    """One liveness method.

    Attributes:
        name: what users pass (``liveness="right_hand"``).
        reference: ``(sensed, u_nominal, params, radius) -> u_ref``, ``(B, N, 2)``.
        summary: one line for listings and ``--help``.
        source: where the idea comes from.
    """

    name: str
    reference: Reference
    summary: str
    source: str


_REGISTRY: dict[str, Liveness] = {}


def register(name: str, reference: Reference, *, summary: str, source: str) -> Reference:
    """Register ``reference`` as the liveness method ``name``; returns it."""
    if not isinstance(name, str) or name in _REGISTRY:
        raise UnknownNameError(f"liveness {name!r} is already registered")
    if not callable(reference):
        raise UnknownNameError(f"liveness {name!r}: reference must be callable, got {type(reference).__name__}")
    _REGISTRY[name] = Liveness(name, reference, summary, source)
    return reference


def names() -> tuple[str, ...]:
    """Every registered method, ``"none"`` first."""
    return tuple(_REGISTRY)


def get(name: str) -> Liveness:
    """The method ``name``; :class:`~cbf_marl.errors.UnknownNameError` naming ``liveness`` otherwise."""
    return _REGISTRY[check_choice("liveness", name, names())]


def _nominal(sensed: Sensed, u_nominal: np.ndarray, params: CBFParams, radius: float | None) -> np.ndarray:
    return u_nominal


register("none", _nominal, summary="the paper's filter: the QP is asked for the policy's action", source="(5)")


def right_of(vectors: np.ndarray) -> np.ndarray:
    """``(..., 2)`` each vector turned by -90 degrees (clockwise): the direction that keeps it on the left."""
    return np.stack([vectors[..., 1], -vectors[..., 0]], axis=-1)


@dataclass(frozen=True)
class RightHandRule:
    """Deadlock resolution by a right-hand rule on the reference input.

    Robot i, when it is slow, turns its reference to the right of each neighbour that stands in
    the way of its nominal input::

        u_ref_i = u_i + gain |u_i| stuck_i sum_j w(d_ij) max(0, n_ij . u_i / |u_i|) R n_ij

    with ``u_i`` the nominal input, ``n_ij`` the sensed direction to neighbour j (within the
    sensing radius), ``R n`` that direction turned by -90 degrees (pass it on the right),
    ``w(d) = clip((reach r_s - d) / ((reach - 1) r_s), 0, 1)`` (1 at ``r_s``, 0 from ``reach r_s``)
    and ``stuck_i = clip(1 - |v_i| / slow_speed, 0, 1) clip((|g_i - p_i| - reach r_s) / r_s, 0, 1)``
    (1 at rest and farther than ``(reach + 1) r_s`` from its goal ``g_i``; 0 from ``slow_speed``
    or within ``reach r_s`` of the goal), so a robot that moves is left alone, one that is
    stopped by a neighbour ahead slides past it, and robots that gather at their goals (a
    rendezvous) settle instead of circling.
    Every robot turns the same way, so two robots that meet head-on pass each other and a crowd
    forms a roundabout. This is the consistent perturbation of Wang, Ames and Egerstedt ("Safety
    barrier certificates for collisions-free multirobot systems", IEEE T-RO 2017, Section VI),
    applied where Grover et al.'s deadlock condition (slow, nominal input against an active
    neighbour) holds; the same symmetry breaking as the right-hand passing of social navigation
    and ORCA's preference for one side.

    Attributes:
        gain: size of the turn relative to ``|u_i|``, per neighbour in the way.
        reach: neighbours closer than ``reach r_s`` count (> 1).
        slow_speed: robots slower than this (m/s) count as stopped, fully at rest.
    """

    gain: float = 2.0
    reach: float = 5.0
    slow_speed: float = 0.1

    def __post_init__(self) -> None:
        check_number("RightHandRule.gain", self.gain, minimum=0.0)
        check_number("RightHandRule.reach", self.reach, minimum=1.0, strict=True)
        check_positive("RightHandRule.slow_speed", self.slow_speed)

    def __call__(self, sensed: Sensed, u_nominal: np.ndarray, params: CBFParams, radius: float | None) -> np.ndarray:
        size = norm(u_nominal)
        heading = u_nominal / np.maximum(size, 1e-12)[..., None]
        reach = self.reach * params.r_s
        away = np.clip((norm(sensed.goal_offset) - reach) / params.r_s, 0.0, 1.0)
        slow = np.clip(1.0 - self._speed(sensed, heading) / self.slow_speed, 0.0, 1.0) * away
        active = np.flatnonzero((slow * size).reshape(-1) > 0.0)  # only slow robots away from their goal
        turn = np.zeros(u_nominal.shape)
        flat = turn.reshape(-1, 2)
        block = max(1, _PAIRS_PER_BLOCK // u_nominal.shape[1])  # (robots, N) pairs at a time: bounded memory
        for start in range(0, active.size, block):
            rows = active[start : start + block]
            flat[rows] = self._turn(sensed, heading, params.r_s, radius, rows)
        return u_nominal + (self.gain * size * slow)[..., None] * turn

    def _speed(self, sensed: Sensed, heading: np.ndarray) -> np.ndarray:
        """``(B, N)`` the speed that counts as moving: ``|v_i|``."""
        return norm(sensed.v_self)

    def _blocks(self, sensed: Sensed, env: np.ndarray, robot: np.ndarray, n: np.ndarray) -> np.ndarray | float:
        """``(R, N)`` how much each neighbour in the way of robot ``(env, robot)`` counts, ``n``
        the sensed directions to them (1: every one)."""
        return 1.0

    def _turn(self, sensed: Sensed, heading, r_s: float, radius: float | None, active: np.ndarray) -> np.ndarray:
        """``(R, 2)`` ``sum_j w(d_ij) max(0, n_ij . heading_i) blocks_ij R n_ij`` of the robots
        ``active`` (flat indices ``e N + i``), from what each senses: O(R N) memory."""
        n_agents = sensed.positions.shape[1]
        env, robot = np.divmod(active, n_agents)
        p_rel = sensed.positions[env] - sensed.positions[env, robot][:, None, :]  # (R, N, 2)
        if sensed.p_noise is not None:
            p_rel = p_rel + sensed.p_noise[env, robot]
        d = norm(p_rel)
        d[np.arange(active.size), robot] = np.inf  # not itself
        if radius is not None:
            d = np.where(d <= radius, d, np.inf)
        near = np.clip((self.reach * r_s - d) / ((self.reach - 1.0) * r_s), 0.0, 1.0)
        n = p_rel / np.where(np.isfinite(d) & (d > 0.0), d, 1.0)[..., None]
        ahead = np.maximum(0.0, np.einsum("rjk,rk->rj", n, heading.reshape(-1, 2)[active]))
        return np.einsum("rj,rjk->rk", near * ahead * self._blocks(sensed, env, robot, n), right_of(n))


@dataclass(frozen=True)
class Roundabout(RightHandRule):
    """The right-hand rule, kept on while a robot slides round a crowd, and turned only by
    neighbours that block.

    Two changes to :class:`RightHandRule` (same turn, same safety argument):

    - *slow* is measured as progress toward the goal, ``v_i . u_i / |u_i|``, not as speed: a robot
      that slides sideways round a crowd (fast, but not toward its goal) keeps turning right, so
      the roundabout the rule starts keeps turning instead of stalling each time a robot picks up
      speed; a robot moving toward its goal is left alone, as before.
    - a neighbour in the way counts only as much as it *blocks*: when it stands
      (``clip(1 - |v_j| / move_speed, 0, 1)``) or comes toward the robot
      (``clip(-v_j . n_ij / move_speed, 0, 1)``), the two added and capped at 1; a neighbour that
      moves across or away (a crossing flow, a leader) clears the way by itself, and turning for
      it only lengthens the path.

    It is the rotational ("gyroscopic") steering of Chang, Shadden, Marsden and Olfati-Saber
    ("Collision avoidance for multiple agent systems", CDC 2003) applied to the reference of a
    CBF-QP, gated by Grover, Liu and Sycara's deadlock condition, and the roundabout of Wang,
    Ames and Egerstedt's consistent perturbations; robots use what they sense (neighbours'
    positions and velocities within the sensing radius, their own velocity and goal direction).

    Attributes:
        gain, reach, slow_speed: as :class:`RightHandRule` (defaults 4, 5, 0.1 m/s).
        move_speed: a neighbour slower than this counts as standing, one coming toward the robot
            at this speed fully blocks (m/s).
    """

    gain: float = 4.0
    move_speed: float = 0.1

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive("Roundabout.move_speed", self.move_speed)

    def _speed(self, sensed: Sensed, heading: np.ndarray) -> np.ndarray:
        return np.einsum("...k,...k->...", sensed.v_self, heading)

    def _blocks(self, sensed: Sensed, env: np.ndarray, robot: np.ndarray, n: np.ndarray) -> np.ndarray:
        v_nb = sensed.velocities[env]  # (R, N, 2) the neighbours' velocities as robot i senses them
        if sensed.v_noise is not None:
            v_nb = v_nb + sensed.v_noise[env, robot]
        standing = np.clip(1.0 - norm(v_nb) / self.move_speed, 0.0, 1.0)
        coming = np.clip(-np.einsum("rjk,rjk->rj", v_nb, n) / self.move_speed, 0.0, 1.0)
        return np.minimum(1.0, standing + coming)


register(
    "right_hand",
    RightHandRule(),
    summary="slow robots turn right of the neighbours in their way (a roundabout)",
    source="Wang, Ames, Egerstedt 2017 (consistent perturbation); Grover, Liu, Sycara (deadlock condition)",
)
register(
    "roundabout",
    Roundabout(),
    summary="robots that make no progress turn right of the neighbours that block them (a lasting roundabout)",
    source="Chang, Shadden, Marsden, Olfati-Saber 2003 (gyroscopic steering); Wang, Ames, Egerstedt 2017",
)


def cells(schemes, methods) -> list[tuple[str, str]]:
    """``(scheme, method)`` of every filter scheme with every liveness method; the unfiltered
    baseline ``"none"`` and the centralized QP (the reference) only as they are."""
    return [(scheme, m) for scheme in schemes for m in methods if m == "none" or scheme not in ("none", "centralized")]


def reference(name: str, sensed: Sensed, u_nominal: np.ndarray, params: CBFParams, radius: float | None) -> np.ndarray:
    """The reference input of every robot under the method ``name``."""
    return get(name).reference(sensed, u_nominal, params, radius)


__all__ = ["Liveness", "RightHandRule", "Roundabout", "cells", "get", "names", "reference", "register", "right_of"]
