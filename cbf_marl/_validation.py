"""Input checks shared by the public functions: one place for shapes and finiteness."""

from __future__ import annotations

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
