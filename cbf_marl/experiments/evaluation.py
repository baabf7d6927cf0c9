"""PD, random and learned policies under every scheme: ``cbf-marl evaluate``."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cbf_marl.experiments.executors import Chunk, concatenate, episode_chunks, make_executor, run_chunks
from cbf_marl.experiments.tables import write_csv
from cbf_marl.scenarios import make_scenario

EVAL_COLUMNS = ["policy", "scheme", "gamma", "episodes", "no_solution_episodes", "infeasible_step_fraction",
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
    executor: str = "local",
    ray_address: str | None = None,
    workers: int | None = None,
    chunk_size: int = 25,
    checkpoint_dir: str | Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    backend: str | None = None,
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
        executor, ray_address: where chunks run, ``"local"`` or ``"ray"`` (see
            :mod:`cbf_marl.experiments.executors`).
        workers: processes of the local executor (None: every CPU this process may use; 1:
            in this process).
        checkpoint_dir, resume, overwrite: write chunks there as they finish; with ``resume`` keep
            those already there, with ``overwrite`` discard them (see :func:`run_chunks`).
        backend: deprecated name of ``executor``.
        run_kwargs: more :func:`~cbf_marl.experiments.run_episodes` arguments (``compute``,
            ``neighbors``, ``u_max``, ...).

    Returns:
        Rows with :data:`EVAL_COLUMNS`: episodes with any no-solution, the fraction of
        infeasible robot-steps, collisions (pairs closer than r_s - 1e-6 m), the minimum
        distance, the rendezvous success rate, the mean time to rendezvous of successful
        episodes (NaN if none), the mean correction ``|u - u_nom|``, the mean return per robot,
        the fraction of steps whose inputs broke (10) for some pair, and with
        ``cost_every=k`` in ``run_kwargs`` the cost of decentralization (median and 90th
        percentile of the scheme's total correction over the centralized QP's on every k-th
        step, and the fraction of those steps where only the scheme corrected; NaN without).
    """
    if backend is not None:
        warnings.warn("evaluate(backend=...) is now evaluate(executor=...)", DeprecationWarning, stacklevel=2)
        executor = backend
    seeds = episode_chunks(seed, episodes, chunk_size)
    n_chunks = len(seeds)
    configs: list[tuple[str, str, float, str]] = []
    chunks: list[Chunk] = []
    for name in policies:
        for gamma in gammas:
            changes = {} if gamma is None else {"gamma": float(gamma)}
            for scheme in schemes:
                tag = f"{len(configs):03d}"
                configs.append((name, scheme, make_scenario(scenario, **changes).cbf.gamma, tag))
                chunks += [Chunk(key=f"eval__{tag}__{c:03d}", scenario=scenario, scheme=scheme, seeds=tuple(seeds[c]),
                                 changes=changes, policy=str(name), run_kwargs=dict(run_kwargs))
                           for c in range(n_chunks)]  # fmt: skip
    checkpoints = None if checkpoint_dir is None else Path(checkpoint_dir)
    runner = make_executor(executor, ray_address, workers=workers)
    results = run_chunks(chunks, runner, checkpoint_dir=checkpoints, resume=resume, overwrite=overwrite)
    rows = []
    for name, scheme, gamma, tag in configs:
        batch = concatenate([results[c.key] for c in chunks if c.key.startswith(f"eval__{tag}__")])  # type: ignore[misc]
        reached = batch.time_to_rendezvous[np.isfinite(batch.time_to_rendezvous)]
        rows.append({
            "policy": str(name), "scheme": scheme, "gamma": gamma, "episodes": batch.episodes,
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
