"""The library's one family of errors.

Every error raised on purpose by cbf-marl is a :class:`CBFError`. Errors caused by what the
caller passed also subclass :class:`ValueError`, so ``except ValueError`` keeps working.
"""

from __future__ import annotations


class CBFError(Exception):
    """Base class of every error cbf-marl raises on purpose."""


class InvalidArgumentError(CBFError, ValueError):
    """An argument has the wrong shape, type or value. The message names it."""


class UnknownNameError(InvalidArgumentError):
    """An unknown scheme, solver, scenario or fallback name."""


class UnsafeStateError(InvalidArgumentError):
    """A state in which two robots are closer than the safe distance, or coincide."""


class CheckpointError(CBFError):
    """A checkpoint file that is damaged or holds another chunk's result."""


class InfeasibleQPError(CBFError):
    """A robot's CBF quadratic program has no solution and ``on_infeasible="raise"``."""

    def __init__(self, message: str, robots: list[tuple[int, ...]]):
        super().__init__(message)
        self.robots = robots


class GuaranteeWarning(UserWarning):
    """A configuration outside the condition of a guarantee (the message says which and what it needs)."""


class MissingDependencyError(CBFError, ImportError):
    """An optional package is needed; the message names the extra that installs it."""

    def __init__(self, what: str, *, extra: str):
        super().__init__(f'{what}: pip install "cbf-marl[{extra}]"')
        self.extra = extra
