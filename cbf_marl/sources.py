"""Constraint sources: where each robot's rows come from.

Every robot's QP (5)/(18) is ``minimize 1/2 |u - u_ref|^2`` subject to the rows of a list of
sources, in this order:

1. :class:`PairRows`: the split of the pair condition (10) by a scheme, one row per neighbour
   within the sensing radius. The back end gathers the neighbours and builds them (fused into
   the compiled shield kernel; :func:`cbf_marl.cbf.rows` on the numpy path).
2. :class:`StateSource` subclasses: rows from each robot's own state (position, velocity) and
   the world, ``K`` per robot (the obstacles and walls to come, speed rows, a half-plane every
   robot must keep). A source evaluates its formula (in :mod:`cbf_marl._formulas`) on whole
   ``(B, N, 2)`` arrays once per step; the rows are checked and scaled to unit normals here
   (:func:`own_rows`) and handed to the back end as :class:`~cbf_marl.backends.base.OwnRows`,
   which both back ends append to the pair rows.
3. :class:`SharedSource` subclasses: rows that are the same for every robot at every step
   (:class:`InputLimit`, the 16-gon of ``|u| <= u_max``), made once (:func:`shared_rows`).

A new kind of row is one subclass here (or in user code), its formula in
:mod:`cbf_marl._formulas` and its test; :class:`~cbf_marl.shield.CBFShield` takes it in
``sources=`` (docs/architecture.md, "A new constraint source").
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from cbf_marl._validation import check_positive
from cbf_marl.backends.base import OwnRows
from cbf_marl.errors import InvalidArgumentError
from cbf_marl.params import CBFParams
from cbf_marl.schemes import Scheme

__all__ = ["InputLimit", "PairRows", "SharedSource", "Source", "StateSource", "own_rows", "shared_rows"]


class Source:
    """A source of each robot's rows ``a . u_i <= b``. Subclass :class:`StateSource` or
    :class:`SharedSource`; ``name`` is what errors and reports call it."""

    name: str = "source"

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"


class PairRows(Source):
    """The pair rows of a decentralization scheme (:mod:`cbf_marl.schemes`): the back end builds
    them from what each robot senses of its neighbours. Always the first source of a filter."""

    def __init__(self, scheme: Scheme):
        self.scheme = scheme
        self.name = f"pairs:{scheme.name}"


class StateSource(Source):
    """Rows from each robot's own state and the world: ``n_rows`` per robot, the same count for
    every robot (a row that does not apply is masked).

    Subclasses set ``name`` and ``n_rows`` and implement :meth:`rows` with a formula of
    :mod:`cbf_marl._formulas` on whole arrays (no loop per robot).
    """

    n_rows: int = 0

    def rows(
        self, positions: np.ndarray, velocities: np.ndarray, params: CBFParams
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``a (B, N, K, 2)``, ``b (B, N, K)`` and ``mask (B, N, K)`` bool (None: every row
        applies) of every robot from the true state ``(B, N, 2)`` (a robot knows its own
        state); the normals need not be unit."""
        raise NotImplementedError(f"{type(self).__name__}.rows")


class SharedSource(Source):
    """Rows that are the same for every robot at every step (input limits)."""

    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        """``a (K, 2)`` unit normals and ``b (K,)``."""
        raise NotImplementedError(f"{type(self).__name__}.rows")


class InputLimit(SharedSource):
    """``|u_i| <= u_max`` as the rows of the regular ``sides``-gon inscribed in the disc.

    Its vertices lie on the circle, so every input it admits has ``|u| <= u_max``, and it admits
    every input with ``|u| <= u_max cos(pi / sides)``. With it no scheme is guaranteed feasible
    (Theorem 2's brake input grows with speed).
    """

    name = "input_limit"

    def __init__(self, u_max: float, sides: int = 16):
        self.u_max = check_positive("u_max", u_max)
        if isinstance(sides, bool) or not isinstance(sides, (int, np.integer)) or sides < 3:
            raise InvalidArgumentError(f"sides must be an integer >= 3, got {sides!r}")
        self.sides = int(sides)

    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        angle = 2.0 * np.pi * np.arange(self.sides) / self.sides
        a = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
        return a, np.full(self.sides, self.u_max * np.cos(np.pi / self.sides))


