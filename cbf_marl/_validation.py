"""Input checks shared by the public functions: one place for shapes and finiteness."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from cbf_marl.errors import InvalidArgumentError, UnknownNameError


def as_float_array(name: str, value: object, *, last_dims: Sequence[int] = (), min_ndim: int = 0) -> np.ndarray:
    """Convert ``value`` to a finite float64 array whose trailing dimensions are ``last_dims``.

    Raises:
        InvalidArgumentError: naming ``name``, the expected and the received shape or values.
    """
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise InvalidArgumentError(f"{name} must be a float array, got {type(value).__name__}: {error}") from None
    ndim = max(min_ndim, len(last_dims))
    expected = "(..., " + ", ".join(str(d) for d in last_dims) + ")" if last_dims else f"at least {ndim}-D"
    if array.ndim < ndim or (last_dims and tuple(array.shape[-len(last_dims) :]) != tuple(last_dims)):
        raise InvalidArgumentError(f"{name} must have shape {expected}, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        bad = np.argwhere(~np.isfinite(array))[0]
        raise InvalidArgumentError(
            f"{name} must be finite, got {array[tuple(bad)]} at index {tuple(int(i) for i in bad)}"
        )
    return array


def check_choice(name: str, value: object, choices: Sequence[str]) -> str:
    """Return ``value`` if it is one of ``choices``, else raise :class:`UnknownNameError`."""
    if not isinstance(value, str) or value not in choices:
        raise UnknownNameError(f"{name} must be one of {', '.join(map(repr, choices))}; got {value!r}")
    return value


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def check_number(name: str, value: object, *, minimum: float | None = None, strict: bool = False) -> float:
    """Return ``value`` as a float if it is a finite number (``> minimum`` with ``strict``,
    else ``>= minimum``), else raise :class:`InvalidArgumentError` naming ``name``.

    Strings that hold a number (``"0.5"``) are taken, as ``float()`` takes them."""
    bound = "" if minimum is None else f" {'>' if strict else '>='} {minimum:g}"
    expected = f"{name} must be a finite number{bound}"
    try:
        number = float(value) if _is_number(value) or isinstance(value, str) else None  # type: ignore[arg-type]
    except ValueError:
        number = None
    if number is None:
        raise InvalidArgumentError(f"{expected}, got {value!r} of type {type(value).__name__}")
    if not math.isfinite(number) or (minimum is not None and (number <= minimum if strict else number < minimum)):
        raise InvalidArgumentError(f"{expected}, got {value!r}")
    return number


def check_positive(name: str, value: object) -> float:
    """Return ``value`` as a float, or raise if it is not finite and > 0."""
    return check_number(name, value, minimum=0.0, strict=True)


def check_count(name: str, value: object, minimum: int = 1, unit: str = "") -> int:
    """Return ``value`` as an int if it is an integer >= ``minimum`` (not a bool), else raise
    :class:`InvalidArgumentError` naming ``name`` (and the ``unit``, e.g. ``"steps"``)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        what = f" ({unit})" if unit else ""
        raise InvalidArgumentError(f"{name} must be an integer >= {minimum}{what}, got {value!r}")
    return int(value)


def check_tolerance(tol: object) -> float:
    """The no-solution threshold ``tol``: a finite number >= 0 (not a string)."""
    if isinstance(tol, str):
        raise InvalidArgumentError(f"tol must be a finite number >= 0, got {tol!r}")
    return check_number("tol", tol, minimum=0.0)
