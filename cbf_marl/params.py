"""Parameters of the control barrier function."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from cbf_marl._validation import check_choice, check_positive
from cbf_marl.errors import InvalidArgumentError

INTEGRATORS: tuple[str, ...] = ("hold", "euler", "semi_implicit")
"""How a simulator moves a robot over one step ``dt`` (with ``k = 1 - damping``, ``a = u / m``):

* ``"hold"``: the exact zero-order hold of ``m p'' = u`` (this library's engine):
  ``p+ = p + v dt + a dt^2 / 2``, ``v+ = v + a dt`` (no damping);
* ``"euler"``: explicit Euler with damping (PettingZoo's MPE, ``mpe2``): ``p+ = p + v dt``,
  ``v+ = k v + a dt``;
* ``"semi_implicit"``: damping once, then ``substeps`` semi-implicit Euler steps of
  ``dt / substeps`` (VMAS): ``v <- k v``, then each substep ``v <- v + a h``, ``p <- p + v h``.
"""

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
        damping: the fraction of its velocity a robot loses each step, in [0, 1) (MPE's and
            VMAS's linear damping, 0.25 there; 0: none). Needs ``dt``.
        integrator: how the simulator moves a robot over a step (:data:`INTEGRATORS`):
            ``"hold"`` (default; the exact zero-order hold, no damping), ``"euler"`` (MPE) or
            ``"semi_implicit"`` (VMAS). The rows (10-D) are exact for it (docs/guarantees.md,
            "Damped robots").
        substeps: the semi-implicit integrator's substeps per step (VMAS's ``substeps``).
    """

    gamma: float
    t_c: float
    r_s: float
    mass: float = 1.0
    dt: float | None = None
    damping: float = 0.0
    integrator: str = "hold"
    substeps: int = 1

    def __post_init__(self) -> None:
        for name in ("gamma", "t_c", "r_s", "mass"):
            object.__setattr__(self, name, check_positive(f"CBFParams.{name}", getattr(self, name)))
        check_choice("CBFParams.integrator", self.integrator, INTEGRATORS)
        damping = self.damping
        if isinstance(damping, bool) or not isinstance(damping, (int, float)) or not 0.0 <= damping < 1.0:
            raise InvalidArgumentError(f"CBFParams.damping must be a number in [0, 1), got {damping!r}")
        object.__setattr__(self, "damping", float(damping))
        substeps = self.substeps
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise InvalidArgumentError(f"CBFParams.substeps must be an integer >= 1, got {substeps!r}")
        if self.integrator == "hold" and self.damping:
            raise InvalidArgumentError(
                f"CBFParams.damping={self.damping!r} needs integrator 'euler' (MPE) or 'semi_implicit' (VMAS): "
                "the zero-order hold moves an undamped robot"
            )
        if self.dt is not None:
            dt = check_positive("CBFParams.dt", self.dt)
            object.__setattr__(self, "dt", dt)
            check_sampling(dt, self.t_c, self.gamma, self._carry)
            if self.drift <= 0.0:
                raise InvalidArgumentError(
                    f"t_c: with damping {self.damping:g} per step of {dt:g} s ({self.integrator}) the rows need "
                    f"t_c < {dt * self._carry / self.damping:.4g} s (the velocity's weight in (10-D), "
                    f"{self._carry:g} - damping t_c / dt, must be > 0); got t_c={self.t_c!r}"
                )
        elif self.integrator != "hold":
            raise InvalidArgumentError(
                f"CBFParams.integrator={self.integrator!r} moves robots in steps: it needs dt (the step, s)"
            )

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
    def keep(self) -> float:
        """``1 - damping``: the part of its velocity a robot keeps over a step before the input acts."""
        return 1.0 - self.damping

    @property
    def _carry(self) -> float:
        """The weight of the velocity at a step's start in the position's update: 1 (hold,
        euler), ``1 - damping`` (semi_implicit: the damped velocity moves the robot)."""
        return self.keep if self.integrator == "semi_implicit" else 1.0

    @property
    def speed_gain(self) -> float:
        """The gain ``g`` of the speed rows (Theorem 2-U), ``n . u <= g (c / K - n . keep v)``:
        :attr:`brake_gain` in continuous time, ``m / dt`` on a step (exact at the next sample)."""
        return self.brake_gain if self.dt is None else self.mass / self.dt

    @property
    def drift(self) -> float:
        """``A``: the weight of the relative velocity ``e . v`` in the pair condition (10-D) on the
        integrator's step, ``carry - damping T_c / dt`` (1 for the hold; docs/guarantees.md,
        "Damped robots"). The rows are built divided by it (so every formula keeps its one form)."""
        if self.dt is None:
            return 1.0
        return self._carry - self.damping * self.t_c / self.dt

    @property
    def input_lag(self) -> float:
        """``kappa``: how much of a step an input acts on the position within it, s: ``dt / 2``
        (hold), 0 (euler: the position moves with the velocity at the step's start),
        ``dt (S + 1) / (2 S)`` (semi_implicit with ``S`` substeps); 0 in continuous time."""
        if self.dt is None or self.integrator == "euler":
            return 0.0
        if self.integrator == "hold":
            return 0.5 * self.dt
        return self.dt * (self.substeps + 1) / (2.0 * self.substeps)

    @property
    def t_gain(self) -> float:
        """The input's time constant in the rows: ``T_c`` (12), or ``(T_c + kappa) / A`` on a
        step of ``dt`` (:attr:`input_lag`, :attr:`drift`): ``T_c + dt/2`` under the hold (an input
        held over a step moves ``h`` by ``(T_c + dt/2) dt`` times the relative acceleration along
        the pair's direction)."""
        return self.t_c if self.dt is None else (self.t_c + self.input_lag) / self.drift

    @property
    def gamma_rows(self) -> float:
        """The class-K gain as the rows take it: ``gamma / A`` (:attr:`drift`; ``gamma`` itself
        without damping)."""
        return self.gamma / self.drift

    @property
    def brake_gain(self) -> float:
        """Theorem 2's damping gain: ``u = -brake_gain * v`` satisfies every asymmetric row.

        ``m (gamma + 1 / T_c)`` in continuous time; ``m (1 + gamma T_c) / (T_c + dt/2)`` for the
        sampled-data rows (the same expression with the rows' input gain, docs/guarantees.md);
        ``m (A + gamma T_c) / (T_c + kappa)`` on a damped integrator's step.
        """
        if self.dt is None:
            return self.mass * (self.gamma + 1.0 / self.t_c)
        return self.mass * (1.0 + self.gamma_rows * self.t_c) / self.t_gain

    def terms(self) -> tuple[float, float, float, float, float, float]:
        """``(t_c, t_gain, sampled, gamma, r_s, mass)``: the scalars every row formula and kernel
        takes, in that order (``gamma`` as the rows take it, :attr:`gamma_rows`)."""
        return (self.t_c, self.t_gain, self.sampled, self.gamma_rows, self.r_s, self.mass)


def check_sampling(dt: float, t_c: float, gamma: float, carry: float = 1.0) -> None:
    """Raise :class:`~cbf_marl.errors.InvalidArgumentError` unless the sampled-data condition's
    proof covers ``dt``: ``carry dt <= T_c`` (the pair cannot dip below ``r_s`` between samples;
    ``carry`` the weight of the step's first velocity in the position's update, 1 but for the
    semi-implicit integrator's ``1 - damping``) and ``gamma dt <= 1`` (``h`` cannot be driven past
    0 in one step)."""
    if carry * dt > t_c * (1.0 + 1e-12):
        least = "dt" if carry == 1.0 else f"(1 - damping) dt = {carry * dt:.4g}"
        raise InvalidArgumentError(
            f"dt: the sampled-data CBF condition needs {least} <= T_c (t_c); got dt={dt!r}, t_c={t_c!r}"
        )
    if gamma * dt > 1.0 + 1e-12:
        raise InvalidArgumentError(
            f"gamma: the sampled-data CBF condition needs gamma * dt <= 1; got gamma={gamma!r}, dt={dt!r} "
            f"(gamma * dt = {gamma * dt:.3g})"
        )
