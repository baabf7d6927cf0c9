"""PD, random and learned policies under every scheme: ``cbf-marl evaluate``."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cbf_marl.errors import InvalidArgumentError
from cbf_marl.experiments.executors import Chunk, RunOptions, concatenate, episode_chunks
from cbf_marl.experiments.tables import wilson_interval, write_csv
from cbf_marl.liveness import cells as liveness_cells
from cbf_marl.scenarios import make_scenario

EVAL_COLUMNS = ["policy", "scenario", "n_agents", "scheme", "liveness", "gamma", "episodes", "no_solution_episodes",
                "no_solution_low", "no_solution_high", "infeasible_step_fraction", "collisions", "collision_episodes",
                "collision_episodes_low", "collision_episodes_high", "min_distance", "success_rate", "success_low",
                "success_high", "time_to_rendezvous", "mean_correction", "mean_return", "pair_violation_fraction",
                "cost_ratio_median", "cost_ratio_p90", "needless_fraction"]  # fmt: skip
"""Counts come with 95 % Wilson intervals: ``no_solution_*`` and ``collision_episodes_*`` in episodes,
``success_*`` as rates (as Table 3)."""

EVAL_MD_COLUMNS = ["policy", "scenario", "n_agents", "scheme", "liveness", "gamma", "episodes", "no_solution_episodes",
                   "no_solution_95", "collision_episodes", "collision_95", "min_distance", "success_rate",
                   "success_95", "time_to_rendezvous", "mean_correction", "mean_return"]  # fmt: skip
"""The columns ``cbf-marl evaluate`` prints, the intervals as ``[low, high]``."""

TRAINED_OPTIONS = ("scenario", "n_agents", "gamma")
"""The scenario options :func:`evaluate` takes from a model's ``config.json`` when not given."""


def trained_setting(policy: str) -> dict:
    """The scenario options (:data:`TRAINED_OPTIONS`) a saved model was trained with, from the
    ``config.json`` that ``cbf-marl train`` writes beside ``model.zip``; ``{}`` for ``"pd"``,
    ``"random"`` or a model without one."""
    if policy in ("pd", "random"):
        return {}
    config = Path(policy).parent / "config.json"
    if not config.is_file():
        return {}
    recorded = json.loads(config.read_text())
    return {key: recorded[key] for key in TRAINED_OPTIONS if recorded.get(key) is not None}


def evaluate(
    policies: Sequence[str] = ("pd",),
    schemes: Sequence[str] = ("asymmetric",),
    gammas: Sequence[float | None] = (None,),
    *,
    episodes: int = 20,
    seed: int = 0,
    scenario: str | None = None,
    n_agents: int | None = None,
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
        gammas: CBF gammas (None: the one a model was trained with, else the scenario's).
        episodes: episodes per row, in chunks of ``chunk_size``; chunk ``c`` takes its seeds from
            the ``c``-th child of ``SeedSequence(seed)``, the same for every row.
        scenario: scenario name; None (default): each model's training scenario
            (:func:`trained_setting`), else ``"paper_2d"``.
        n_agents: robots; None: each model's training count, else the scenario's. So a model is
            evaluated where it was trained unless told otherwise.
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
    configs, chunks = _evaluation_chunks(policies, schemes, gammas, liveness, scenario, n_agents, seeds, run_kwargs)
    results = run.run(chunks, None if checkpoint_dir is None else Path(checkpoint_dir))
    rows = []
    for config in configs:
        tag = config[-1]
        batch = concatenate([results[c.key] for c in chunks if c.key.startswith(f"eval__{tag}__")])  # type: ignore[misc]
        rows.append(_evaluation_row(*config[:-1], batch))
    if out is not None:
        write_csv(out, rows, EVAL_COLUMNS)
    return rows


def _evaluation_chunks(policies, schemes, gammas, liveness, scenario, n_agents, seeds, run_kwargs):
    """Every row's configuration ``(policy, scenario, N, scheme, liveness, gamma, tag)`` and the
    chunks of its episodes (keys ``eval__<tag>__<chunk>``), in row order."""
    configs: list[tuple[str, str, int, str, str, float, str]] = []
    chunks: list[Chunk] = []
    cells = liveness_cells(schemes, liveness)
    for name in policies:
        trained = trained_setting(str(name))
        where = scenario or trained.get("scenario", "paper_2d")
        robots = n_agents if n_agents is not None else trained.get("n_agents")
        for gamma in gammas:
            gamma = trained.get("gamma") if gamma is None else gamma
            changes = {} if gamma is None else {"gamma": float(gamma)}
            if robots is not None:
                changes["n_agents"] = int(robots)
            sc = make_scenario(where, **changes)
            for scheme, method in cells:
                tag = f"{len(configs):03d}"
                configs.append((name, where, sc.n_agents, scheme, method, sc.cbf.gamma, tag))
                kwargs = run_kwargs if method == "none" else {**run_kwargs, "liveness": method}
                chunks += [Chunk(key=f"eval__{tag}__{c:03d}", scenario=where, scheme=scheme, seeds=tuple(part),
                                 changes=changes, policy=str(name), run_kwargs=dict(kwargs))
                           for c, part in enumerate(seeds)]  # fmt: skip
    return configs, chunks


def _evaluation_row(name, where, robots, scheme, method, gamma, batch) -> dict:
    """One row of :data:`EVAL_COLUMNS` from a cell's episodes (``batch``), with Wilson intervals."""
    reached = batch.time_to_rendezvous[np.isfinite(batch.time_to_rendezvous)]
    n = batch.episodes
    no_solution_low, no_solution_high = wilson_interval(batch.no_solution_episodes, n)
    collided = int((batch.collisions > 0).sum())
    collided_low, collided_high = wilson_interval(collided, n)
    success_low, success_high = wilson_interval(int(batch.success.sum()), n)
    return {
        "policy": str(name), "scenario": where, "n_agents": robots, "scheme": scheme, "liveness": method,
        "gamma": gamma, "episodes": n, "no_solution_episodes": batch.no_solution_episodes,
        "no_solution_low": no_solution_low * n, "no_solution_high": no_solution_high * n,
        "infeasible_step_fraction": batch.infeasible_step_fraction,
        "collisions": int(batch.collisions.sum()), "collision_episodes": collided,
        "collision_episodes_low": collided_low * n, "collision_episodes_high": collided_high * n,
        "min_distance": batch.min_distance,
        "success_rate": float(batch.success.mean()), "success_low": success_low, "success_high": success_high,
        "no_solution_95": f"[{no_solution_low * n:.1f}, {no_solution_high * n:.1f}]",
        "collision_95": f"[{collided_low * n:.1f}, {collided_high * n:.1f}]",
        "success_95": f"[{success_low:.2f}, {success_high:.2f}]",
        "time_to_rendezvous": float(reached.mean()) if reached.size else float("nan"),
        "mean_correction": float(batch.mean_correction.mean()),
        "mean_return": float(batch.returns.mean()),
        "pair_violation_fraction": batch.pair_violation_fraction,
        "cost_ratio_median": batch.cost_quantile(0.5), "cost_ratio_p90": batch.cost_quantile(0.9),
        "needless_fraction": batch.needless_fraction,
    }  # fmt: skip
