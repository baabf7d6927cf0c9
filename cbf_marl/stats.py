"""Per-episode totals of a shielded batch: what Table 3, ``evaluate`` and ``infos`` report."""

from __future__ import annotations

import numpy as np


class ShieldStats:
    """Per-episode totals of a shielded batch, reset with the envs.

    Attributes (``B`` envs, ``N`` robots):
        no_solution_steps: ``(B, N)`` steps each robot's QP had no solution.
        first_no_solution_step: ``(B, N)`` first such step (0-based), -1 if none yet.
        fallback_count: ``(B,)`` robot-steps whose input came from ``on_infeasible``.
        min_centralized_margin: ``(B,)`` lowest (10) over pairs and steps, applied inputs (every
            pair; with a sensing radius, the pairs within it).
        min_distance: ``(B,)`` closest approach of any two robots, m.
        steps: ``(B,)`` steps so far.
    """

    def __init__(self, n_envs: int, n_agents: int):
        self.no_solution_steps = np.zeros((n_envs, n_agents), dtype=np.int64)
        self.first_no_solution_step = np.full((n_envs, n_agents), -1, dtype=np.int64)
        self.fallback_count = np.zeros(n_envs, dtype=np.int64)
        self.min_centralized_margin = np.full(n_envs, np.inf)
        self.min_distance = np.full(n_envs, np.inf)
        self.steps = np.zeros(n_envs, dtype=np.int64)

    def reset(self, env_ids: np.ndarray | None = None) -> None:
        ids = slice(None) if env_ids is None else env_ids
        self.no_solution_steps[ids] = 0
        self.first_no_solution_step[ids] = -1
        self.fallback_count[ids] = 0
        self.min_centralized_margin[ids] = np.inf
        self.min_distance[ids] = np.inf
        self.steps[ids] = 0

    def update(
        self, feasible: np.ndarray, fallback_used: np.ndarray, centralized: np.ndarray, nearest: np.ndarray
    ) -> None:
        """Add one step: ``feasible``/``fallback_used`` ``(B, N)``, ``centralized`` ``(B,)``,
        ``nearest`` ``(B, N)`` distances after the step."""
        infeasible = ~feasible
        first = infeasible & (self.first_no_solution_step < 0)
        self.first_no_solution_step[first] = np.broadcast_to(self.steps[:, None], first.shape)[first]
        self.no_solution_steps += infeasible
        self.fallback_count += fallback_used.sum(axis=-1)
        self.min_centralized_margin = np.minimum(self.min_centralized_margin, centralized)
        self.min_distance = np.minimum(self.min_distance, nearest.min(axis=-1))
        self.steps += 1