def check_sources(sources: Iterable[object] | None) -> tuple[StateSource | SharedSource, ...]:
    """``sources`` as a tuple of :class:`StateSource` and :class:`SharedSource` objects, or
    :class:`~cbf_marl.errors.InvalidArgumentError` naming the first that is neither."""
    if sources is None:
        return ()
    if isinstance(sources, (Source, str)):
        sources = (sources,)
    out = []
    for k, source in enumerate(sources):
        if isinstance(source, PairRows):
            raise InvalidArgumentError(f"sources[{k}]: pair rows come from scheme=, not sources= (got {source!r})")
        if not isinstance(source, (StateSource, SharedSource)):
            raise InvalidArgumentError(
                f"sources[{k}] must be a cbf_marl.sources.StateSource or SharedSource, got {source!r}"
            )
        if isinstance(source, StateSource) and (
            isinstance(source.n_rows, bool) or not isinstance(source.n_rows, (int, np.integer)) or source.n_rows < 1
        ):
            raise InvalidArgumentError(f"source {source.name!r}: n_rows must be an integer >= 1, got {source.n_rows!r}")
        out.append(source)
    return tuple(out)


def _unit(name: str, a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows scaled to unit normals where ``mask`` (zero elsewhere; a normal already unit to
    round-off is kept as it is); an applying row with a zero,
    NaN or infinite normal, or a NaN / infinite ``b``, is an error naming the source and the row."""
    norm = np.sqrt(a[..., 0] * a[..., 0] + a[..., 1] * a[..., 1])
    bad = mask & ~(np.isfinite(norm) & (norm > 0.0) & np.isfinite(b))
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InvalidArgumentError(
            f"source {name!r}: row {where} (env, robot, row) has a = {a[where].tolist()}, b = {float(b[where])!r}; "
            "expected a finite nonzero normal and a finite b"
        )
    # normals already unit to round-off are kept as given (a division would only add round-off)
    safe = np.where(mask & (np.abs(norm - 1.0) > 4.0 * np.finfo(np.float64).eps), norm, 1.0)
    unit_a = np.where(mask[..., None], a / safe[..., None], 0.0)
    return unit_a, np.where(mask, b / safe, 0.0)


def own_rows(
    sources: tuple[StateSource | SharedSource, ...], positions: np.ndarray, velocities: np.ndarray, params: CBFParams
) -> OwnRows | None:
    """Every state source's rows of every robot from the true state ``(B, N, 2)``, checked and
    scaled to unit normals, concatenated in the sources' order; None without state sources."""
    parts = []
    shape = positions.shape[:-1]
    for source in sources:
        if not isinstance(source, StateSource):
            continue
        a, b, mask = source.rows(positions, velocities, params)
        k = source.n_rows
        a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        mask = np.ones((*shape, k), dtype=bool) if mask is None else np.asarray(mask)
        for label, value, want in (("a", a, (*shape, k, 2)), ("b", b, (*shape, k)), ("mask", mask, (*shape, k))):
            if value.shape != want:
                raise InvalidArgumentError(f"source {source.name!r}: {label} must have shape {want}, got {value.shape}")
        if mask.dtype != bool:
            raise InvalidArgumentError(f"source {source.name!r}: mask must be bool, got dtype {mask.dtype}")
        parts.append((*_unit(source.name, a, b, mask), mask))
    if not parts:
        return None
    if len(parts) == 1:
        return OwnRows(*parts[0])
    return OwnRows(*(np.concatenate([part[k] for part in parts], axis=-2 if k == 0 else -1) for k in range(3)))


def shared_rows(sources: tuple[StateSource | SharedSource, ...]) -> tuple[np.ndarray, np.ndarray] | None:
    """The shared sources' rows ``(a (K, 2), b (K,))``, unit normals, in order; None without any."""
    parts = []
    for source in sources:
        if isinstance(source, SharedSource):
            a, b = (np.asarray(x, dtype=np.float64) for x in source.rows())
            if a.ndim != 2 or a.shape[1] != 2 or b.shape != a.shape[:1]:
                raise InvalidArgumentError(
                    f"source {source.name!r}: rows must be a (K, 2) and b (K,), got shapes {a.shape}, {b.shape}"
                )
            mask = np.ones(b.shape, dtype=bool)
            parts.append(_unit(source.name, a, b, mask))
    if not parts:
        return None
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
