"""The reproduction's grid: the schemes, gammas and sweeps it runs, the paper's Table 3, and the
columns of the tables it writes (one place for what :mod:`~cbf_marl.experiments.paper` runs and
:mod:`~cbf_marl.experiments.paper_report` describes)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cbf_marl.experiments.executors import RunOptions
from cbf_marl.shield import CENTRALIZED

VARIANTS = ("speed_ratio_sum2", "speed_ratio_own", "speed_ratio_own_sum2")
"""Readings of the paper's speed-ratio scheme besides (45) as printed (see :mod:`cbf_marl.schemes`)."""


PAPER_TABLE3 = {
    ("asymmetric", 0.5): 0, ("asymmetric", 1.0): 0, ("asymmetric", 5.0): 0,
    ("speed_ratio", 0.5): 100, ("speed_ratio", 1.0): 100, ("speed_ratio", 5.0): 100,
    ("symmetric", 0.5): 74, ("symmetric", 1.0): 85, ("symmetric", 5.0): 100,
    **{(variant, gamma): 100 for variant in VARIANTS for gamma in (0.5, 1.0, 5.0)},
}  # fmt: skip
"""Table 3 of the paper: episodes with any no-solution out of 100 (each speed-ratio reading is
compared with the paper's speed-ratio column)."""


SCHEMES = ("asymmetric", "speed_ratio", "symmetric", *VARIANTS, "need_share", CENTRALIZED)
"""Table 3's columns: the paper's three schemes, the speed-ratio readings, this library's
always-feasible ``need_share`` split (docs/liveness.md) and the centralized QP (the reference of the
cost of decentralization; the last two not in the paper)."""


SAMPLED_SCHEMES = ("asymmetric", "speed_ratio", "symmetric", "need_share", CENTRALIZED)
"""Table 3's columns run again with the sampled-data rows (10-D): the paper's three, ``need_share``
and the centralized QP."""


PERTURBATION_SIZES = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.02)
"""Initial perturbation stds (m and m/s) of the sweep for the symmetric column."""


ROBOT_EFFECTS: tuple[dict[str, float], ...] = (
    {}, {"control_delay": 1}, {"control_delay": 2}, {"control_delay": 3},
    {"actuator_lag": 0.1}, {"actuator_lag": 0.3}, {"actuator_lag": 0.5},
    {"input_limit": 0.1}, {"input_limit": 0.05}, {"input_limit": 0.02},
)  # fmt: skip
"""What real robots add, swept in ``robot_experiment`` one at a time (delay in 0.1 s steps, lag in s,
saturation in m/s^2)."""


NOISE_LEVELS = (0.0, 0.01, 0.03, 0.1)
"""Sensing-noise std on relative positions (m) swept in ``robot_experiment`` (velocity: twice it, m/s)."""


GAMMAS = (0.5, 1.0, 5.0)


TABLE3_MD_COLUMNS = ["scheme", "condition", "gamma", "trials", "no_solution_episodes", "no_solution_95",
                     "paper_no_solution_episodes", "paper_outside_95", "infeasible_step_fraction", "min_distance",
                     "collisions", "success_rate", "mean_correction", "pair_violation_fraction", "cost_ratio_median",
                     "cost_ratio_p90"]  # fmt: skip


TABLE3_COLUMNS = ["scheme", "condition", "gamma", "trials", "no_solution_episodes", "no_solution_low",
                  "no_solution_high", "paper_no_solution_episodes", "paper_outside_95", "infeasible_step_fraction",
                  "min_distance", "collisions", "collision_episodes", "collision_episodes_low",
                  "collision_episodes_high", "min_centralized_margin", "min_decentralized_margin", "success_rate",
                  "success_low", "success_high", "mean_correction", "pair_violation_fraction", "cost_ratio_median",
                  "cost_ratio_p90", "needless_fraction", "cost_steps", "seeds"]  # fmt: skip


COST_COLUMNS = ["scheme", "condition", "gamma", "trials", "cost_steps", "comparable_steps", "cost_ratio_median",
                "cost_ratio_p90", "needless_fraction", "pair_violation_fraction"]  # fmt: skip
"""Counts come with 95 % Wilson intervals (``_low``/``_high``, in episodes; success as a rate)."""


@dataclass
class ReproduceConfig:
    """What :func:`reproduce` runs.

    Attributes:
        out: output folder.
        trials: Table 3 episodes per configuration (the paper: 100).
        seed: first seed; Table 3 uses seeds ``seed .. seed + trials - 1`` for every
            configuration, so schemes are compared on the same initial states.
        gammas, schemes: Table 3's grid (the paper's continuous-time rows (10), as printed).
        sampled_schemes: the columns Table 3 runs again with the sampled-data rows (10-D) for the
            step's ``dt`` (condition ``"sampled"``; empty: none).
        sweep: run the sensitivity sweep (over ``sweep_schemes``) and the perturbation sweep.
        sweep_trials: episodes per sweep cell.
        radii, perturbations: the sweep's circle radii (m) and initial perturbation sizes (std
            of positions in m and of velocities in m/s).
        perturbation_sizes, perturbation_trials: the symmetric column's sweep over the size and
            distribution of the initial perturbation (with ``sweep``), episodes per cell.
        progress: show progress bars.
        cost_every: Table 3 measures the cost of decentralization on every this many steps of
            each episode (from its first; 0: never): the centralized QP solved on the side.
        run: how the episodes run (:class:`~cbf_marl.experiments.executors.RunOptions`: executor,
            workers, compute, chunk size, resume, overwrite). Chunk ``c`` takes its seeds from the
            ``c``-th child of ``SeedSequence(seed)``, the same for every configuration, so schemes
            and gammas see the same initial states; checkpoints go to ``out/chunks``.
    """

    out: Path = Path("results")
    trials: int = 100
    seed: int = 0
    gammas: Sequence[float] = GAMMAS
    schemes: Sequence[str] = SCHEMES
    sampled_schemes: Sequence[str] = SAMPLED_SCHEMES
    sweep: bool = True
    sweep_schemes: Sequence[str] = ("asymmetric", "speed_ratio", "symmetric")
    sweep_trials: int = 20
    radii: Sequence[float] = (0.5, 1.0, 2.0)
    perturbations: Sequence[float] = (0.001, 0.01, 0.05)
    perturbation_sizes: Sequence[float] = PERTURBATION_SIZES
    perturbation_trials: int = 50
    progress: bool = True
    cost_every: int = 4
    run: RunOptions = field(default_factory=RunOptions)

    @classmethod
    def quick(cls, **changes) -> ReproduceConfig:
        """The README's quick setting: 10 trials, 3 per sweep cell, 5 per perturbation cell, the
        cost of decentralization on every 8th step, the sampled-data rows for the asymmetric
        scheme only (the centralized QP's, the slowest column, in the full run)."""
        quick = {"trials": 10, "sweep_trials": 3, "perturbation_trials": 5, "cost_every": 8}
        return cls(**{**quick, "sampled_schemes": ("asymmetric",), **changes})
