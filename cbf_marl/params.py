"""Parameters of the control barrier function."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from cbf_marl._validation import check_positive
from cbf_marl.errors import InvalidArgumentError

COLLISION_TOL = 1e-10
"""Robots collide when their closest approach, between the samples as well as at them, is below
``r_s (1 - COLLISION_TOL)`` (:func:`collision_limit`): the one definition that ``infos``, rewards
and every reported count use. It is round-off only: the sampled-data rows (10-D) keep every pair
at least ``r_s`` apart over the whole step up to the exact QP's own round-off allowance (measured:
at most 3.2e-13 m below ``r_s = 0.08``, 4e-12 relative, over 1,584 stress episodes), and the
paper's continuous-time rows (10), which the zero-order hold lets dip below ``r_s`` by a
discrete-time amount (1e-8 to 1e-4 m), count that dip as a collision."""


def collision_limit(r_s: float) -> float:
    """Robots closer than this (m) collide: ``r_s (1 - COLLISION_TOL)``."""
    return r_s * (1.0 - COLLISION_TOL)


@dataclass(frozen=True)
class CBFParams:
    """Parameters of the pairwise ECBF (8) and its condition (10).

    Attributes:
        gamma: class-K gain gamma in (10), 1/s. Small: robots slow down early; large: late
            and hard.
        t_c: time constant T_c of the ECBF (8), s.
        r_s: safe distance r_s between robot centres (7), m.
        mass: robot mass m (1), kg. With m = 1 an input is an acceleration.
        dt: None (default): the paper's continuous-time condition (10). A sampling period in s:
            the sampled-data condition (10-D) for inputs held over ``dt`` (zero-order hold),
            which keeps every pair at least ``r_s`` apart between samples too
            (docs/guarantees.md). It needs ``dt <= T_c`` and ``gamma dt <= 1``.
    """

    gamma: float
    t_c: float
    r_s: float
    mass: float = 1.0
    dt: float | None = None

    def __post_init__(self) -> None:
        for name in ("gamma", "t_c", "r_s", "mass"):
            object.__setattr__(self, name, check_positive(f"CBFParams.{name}", getattr(self, name)))
        if self.dt is not None:
            dt = check_positive("CBFParams.dt", self.dt)
            object.__setattr__(self, "dt", dt)
            check_sampling(dt, self.t_c, self.gamma)

    def replace(self, **changes: float | None) -> CBFParams:
        """Return a copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]

    @property
    def continuous(self) -> CBFParams:
        """These parameters with ``dt=None``: the paper's continuous-time condition."""
        return self if self.dt is None else self.replace(dt=None)

    @property
    def sampled(self) -> float:
        """1.0 for the sampled-data rows (``dt`` given), 0.0 for the paper's (the flag the
        formulas take, :func:`cbf_marl._formulas.frame`)."""
        return 0.0 if self.dt is None else 1.0

    @property
    def t_gain(self) -> float:
        """The input's time constant in the rows: ``T_c`` (12), or ``T_c + dt/2`` under a hold of
        ``dt`` (an input held over a step moves ``h`` by ``(T_c + dt/2) dt`` times the relative
        acceleration along the pair's direction)."""
        return self.t_c if self.dt is None else self.t_c + 0.5 * self.dt

    @property
    def brake_gain(self) -> float:
        """Theorem 2's damping gain: ``u = -brake_gain * v`` satisfies every asymmetric row.

        ``m (gamma + 1 / T_c)`` in continuous time; ``m (1 + gamma T_c) / (T_c + dt/2)`` for the
        sampled-data rows (the same expression with the rows' input gain, docs/guarantees.md).
        """
        if self.dt is None:
            return self.mass * (self.gamma + 1.0 / self.t_c)
        return self.mass * (1.0 + self.gamma * self.t_c) / self.t_gain

    def terms(self) -> tuple[float, float, float, float, float, float]:
        """``(t_c, t_gain, sampled, gamma, r_s, mass)``: the scalars every row formula and kernel
        takes, in that order."""
        return (self.t_c, self.t_gain, self.sampled, self.gamma, self.r_s, self.mass)


def check_sampling(dt: float, t_c: float, gamma: float) -> None:
    """Raise :class:`~cbf_marl.errors.InvalidArgumentError` unless the sampled-data condition's
    proof covers ``dt``: ``dt <= T_c`` (the pair cannot dip below ``r_s`` between samples) and
    ``gamma dt <= 1`` (``h`` cannot be driven past 0 in one step)."""
    if dt > t_c * (1.0 + 1e-12):
        raise InvalidArgumentError(
            f"dt: the sampled-data CBF condition needs dt <= T_c (t_c); got dt={dt!r} > t_c={t_c!r}"
        )
    if gamma * dt > 1.0 + 1e-12:
        raise InvalidArgumentError(
            f"gamma: the sampled-data CBF condition needs gamma * dt <= 1; got gamma={gamma!r}, dt={dt!r} "
            f"(gamma * dt = {gamma * dt:.3g})"
        )
