"""``cbf_marl.train.evaluate``: PD, random and learned policies under every scheme."""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from cbf_marl.experiments.runner import run_episodes
from cbf_marl.policies import RandomPolicy
from cbf_marl.scenarios import make_scenario

EVAL_COLUMNS = ["policy", "scheme", "gamma", "episodes", "no_solution_episodes", "infeasible_step_fraction",
                "collisions", "min_distance", "success_rate", "time_to_rendezvous", "mean_correction",
                "mean_return"]  # fmt: skip


def load_policy(path: str | Path) -> Callable[[np.ndarray], np.ndarray]:
    """A batched policy ``(..., obs_dim) -> (..., 2)`` from a saved SB3 model (deterministic)."""
    path = Path(path)
    config_path = path.parent / "config.json"
    algo = json.loads(config_path.read_text())["algo"] if config_path.exists() else "ppo"
    from stable_baselines3 import PPO, SAC

    model = (PPO if algo == "ppo" else SAC).load(path, device="cpu")

    def policy(observations: np.ndarray) -> np.ndarray:
        flat = observations.reshape(-1, observations.shape[-1])
        actions, _ = model.predict(flat, deterministic=True)
        return np.asarray(actions, dtype=np.float64).reshape(*observations.shape[:-1], 2)

    return policy


def _policy(name: str, scenario, seed: int) -> Callable[[np.ndarray], np.ndarray] | None:
    if name == "pd":
        return None  # the scenario's PD on the true state (run_episodes' default)
    if name == "random":
        return RandomPolicy(bound=2.0, seed=seed)
    return load_policy(name)


def evaluate(
    policies: Sequence[str] = ("pd",),
    schemes: Sequence[str] = ("asymmetric",),
    gammas: Sequence[float | None] = (None,),
    *,
    episodes: int = 20,
    seed: int = 0,
    scenario: str = "paper_2d",
    out: str | Path | None = None,
    **run_kwargs,
) -> list[dict]:
    """One row per policy x scheme x gamma, each over ``episodes`` seeded episodes.

    Args:
        policies: ``"pd"``, ``"random"`` (uniform in [-2, 2]^2) or paths of saved SB3 models.
        schemes: filter schemes, ``"none"`` included.
        gammas: CBF gammas (None: the scenario's).
        episodes: episodes per row; seeds ``seed .. seed + episodes - 1`` for every row.
        scenario: scenario name.
        out: optional CSV path.
        run_kwargs: more :func:`~cbf_marl.experiments.run_episodes` arguments.

    Returns:
        Rows with :data:`EVAL_COLUMNS`: episodes with any no-solution, the fraction of
        infeasible robot-steps, collisions (pairs closer than r_s - 1e-6 m), the minimum
        distance, the rendezvous success rate, the mean time to rendezvous of successful
        episodes (NaN if none), the mean correction ``|u - u_nom|`` and the mean return per robot.
    """
    seeds = np.arange(seed, seed + episodes)
    rows = []
    for name in policies:
        for gamma in gammas:
            sc = make_scenario(scenario) if gamma is None else make_scenario(scenario, gamma=float(gamma))
            for scheme in schemes:
                batch = run_episodes(sc, scheme, seeds=seeds, policy=_policy(name, sc, seed), **run_kwargs)
                reached = batch.time_to_rendezvous[np.isfinite(batch.time_to_rendezvous)]
                rows.append({
                    "policy": name, "scheme": scheme, "gamma": sc.cbf.gamma, "episodes": batch.episodes,
                    "no_solution_episodes": batch.no_solution_episodes,
                    "infeasible_step_fraction": batch.infeasible_step_fraction,
                    "collisions": int(batch.collisions.sum()), "min_distance": batch.min_distance,
                    "success_rate": float(batch.success.mean()),
                    "time_to_rendezvous": float(reached.mean()) if reached.size else float("nan"),
                    "mean_correction": float(batch.mean_correction.mean()),
                    "mean_return": float(batch.returns.mean()),
                })  # fmt: skip
    if out is not None:
        with Path(out).open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=EVAL_COLUMNS)
            writer.writeheader()
            writer.writerows(rows)
    return rows
