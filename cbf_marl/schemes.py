"""The decentralization schemes: how the pair condition (10) is split into one row per robot.

Robot i's row from neighbour j is ``a_ij . u_i <= b_ij`` with ``a_ij = 2 (T_c / m) n`` for every
scheme; a scheme is its right-hand side ``b_ij``, one function registered here with
:func:`register`. That function is the only definition of the scheme: numpy runs it on whole
arrays (:func:`cbf_marl.cbf.rows`) and the compiled path compiles its source
(:mod:`cbf_marl._compiled`), so adding a scheme is this one function plus its tests.

A right-hand side takes ``(d, nx, ny, vx, vy, vix, viy, bend, t_c, gamma, r_s)`` (see
:mod:`cbf_marl._formulas` for the conventions), floats or broadcasting arrays, and returns
``b_ij`` (before the rows are scaled). It must follow the rules of :mod:`cbf_marl._formulas`:
arithmetic and numpy ufuncs only, no branches on values, and only names from that module
and ``np``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cbf_marl._formulas import distance, drift_and_barrier, need_split, share
from cbf_marl.errors import UnknownNameError


@dataclass(frozen=True)
class Scheme:
    """One decentralization scheme.

    Attributes:
        name: the name users pass (``scheme="asymmetric"``).
        rhs: the right-hand side ``b_ij`` (see the module docstring).
        equation: where it comes from, e.g. ``"(42)"``.
        summary: one line for listings and ``--help``.
        code: its index in the registry (how the compiled path names it).
    """

    name: str
    rhs: Callable
    equation: str
    summary: str
    code: int


_REGISTRY: dict[str, Scheme] = {}


def register(name: str, *, equation: str, summary: str) -> Callable[[Callable], Callable]:
    """Decorator: register ``rhs`` as the scheme ``name`` (its docstring is its documentation)."""

    def add(rhs: Callable) -> Callable:
        if name in _REGISTRY or name == "none":
            raise UnknownNameError(f"scheme {name!r} is already registered (or reserved)")
        _REGISTRY[name] = Scheme(name, rhs, equation, summary, len(_REGISTRY))
        return rhs

    return add


def names() -> tuple[str, ...]:
    """Every registered scheme's name, in registration order."""
    return tuple(_REGISTRY)


def get(name: str) -> Scheme:
    """The registered scheme ``name``; :class:`~cbf_marl.errors.UnknownNameError` otherwise."""
    if not isinstance(name, str) or name not in _REGISTRY:
        raise UnknownNameError(f"scheme must be one of {', '.join(map(repr, _REGISTRY))}; got {name!r}")
    return _REGISTRY[name]


def registered_count() -> int:
    """How many schemes are registered (the registry only grows: a count names its state)."""
    return len(_REGISTRY)


def all_schemes() -> tuple[Scheme, ...]:
    """Every registered :class:`Scheme`, in code order."""
    return tuple(_REGISTRY.values())


# ----------------------------------------------------------------------------- the schemes


@register("symmetric", equation="(17)", summary="Wang et al.: each robot takes half of (10)")
def symmetric(d, nx, ny, vx, vy, vix, viy, bend, t_c, gamma, r_s):
    """(17): ``b_ij = Lf_h + gamma h``, the same bound for both robots of a pair."""
    drift, barrier = drift_and_barrier(d, nx, ny, vx, vy, bend, t_c, r_s)
    return drift + gamma * barrier


@register("speed_ratio", equation="(44)-(45)", summary="earlier work [17]: gamma h split by the speed ratio")
def speed_ratio(d, nx, ny, vx, vy, vix, viy, bend, t_c, gamma, r_s):
    """(44)-(45) as printed: ``b_ij = Lf_h + w2_ij gamma h`` with ``w2_ij = |v_j| / (|v_i| + |v_j|)``.

    The weights of a pair add to 1, not the 2 that (41) needs. When both robots are at rest
    (0/0) ``w2 = 1/2`` (:func:`~cbf_marl._formulas.share`): the symmetric share.
    """
    drift, barrier = drift_and_barrier(d, nx, ny, vx, vy, bend, t_c, r_s)
    speed_i, speed_j = distance(vix, viy), distance(vix + vx, viy + vy)
    return drift + share(speed_j, speed_i + speed_j) * gamma * barrier


@register("asymmetric", equation="(42)", summary="Etchu et al.: always feasible (Theorem 2)")
def asymmetric(d, nx, ny, vx, vy, vix, viy, bend, t_c, gamma, r_s):
    """(42): ``b_ij = -2 v_i.n + T_c cross^2/d^3 + gamma (d - 2 T_c v_i.n - r_s)``.

    Computed directly, never through the weights (38)-(39), which divide by ``Lf_h`` and ``h``.
    """
    vin = nx * vix + ny * viy
    return -2.0 * vin + bend + gamma * (d - 2.0 * t_c * vin - r_s)


