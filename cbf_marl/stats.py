"""Per-episode totals of a shielded batch: what Table 3, ``evaluate`` and ``infos`` report."""

from __future__ import annotations

import numpy as np

CORRECTION_FLOOR = 1e-10
"""Total corrections ``sum_i |u_i - u_nom_i|^2`` at most this ((m/s^2)^2) count as none (round-off,
and the back end's tolerance where its solution could not be polished)."""


class ShieldStats:
    """Per-episode totals of a shielded batch, reset with the envs.

    Attributes (``B`` envs, ``N`` robots):
        no_solution_steps: ``(B, N)`` steps each robot's QP had no solution.
        first_no_solution_step: ``(B, N)`` first such step (0-based), -1 if none yet.
        fallback_count: ``(B,)`` robot-steps whose input came from ``on_infeasible``.
        clipped_count: ``(B,)`` of those, the robot-steps whose fallback input left ``u_max``'s
            limit and was scaled onto it.
        min_centralized_margin: ``(B,)`` lowest (10) over pairs and steps, applied inputs (every
            pair; with a sensing radius, the pairs within it).
        min_distance: ``(B,)`` closest approach of any two robots, m.
        pair_violation_steps: ``(B,)`` steps where (10) of some pair was below ``-tol`` with the
            applied inputs (the decentralized inputs broke the pair condition).
        steps: ``(B,)`` steps so far.

    The cost of decentralization (with ``CBFShield(cost_every=k)``), on every k-th step:
        cost_ratio: ``(B, S)`` the scheme's total correction ``sum_i |u_i - u_nom_i|^2`` over
            the centralized QP's on the same state, in the order measured; NaN where the
            centralized correction is at most :data:`CORRECTION_FLOOR` (nothing to compare:
            no pair needs a correction) and past the steps measured.
        cost_steps: ``(B,)`` steps measured.
        needless_steps: ``(B,)`` measured steps where the centralized QP changes nothing (its
            correction <= the floor) but the scheme does (> the floor).
    """

    def __init__(self, n_envs: int, n_agents: int):
        self.no_solution_steps = np.zeros((n_envs, n_agents), dtype=np.int64)
        self.first_no_solution_step = np.full((n_envs, n_agents), -1, dtype=np.int64)
        self.fallback_count = np.zeros(n_envs, dtype=np.int64)
        self.clipped_count = np.zeros(n_envs, dtype=np.int64)
        self.min_centralized_margin = np.full(n_envs, np.inf)
        self.min_distance = np.full(n_envs, np.inf)
        self.steps = np.zeros(n_envs, dtype=np.int64)
        self.pair_violation_steps = np.zeros(n_envs, dtype=np.int64)
        self.cost_ratio = np.full((n_envs, 0), np.nan)
        self.cost_steps = np.zeros(n_envs, dtype=np.int64)
        self.needless_steps = np.zeros(n_envs, dtype=np.int64)

    def reset(self, env_ids: np.ndarray | None = None) -> None:
        ids = slice(None) if env_ids is None else env_ids
        self.no_solution_steps[ids] = 0
        self.first_no_solution_step[ids] = -1
        self.fallback_count[ids] = 0
        self.clipped_count[ids] = 0
        self.min_centralized_margin[ids] = np.inf
        self.min_distance[ids] = np.inf
        self.steps[ids] = 0
        self.pair_violation_steps[ids] = 0
        self.cost_ratio[ids] = np.nan
        self.cost_steps[ids] = 0
        self.needless_steps[ids] = 0

    def record_cost(self, env_ids: np.ndarray, cost: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """Add one measured step of the envs ``env_ids``: the scheme's total correction ``cost``
        and the centralized one ``reference``; returns their ratios (NaN: not comparable)."""
        comparable = reference > CORRECTION_FLOOR
        ratio = np.where(comparable, cost / np.where(comparable, reference, 1.0), np.nan)
        column = self.cost_steps[env_ids]
        if column.max(initial=-1) >= self.cost_ratio.shape[1]:  # grow in blocks of 64 samples
            grown = np.full((self.cost_ratio.shape[0], self.cost_ratio.shape[1] + 64), np.nan)
            grown[:, : self.cost_ratio.shape[1]] = self.cost_ratio
            self.cost_ratio = grown
        self.cost_ratio[env_ids, column] = ratio
        self.cost_steps[env_ids] += 1
        self.needless_steps[env_ids] += ~comparable & (cost > CORRECTION_FLOOR)
        return ratio

    def update(
        self,
        feasible: np.ndarray,
        fallback_used: np.ndarray,
        centralized: np.ndarray,
        nearest: np.ndarray,
        tol: float = 1e-6,
        clipped: np.ndarray | None = None,
    ) -> None:
        """Add one step: ``feasible``/``fallback_used`` ``(B, N)``, ``centralized`` ``(B,)`` the
        lowest (10), ``nearest`` ``(B, N)`` distances after the step, ``tol`` of the pair test,
        ``clipped`` ``(B, N)`` the fallbacks scaled onto ``u_max``'s limit (None: none)."""
        if clipped is not None:
            self.clipped_count += clipped.sum(axis=-1)
        if not feasible.all():  # most steps of a shield that works: nothing to count
            infeasible = ~feasible
            first = infeasible & (self.first_no_solution_step < 0)
            self.first_no_solution_step[first] = np.broadcast_to(self.steps[:, None], first.shape)[first]
            self.no_solution_steps += infeasible
        if fallback_used.any():
            self.fallback_count += fallback_used.sum(axis=-1)
        self.min_centralized_margin = np.minimum(self.min_centralized_margin, centralized)
        self.pair_violation_steps += centralized < -tol
        self.min_distance = np.minimum(self.min_distance, nearest.min(axis=-1))
        self.steps += 1
