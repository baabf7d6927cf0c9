"""PD, random and learned policies under every scheme: ``cbf-marl evaluate``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cbf_marl.errors import InvalidArgumentError
from cbf_marl.experiments.executors import Chunk, RunOptions, concatenate, episode_chunks
from cbf_marl.experiments.tables import write_csv
from cbf_marl.liveness import cells as liveness_cells
from cbf_marl.scenarios import make_scenario

EVAL_COLUMNS = ["policy", "scheme", "liveness", "gamma", "episodes", "no_solution_episodes", "infeasible_step_fraction",
                "collisions", "min_distance", "success_rate", "time_to_rendezvous", "mean_correction",
                "mean_return", "pair_violation_fraction", "cost_ratio_median", "cost_ratio_p90",
                "needless_fraction"]  # fmt: skip


def evaluate(
    policies: Sequence[str] = ("pd",),
    schemes: Sequence[str] = ("asymmetric",),
    gammas: Sequence[float | None] = (None,),
    *,
    episodes: int = 20,
    seed: int = 0,
    scenario: str = "paper_2d",
    out: str | Path | None = None,
    run: RunOptions | None = None,
    checkpoint_dir: str | Path | None = None,
    liveness: Sequence[str] = ("none",),
    discrete_time: bool = True,
    **run_kwargs,
) -> list[dict]:
    """One row per policy x scheme x gamma, each over ``episodes`` seeded episodes.

    Args:
        policies: ``"pd"``, ``"random"`` (uniform in [-2, 2]^2) or paths of saved SB3 models.
        schemes: filter schemes, ``"none"`` included.
        gammas: CBF gammas (None: the scenario's).
        episodes: episodes per row, in chunks of ``chunk_size``; chunk ``c`` takes its seeds from
            the ``c``-th child of ``SeedSequence(seed)``, the same for every row.
        scenario: scenario name.
        out: optional CSV path.
        run: how the episodes run (:class:`~cbf_marl.experiments.executors.RunOptions`:
            executor, workers, compute, chunk size, resume, overwrite; default local on every CPU).
        checkpoint_dir: write chunks there as they finish (see :func:`run_chunks`).
        liveness: liveness methods (:mod:`cbf_marl.liveness`): each filter scheme but the
            centralized QP runs with each (rows say which); ``"none"`` and ``"centralized"`` as they are.
        discrete_time: the sampled-data rows for the scenario's ``dt`` (default) or, False, the
            paper's continuous-time rows (:func:`cbf_marl.shield.sampled_params`).
        run_kwargs: more :func:`~cbf_marl.experiments.run_episodes` arguments (``neighbors``,
            ``u_max``, ``cost_every``, ...).

    Returns:
        Rows with :data:`EVAL_COLUMNS`: episodes with any no-solution, the fraction of
        infeasible robot-steps, collisions (pairs closer than r_s at any time of a step, to
        round-off), the minimum distance (between the samples too), the rendezvous success rate,
        the mean time to rendezvous of successful episodes (NaN if none), the mean correction
        ``|u - u_nom|``, the mean return per robot,
        the fraction of steps whose inputs broke (10) for some pair, and with
        ``cost_every=k`` in ``run_kwargs`` the cost of decentralization (median and 90th
        percentile of the scheme's total correction over the centralized QP's on every k-th
        step, and the fraction of those steps where only the scheme corrected; NaN without).
    """
    run = run or RunOptions()
    if "compute" in run_kwargs:
        raise InvalidArgumentError(
            "evaluate: pass compute in run=RunOptions(compute=...), not as a run_episodes argument"
        )
    run_kwargs = {"compute": run.compute, "discrete_time": bool(discrete_time), **run_kwargs}
    seeds = episode_chunks(seed, episodes, run.chunk_size)
    n_chunks = len(seeds)
    configs: list[tuple[str, str, str, float, str]] = []
    chunks: list[Chunk] = []
    cells = liveness_cells(schemes, liveness)
    for name in policies:
        for gamma in gammas:
            changes = {} if gamma is None else {"gamma": float(gamma)}
            for scheme, method in cells:
                tag = f"{len(configs):03d}"
                configs.append((name, scheme, method, make_scenario(scenario, **changes).cbf.gamma, tag))
                kwargs = run_kwargs if method == "none" else {**run_kwargs, "liveness": method}
                chunks += [Chunk(key=f"eval__{tag}__{c:03d}", scenario=scenario, scheme=scheme, seeds=tuple(seeds[c]),
                                 changes=changes, policy=str(name), run_kwargs=dict(kwargs))
                           for c in range(n_chunks)]  # fmt: skip
    checkpoints = None if checkpoint_dir is None else Path(checkpoint_dir)
    results = run.run(chunks, checkpoints)
    rows = []
    for name, scheme, method, gamma, tag in configs:
        batch = concatenate([results[c.key] for c in chunks if c.key.startswith(f"eval__{tag}__")])  # type: ignore[misc]
        reached = batch.time_to_rendezvous[np.isfinite(batch.time_to_rendezvous)]
        rows.append({
            "policy": str(name), "scheme": scheme, "liveness": method, "gamma": gamma, "episodes": batch.episodes,
            "no_solution_episodes": batch.no_solution_episodes,
            "infeasible_step_fraction": batch.infeasible_step_fraction,
            "collisions": int(batch.collisions.sum()), "min_distance": batch.min_distance,
            "success_rate": float(batch.success.mean()),
            "time_to_rendezvous": float(reached.mean()) if reached.size else float("nan"),
            "mean_correction": float(batch.mean_correction.mean()),
            "mean_return": float(batch.returns.mean()),
            "pair_violation_fraction": batch.pair_violation_fraction,
            "cost_ratio_median": batch.cost_quantile(0.5), "cost_ratio_p90": batch.cost_quantile(0.9),
            "needless_fraction": batch.needless_fraction,
        })  # fmt: skip
    if out is not None:
        write_csv(out, rows, EVAL_COLUMNS)
    return rows