@register("speed_ratio_sum2", equation="(44)-(45), weights x 2 for (41)", summary="speed ratio, weights sum 2")
def speed_ratio_sum2(d, nx, ny, vx, vy, vix, viy, bend, t_c, gamma, r_s):
    """(44)-(45) with the weights rescaled to satisfy (41): ``w2_ij = 2 |v_j| / (|v_i| + |v_j|)``.

    ``w2_ij + w2_ji = 2``, so the pair's rows add up to twice (10). Since ``w2`` only appears as
    ``w2 gamma``, this is ``speed_ratio`` at twice the gamma. At rest (0/0) ``w2 = 1``, half of
    the pair's sum: then the rows are the symmetric ones.
    """
    drift, barrier = drift_and_barrier(d, nx, ny, vx, vy, bend, t_c, r_s)
    speed_i, speed_j = distance(vix, viy), distance(vix + vx, viy + vy)
    return drift + 2.0 * share(speed_j, speed_i + speed_j) * gamma * barrier


@register("speed_ratio_own", equation="(44)-(45), speeds exchanged", summary="speed ratio of the robot's own speed")
def speed_ratio_own(d, nx, ny, vx, vy, vix, viy, bend, t_c, gamma, r_s):
    """(44) with the two speeds of (45) exchanged: ``w2_ij = |v_i| / (|v_i| + |v_j|)``, sum 1.

    The faster robot of a pair takes the larger share of ``gamma h`` (a looser row). At rest
    (0/0) ``w2 = 1/2``, as ``speed_ratio``.
    """
    drift, barrier = drift_and_barrier(d, nx, ny, vx, vy, bend, t_c, r_s)
    speed_i, speed_j = distance(vix, viy), distance(vix + vx, viy + vy)
    return drift + share(speed_i, speed_i + speed_j) * gamma * barrier


@register("speed_ratio_own_sum2", equation="(44)-(45), speeds exchanged, weights x 2", summary="own speed, sum 2")
def speed_ratio_own_sum2(d, nx, ny, vx, vy, vix, viy, bend, t_c, gamma, r_s):
    """``speed_ratio_own`` rescaled to satisfy (41): ``w2_ij = 2 |v_i| / (|v_i| + |v_j|)``, sum 2.

    At rest (0/0) ``w2 = 1``: the symmetric rows.
    """
    drift, barrier = drift_and_barrier(d, nx, ny, vx, vy, bend, t_c, r_s)
    speed_i, speed_j = distance(vix, viy), distance(vix + vx, viy + vy)
    return drift + 2.0 * share(speed_i, speed_i + speed_j) * gamma * barrier


@register("need_share", equation="brake-certified split (this library)", summary="always feasible, slack by need")
def need_share(d, nx, ny, vx, vy, vix, viy, bend, t_c, gamma, r_s):
    """A less conservative always-feasible split: (42)'s form with the pair's slack given where it is needed.

    Every row of the form ``b_ij = -2 (1 + gamma T_c) v_i.n + sigma_ij`` is satisfied by Theorem 2's
    brake ``u_i = -m (gamma + 1/T_c) v_i`` whenever ``sigma_ij >= 0``, and the rows of a pair add up
    to twice (10) exactly when ``sigma_ij + sigma_ji = 2 S`` with ``S = T_c cross^2/d^3 + gamma (d - r_s)``
    (>= 0 when ``d >= r_s``). The asymmetric scheme (42) takes ``sigma_ij = S`` for both robots. Here
    robot i *needs* ``2 (1 + gamma T_c) max(0, v_i.n)`` to keep its speed toward j (to coast), and
    gets it plus half the rest when both needs fit in ``2 S``, else ``2 S`` split in proportion to
    the needs (:func:`~cbf_marl._formulas.need_split`). Both robots compute the same needs from what
    they sense (``v_i``, ``v_j`` and ``n``), so the parts add up to ``2 S``; both are >= 0 when
    ``S`` is, so Theorem 2's argument holds unchanged (docs/liveness.md), and so does Theorem 2-D's
    on the sampled-data frame (``bend = 0``, ``d = e . p``; docs/guarantees.md). A robot following another
    that moves away gets the slack the leader does not need; at rest both get ``S``, as in (42).
    """
    own = nx * vix + ny * viy  # v_i . n: robot i's speed toward j
    other = -(nx * (vix + vx) + ny * (viy + vy))  # v_j . n_ji: j's speed toward i
    brake = 2.0 * (1.0 + gamma * t_c)
    total = 2.0 * (bend + gamma * (d - r_s))
    return -brake * own + need_split(brake * np.maximum(own, 0.0), brake * np.maximum(other, 0.0), total)


def rhs(name: str, d, nx, ny, vx, vy, vix, viy, bend, t_c: float, gamma: float, r_s: float) -> np.ndarray:
    """``b_ij`` of the scheme ``name`` on numpy arrays (the reference execution)."""
    return np.asarray(get(name).rhs(d, nx, ny, vx, vy, vix, viy, bend, t_c, gamma, r_s), dtype=np.float64)
