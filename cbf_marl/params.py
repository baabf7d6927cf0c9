"""Parameters of the control barrier function."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from cbf_marl._validation import check_positive

COLLISION_TOL = 1e-6
"""Robots collide when closer than ``r_s - COLLISION_TOL`` m: the one definition that ``infos``,
rewards and every reported count use. The zero-order hold lets a shielded pair dip below r_s by
a discrete-time amount (measured up to 4.4e-7 m in ``paper_2d``); this keeps that round-off-sized
dip apart from a real breach."""


@dataclass(frozen=True)
class CBFParams:
    """Parameters of the pairwise ECBF (8) and its condition (10).

    Attributes:
        gamma: class-K gain gamma in (10), 1/s. Small: robots slow down early; large: late
            and hard.
        t_c: time constant T_c of the ECBF (8), s.
        r_s: safe distance r_s between robot centres (7), m.
        mass: robot mass m (1), kg. With m = 1 an input is an acceleration.
    """

    gamma: float
    t_c: float
    r_s: float
    mass: float = 1.0

    def __post_init__(self) -> None:
        for name in ("gamma", "t_c", "r_s", "mass"):
            object.__setattr__(self, name, check_positive(f"CBFParams.{name}", getattr(self, name)))

    def replace(self, **changes: float) -> CBFParams:
        """Return a copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    @property
    def brake_gain(self) -> float:
        """Theorem 2's damping gain ``m (gamma + 1 / T_c)``: ``u = -brake_gain * v``."""
        return self.mass * (self.gamma + 1.0 / self.t_c)
