"""The shield's per-step report, built once; the info formats are views of it.

:class:`ShieldReport` holds every robot's numbers of one shielded step (or of a reset) as
``(B, N)`` arrays. The three formats clients read are generated from it, with the same names:

* :meth:`ShieldReport.nested`: ``infos[agent]["cbf"]`` of the PettingZoo env, plain Python
  values (``status`` and ``fallback`` by name, ``None`` where a number is missing);
* :meth:`ShieldReport.flat`: ``cbf_<name>`` entries of ``infos[agent]`` (``infos="flat"``), every
  value a number or bool and the same keys at reset and step, for clients that make tensors of
  infos (TorchRL); ``status`` and ``fallback`` as integer codes, ``nan`` where a number is missing;
* :meth:`ShieldReport.flat_slots`: the flat view of every robot of every env at once, one dict
  per robot, what the SB3 VecEnv hands out.

A key cannot drift between the formats: each is the list :data:`FIELDS` read from one record
(``tests/test_report.py`` checks every key of one view against the others over an episode).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cbf_marl.qp import FALLBACKS, Status

FIELDS: tuple[str, ...] = (
    "feasible",
    "max_violation",
    "n_rows",
    "n_active",
    "correction",
    "margin",
    "fallback",
    "status",
    "centralized_margin",
    "pair_condition_broken",
    "no_solution_steps",
    "first_no_solution_time",
    "cost_ratio",
    "min_h",
    "in_safe_set",
    "u_limit",
    "clipped",
    "certified",
)
"""The names of the report, in every view (``cbf_`` before each in the flat one)."""

STATUS_NAMES: tuple[str, ...] = tuple(status.name.lower() for status in Status)
"""``status`` by code: ``"optimal"``, ``"infeasible"``, ``"solver_error"``, ``"not_found"``."""

NO_FALLBACK = -1
"""``fallback`` code of a robot whose input is its QP's solution (else an index into
:data:`cbf_marl.qp.FALLBACKS`)."""

_STATUS, _FALLBACK = FIELDS.index("status"), FIELDS.index("fallback")
_MISSING_AS_NONE = (FIELDS.index("first_no_solution_time"), FIELDS.index("cost_ratio"))


@dataclass(slots=True)
class ShieldReport:
    """Every robot's report of one step, ``(B, N)`` arrays (per-env values broadcast).

    Attributes:
        feasible: the robot's QP had a solution.
        max_violation: its least worst violation of the unit-scaled rows (0 when feasible).
        n_rows, n_active: its rows, and those active at the applied input.
        correction: ``|u - u_nom|`` of the applied input.
        margin: decentralized margin ``min_j (b_ij - a_ij . u_i)`` (``inf`` without rows).
        fallback: code of the ``on_infeasible`` fallback that gave the input (:data:`NO_FALLBACK`: none).
        status: :class:`cbf_marl.qp.Status` code.
        centralized_margin: the env's lowest (10) with the applied inputs.
        pair_condition_broken: that margin is below ``-tol``.
        no_solution_steps: this episode's steps without a solution, so far.
        first_no_solution_time: when the first came, s (``nan``: none yet).
        cost_ratio: the env's cost of decentralization this step (``nan``: not measured).
        min_h: the robot's smallest ECBF (8) over its pairs at the episode's start.
        in_safe_set: ``min_h >= 0`` (where Theorem 2's invariance starts).
        u_limit: the largest ``|u|`` the robot's input limit in force admits (``u_max``; ``inf``
            without one).
        clipped: the robot's fallback input left the limit and was scaled onto it this step.
        certified: Theorem 2's certificate held for the robot this step, on what it sensed (its
            brake input satisfied every one of its rows within ``tol``): the state was where the
            guarantee holds; False shows when a condition of it was left. At reset: ``in_safe_set``.
    """

    feasible: np.ndarray
    max_violation: np.ndarray
    n_rows: np.ndarray
    n_active: np.ndarray
    correction: np.ndarray
    margin: np.ndarray
    fallback: np.ndarray
    status: np.ndarray
    centralized_margin: np.ndarray
    pair_condition_broken: np.ndarray
    no_solution_steps: np.ndarray
    first_no_solution_time: np.ndarray
    cost_ratio: np.ndarray
    min_h: np.ndarray
    in_safe_set: np.ndarray
    u_limit: np.ndarray
    clipped: np.ndarray
    certified: np.ndarray

    @classmethod
    def at_reset(cls, min_h: np.ndarray, u_limit: np.ndarray | float = math.inf) -> ShieldReport:
        """The report before the first step: a robot with nothing to do, its ``min_h (B, N)`` and
        the limit in force (``u_limit``, broadcast to ``(B, N)``)."""
        shape = min_h.shape
        full = np.full
        return cls(
            feasible=full(shape, True), max_violation=full(shape, 0.0), n_rows=full(shape, 0),
            n_active=full(shape, 0), correction=full(shape, 0.0), margin=full(shape, math.inf),
            fallback=full(shape, NO_FALLBACK), status=full(shape, int(Status.OPTIMAL)),
            centralized_margin=full(shape, math.inf), pair_condition_broken=full(shape, False),
            no_solution_steps=full(shape, 0), first_no_solution_time=full(shape, math.nan),
            cost_ratio=full(shape, math.nan), min_h=min_h, in_safe_set=min_h >= 0.0,
            u_limit=np.broadcast_to(np.asarray(u_limit, dtype=float), shape).copy(), clipped=full(shape, False),
            certified=min_h >= 0.0,
        )  # fmt: skip

    def columns(self, env: int | None = None) -> list[list]:
        """Each field's values as Python lists: one env's ``(N,)`` or, with ``env`` None, every robot's ``(B N,)``."""
        if env is None:
            return [getattr(self, name).ravel().tolist() for name in FIELDS]
        return [getattr(self, name)[env].tolist() for name in FIELDS]

    def flat(self, env: int = 0) -> list[dict]:
        """``{"cbf_<name>": number}`` for each robot of env ``env`` (the ``infos="flat"`` view)."""
        return _flat_dicts(self.columns(env))

    def flat_slots(self) -> list[dict]:
        """:meth:`flat` for every robot of every env, env-major (the SB3 VecEnv's slots)."""
        return _flat_dicts(self.columns())

    def nested(self, env: int = 0) -> list[dict]:
        """The report of each robot of env ``env`` as plain Python values (``infos[agent]["cbf"]``)."""
        columns = self.columns(env)
        columns[_STATUS] = [STATUS_NAMES[code] for code in columns[_STATUS]]
        columns[_FALLBACK] = [None if code == NO_FALLBACK else FALLBACKS[code] for code in columns[_FALLBACK]]
        for k in _MISSING_AS_NONE:
            columns[k] = [None if value != value else value for value in columns[k]]  # NaN -> None
        return [dict(zip(FIELDS, values)) for values in zip(*columns)]  # noqa: B905 (lengths equal by construction)


_FLAT_KEYS = tuple(f"cbf_{name}" for name in FIELDS)


def _flat_dicts(columns: list[list]) -> list[dict]:
    return [dict(zip(_FLAT_KEYS, values)) for values in zip(*columns)]  # noqa: B905 (lengths equal by construction)


def fallback_codes(fallback_used: np.ndarray, fallback: str | None) -> np.ndarray:
    """``(B, N)`` :attr:`ShieldReport.fallback` codes: ``fallback``'s index where ``fallback_used``."""
    if fallback is None or not fallback_used.any():
        return np.full(fallback_used.shape, NO_FALLBACK)
    return np.where(fallback_used, FALLBACKS.index(fallback), NO_FALLBACK)
