"""Compute back ends: how the arithmetic runs, chosen once by ``compute=`` and then called.

``resolve(compute)`` turns a ``compute=`` value into a back end object implementing
:class:`~cbf_marl.backends.base.Backend`; every other module calls that object's methods and
never compares a ``compute`` name. ``compute`` may also be a back end object itself (a user's
own, or a test's), which is used as it is.

Built in: ``"numpy"`` (:class:`~cbf_marl.backends.numpy.NumpyBackend`, the reference, no
compiled code), ``"numba"`` (:class:`~cbf_marl.backends.numba.NumbaBackend`, the ``fast``
extra) and ``"auto"`` (numba when installed). A new back end is one module and one entry in
:data:`BACKENDS` (docs/architecture.md, "A new compute back end").
"""

from __future__ import annotations

from collections.abc import Callable

from cbf_marl import _compiled
from cbf_marl._validation import check_choice
from cbf_marl.backends.base import Advanced, Backend, CentralizedStep, FusedStep
from cbf_marl.errors import InvalidArgumentError, MissingDependencyError

__all__ = [
    "BACKENDS", "COMPUTES", "Advanced", "Backend", "CentralizedStep", "FusedStep", "available", "compiles", "resolve",
]  # fmt: skip


def _numpy() -> Backend:
    from cbf_marl.backends.numpy import NumpyBackend

    return NumpyBackend()


def _numba() -> Backend:
    from cbf_marl.backends.numba import NumbaBackend

    return NumbaBackend()  # MissingDependencyError without numba


BACKENDS: dict[str, Callable[[], Backend]] = {"numpy": _numpy, "numba": _numba}
"""Each back end's name and how to make it (a guarded import: an optional back end stays optional)."""

COMPUTES: tuple[str, ...] = ("auto", *BACKENDS)
"""Values of every ``compute=`` option: ``"numpy"`` (the reference, no compiled code at all),
``"numba"`` (compiled kernels; needs the ``fast`` extra) or ``"auto"`` (numba when installed)."""

_made: dict[str, Backend] = {}


def available() -> tuple[str, ...]:
    """The back ends that run here (``"numba"`` only with numba installed)."""
    return tuple(name for name in BACKENDS if name != "numba" or _compiled.HAVE_NUMBA)


def compiles(compute: str | Backend) -> bool:
    """Whether the back end of ``compute`` runs numba's kernels (compiled on a first run)."""
    return resolve(compute).name == "numba"


def resolve(compute: str | Backend) -> Backend:
    """The back end for a ``compute=`` value (``"auto"``: numba when installed), or ``compute``
    itself if it is a back end object.

    Raises:
        UnknownNameError: ``compute`` is not one of :data:`COMPUTES` (or a back end).
        MissingDependencyError: ``"numba"`` without numba installed.
    """
    if not isinstance(compute, str):
        if any(compute is made for made in _made.values()):  # the common case, without the Protocol check
            return compute
        if isinstance(compute, Backend):
            return compute
        raise InvalidArgumentError(
            f"compute must be one of {', '.join(map(repr, COMPUTES))} or a Backend, got {type(compute).__name__}"
        )
    check_choice("compute", compute, COMPUTES)
    name = ("numba" if _compiled.HAVE_NUMBA else "numpy") if compute == "auto" else compute
    if name not in available():
        raise MissingDependencyError(f"compute={name!r} needs {name}", extra="fast")
    if name not in _made:
        _made[name] = BACKENDS[name]()
    return _made[name]
