"""Compute back ends: how the arithmetic runs, chosen once by ``compute=`` and then called.

``resolve(compute)`` turns a ``compute=`` value into a back end object implementing
:class:`~cbf_marl.backends.base.Backend`; every other module calls that object's methods and
never compares a ``compute`` name. ``compute`` may also be a back end object itself (a user's
own, or a test's), which is used as it is.

Built in: ``"numpy"`` (:class:`~cbf_marl.backends.numpy.NumpyBackend`, the reference, no
compiled code), ``"numba"`` (:class:`~cbf_marl.backends.numba.NumbaBackend`, the ``fast``
extra), ``"torch"`` (:class:`~cbf_marl.backends.torch.TorchBackend`: rows and projection on
torch, the ``train`` extra; never chosen by ``"auto"``) and ``"auto"`` (numba when installed).
A new back end is one module and one entry in :data:`BACKENDS` (docs/architecture.md, "A new compute back end").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from cbf_marl import _compiled
from cbf_marl._validation import check_choice
from cbf_marl.backends.base import Advanced, Backend, CentralizedStep, FusedStep
from cbf_marl.errors import InvalidArgumentError, MissingDependencyError

__all__ = [
    "BACKENDS", "COMPUTES", "Advanced", "Backend", "CentralizedStep", "Entry", "FusedStep", "available", "best",
    "compiles", "resolve",
]  # fmt: skip


def _numpy() -> Backend:
    from cbf_marl.backends.numpy import NumpyBackend

    return NumpyBackend()


def _numba() -> Backend:
    from cbf_marl.backends.numba import NumbaBackend

    return NumbaBackend()  # MissingDependencyError without numba


@dataclass(frozen=True)
class Entry:
    """One back end of :data:`BACKENDS`: what it says of itself.

    Attributes:
        make: makes the back end (a guarded import: an optional back end stays optional).
        available: whether it runs here (its dependency imports).
        compiles: whether it runs compiled kernels, built on a first run (a warm-up helps).
        preference: ``"auto"`` takes the available entry with the highest.
        extra: the pip extra that installs its dependency ("" for none).
    """

    make: Callable[[], Backend]
    available: Callable[[], bool]
    compiles: bool = False
    preference: int = 0
    extra: str = ""


def _torch() -> Backend:
    from cbf_marl.backends.torch import TorchBackend

    return TorchBackend()


def _have_torch() -> bool:
    import importlib.util

    return importlib.util.find_spec("torch") is not None


BACKENDS: dict[str, Entry] = {
    "numpy": Entry(_numpy, lambda: True),
    "numba": Entry(_numba, lambda: _compiled.HAVE_NUMBA, compiles=True, preference=1, extra="fast"),
    "torch": Entry(_torch, _have_torch, preference=-1, extra="train"),
}
"""Each back end's name and entry; a new back end is one more entry."""

COMPUTES: tuple[str, ...] = ("auto", *BACKENDS)
"""Values of every ``compute=`` option: ``"numpy"`` (the reference, no compiled code at all),
``"numba"`` (compiled kernels; needs the ``fast`` extra), ``"torch"`` (rows and projection on
torch; the ``train`` extra) or ``"auto"`` (the best available)."""

_made: dict[str, Backend] = {}


def available() -> tuple[str, ...]:
    """The back ends that run here, by their entries' own test."""
    return tuple(name for name, entry in BACKENDS.items() if entry.available())


def best() -> str:
    """The back end ``"auto"`` takes: the available one of highest preference."""
    return max(available(), key=lambda name: BACKENDS[name].preference)


def compiles(compute: str | Backend) -> bool:
    """Whether the back end of ``compute`` runs compiled kernels (built on a first run): its
    entry says so (a back end object: its ``compiles`` attribute, False without one)."""
    backend = resolve(compute)
    entry = BACKENDS.get(backend.name)
    if entry is not None and _made.get(backend.name) is backend:
        return entry.compiles
    return bool(getattr(backend, "compiles", False))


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
    name = best() if compute == "auto" else compute
    if not BACKENDS[name].available():
        raise MissingDependencyError(f"compute={name!r} needs {name}", extra=BACKENDS[name].extra)
    if name not in _made:
        _made[name] = BACKENDS[name].make()
    return _made[name]
