"""``cbf-marl study``: learned policies compared under every scheme, the train x deploy matrix.

PPO is trained behind each training *arm* (a scheme, optionally with a liveness method or the
shield-aware reward), with several training seeds, in each scenario; then PD and every trained
policy are deployed behind every deploy *cell* (a scheme, optionally with a liveness method) and
evaluated on the same seeded episodes. Rows pool a policy's training seeds (their episodes
together, with 95 % Wilson intervals) and give the spread of the return over them.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cbf_marl import liveness as liveness_module
from cbf_marl._validation import check_count, check_number
from cbf_marl.errors import InvalidArgumentError
from cbf_marl.experiments.evaluation import evaluate
from cbf_marl.experiments.executors import RunOptions
from cbf_marl.experiments.tables import config_record, markdown_table, wilson_interval, write_csv
from cbf_marl.train.training import TrainConfig, train


@dataclass(frozen=True)
class Arm:
    """How a policy is trained: behind ``scheme`` (``"none"``: no shield), with ``liveness``, and
    with the shield-aware reward ``intervention_penalty``."""

    scheme: str
    liveness: str = "none"
    intervention_penalty: float = 0.0

    @property
    def label(self) -> str:
        parts = [self.scheme]
        if self.liveness != "none":
            parts.append(self.liveness)
        if self.intervention_penalty:
            parts.append(f"penalty {self.intervention_penalty:g}")
        return " + ".join(parts)

    @property
    def folder(self) -> str:
        return self.label.replace(" + ", "__").replace(" ", "_")


DEFAULT_ARMS = (
    Arm("none"), Arm("symmetric"), Arm("asymmetric"), Arm("centralized"),
    Arm("asymmetric", "right_hand"), Arm("asymmetric", intervention_penalty=1.0),
)  # fmt: skip
"""The training arms: no shield, the paper's two schemes, the centralized QP, the asymmetric
scheme with the right-hand rule, and with the shield-aware reward (penalty 1)."""

STUDY_COLUMNS = ["scenario", "n_agents", "trained", "deployed", "training_seeds", "episodes", "no_solution_episodes",
                 "no_solution_low", "no_solution_high", "collision_episodes", "collision_episodes_low",
                 "collision_episodes_high", "success_rate", "success_low", "success_high", "time_to_goal",
                 "mean_correction", "return_mean", "return_spread"]  # fmt: skip
"""Per (scenario, trained, deployed): counts pooled over the training seeds' episodes with 95 % Wilson
intervals (in episodes; success as a rate); ``time_to_goal`` the mean over successful episodes (s);
``mean_correction`` the mean ``|u - u_nom|`` (how much the policy leans on the shield);
``return_mean`` / ``return_spread`` the mean and standard deviation over training seeds of the mean
return per robot."""

SEED_COLUMNS = ["scenario", "n_agents", "trained", "training_seed", "deployed", "episodes",
                "no_solution_episodes", "collision_episodes", "success_rate", "time_to_rendezvous", "mean_correction",
                "mean_return"]  # fmt: skip
"""``study_seeds.csv``: every training seed's own row."""

STUDY_MD_COLUMNS = ["scenario", "trained", "deployed", "episodes", "no_solution_95", "collision_95", "success_rate",
                    "success_95", "time_to_goal", "mean_correction", "return_mean", "return_spread"]  # fmt: skip


@dataclass
class StudyConfig:
    """What :func:`study` runs.

    Attributes:
        out: output folder (``runs/`` with every trained model, ``study.csv``, ``.md``, ``.png``,
            ``study_seeds.csv`` per training seed, ``study.json``; checkpoints of the evaluations
            in ``eval_<scenario>.chunks/``).
        scenarios: ``(name, robots)`` pairs (None: the scenario's robots).
        arms: the training arms (:class:`Arm`).
        training_seeds: seeds of the training runs of every arm.
        timesteps: robot-steps of experience per training run.
        deploy_schemes, deploy_liveness: the deploy cells, each scheme with each liveness method
            (:func:`cbf_marl.liveness.cells`: ``none`` and ``centralized`` only as they are).
        episodes: evaluation episodes per (policy, deploy cell), the same seeded episodes for all.
        seed: seed of the ``SeedSequence`` the evaluation episodes come from.
        n_envs: rendezvous envs stepped together in training.
        run: how the evaluation episodes run (executor, workers, compute, resume, overwrite);
            ``resume`` also continues killed training runs from their checkpoints.
    """

    out: Path = Path("results/study")
    scenarios: Sequence[tuple[str, int | None]] = (("paper_2d", None), ("antipodal_swap", 8))
    arms: Sequence[Arm] = DEFAULT_ARMS
    training_seeds: Sequence[int] = (0, 1, 2)
    timesteps: int = 200_000
    deploy_schemes: Sequence[str] = ("none", "symmetric", "asymmetric", "centralized")
    deploy_liveness: Sequence[str] = ("none", "right_hand")
    episodes: int = 100
    seed: int = 0
    n_envs: int = 4
    run: RunOptions = field(default_factory=RunOptions)

    @classmethod
    def quick(cls, **changes) -> StudyConfig:
        """The quick setting (minutes on 2 cores): 1,536 robot-steps of training per run, one
        training seed, the paper's two schemes and no shield as arms, 5 evaluation episodes."""
        quick = {
            "timesteps": 1_536, "training_seeds": (0,), "episodes": 5, "n_envs": 2,
            "arms": (Arm("none"), Arm("symmetric"), Arm("asymmetric")), "deploy_liveness": ("none",),
        }  # fmt: skip
        return cls(**{**quick, **changes})

    def __post_init__(self) -> None:
        check_count("timesteps", self.timesteps, 1)
        check_count("episodes", self.episodes, 1)
        if not self.arms or not self.training_seeds or not self.scenarios:
            raise InvalidArgumentError("study: arms, training_seeds and scenarios must not be empty")
        for arm in self.arms:
            liveness_module.get(arm.liveness)
            check_number("intervention_penalty", arm.intervention_penalty, minimum=0.0)


def _train_all(config: StudyConfig, progress) -> dict[tuple[str, str, int], Path]:
    """Every training run, in ``out/runs/<scenario>/<arm>/seed<k>/``; a finished one (its
    ``model.zip``) is kept, a killed one continues from its checkpoint with ``run.resume``."""
    models = {}
    for name, robots in config.scenarios:
        for arm in config.arms:
            for seed in config.training_seeds:
                folder = Path(config.out) / "runs" / name / arm.folder / f"seed{seed}"
                model = folder / "model.zip"
                if not model.exists() or config.run.overwrite:
                    started = time.perf_counter()
                    resume = config.run.resume and (folder / "checkpoints").is_dir() and not config.run.overwrite
                    train(
                        TrainConfig(
                            scheme=arm.scheme, liveness=arm.liveness, intervention_penalty=arm.intervention_penalty,
                            scenario=name, n_agents=robots, timesteps=config.timesteps, seed=seed,
                            n_envs=config.n_envs, out=str(folder), compute=config.run.compute, resume=resume,
                            checkpoint_every=max(config.timesteps // 10, 1),
                        )
                    )  # fmt: skip
                    progress(f"trained {name} / {arm.label} / seed {seed} in {time.perf_counter() - started:.1f} s")
                models[(name, arm.label, seed)] = model
    return models


def _pooled(rows: list[dict]) -> dict:
    """One study row from the evaluation rows of a policy's training seeds (same deploy cell)."""
    n = sum(r["episodes"] for r in rows)
    no_solution = sum(r["no_solution_episodes"] for r in rows)
    collided = sum(r["collision_episodes"] for r in rows)
    successes = int(round(sum(r["success_rate"] * r["episodes"] for r in rows)))
    times = [(r["time_to_rendezvous"], r["success_rate"] * r["episodes"]) for r in rows if r["success_rate"] > 0]
    weight = sum(w for _, w in times)
    returns = np.array([r["mean_return"] for r in rows])
    low, high = wilson_interval(no_solution, n)
    c_low, c_high = wilson_interval(collided, n)
    s_low, s_high = wilson_interval(successes, n)
    return {
        "training_seeds": len(rows), "episodes": n,
        "no_solution_episodes": no_solution, "no_solution_low": low * n, "no_solution_high": high * n,
        "no_solution_95": f"[{low * n:.1f}, {high * n:.1f}]",
        "collision_episodes": collided, "collision_episodes_low": c_low * n, "collision_episodes_high": c_high * n,
        "collision_95": f"[{c_low * n:.1f}, {c_high * n:.1f}]",
        "success_rate": successes / n, "success_low": s_low, "success_high": s_high,
        "success_95": f"[{s_low:.2f}, {s_high:.2f}]",
        "time_to_goal": sum(t * w for t, w in times) / weight if weight else float("nan"),
        "mean_correction": float(np.mean([r["mean_correction"] for r in rows])),
        "return_mean": float(returns.mean()), "return_spread": float(returns.std()),
    }  # fmt: skip


def _deployed(row: dict) -> str:
    return row["scheme"] if row["liveness"] == "none" else f"{row['scheme']} + {row['liveness']}"


def study(config: StudyConfig | None = None, *, progress=print) -> list[dict]:
    """Train every arm, evaluate PD and every trained policy behind every deploy cell, write the
    tables and the figure to ``config.out``; returns the study rows (:data:`STUDY_COLUMNS`)."""
    config = config or StudyConfig()
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    models = _train_all(config, progress)
    trained_in = time.perf_counter() - started
    rows: list[dict] = []
    per_seed: list[dict] = []
    for name, robots in config.scenarios:
        runs = [(arm.label, seed) for arm in config.arms for seed in config.training_seeds]
        labels: dict[str, tuple[str, int | None]] = {"pd": ("PD (not learned)", None)}
        labels |= {str(models[(name, arm, seed)]): (arm, seed) for arm, seed in runs}
        policies = list(labels)
        evaluated = evaluate(
            policies, config.deploy_schemes, episodes=config.episodes, seed=config.seed, scenario=name,
            n_agents=robots, run=config.run, checkpoint_dir=out / f"eval_{name}.chunks",
            liveness=config.deploy_liveness,
        )  # fmt: skip
        groups: dict[tuple[str, str], list[dict]] = {}
        for row in evaluated:
            trained, seed = labels[row["policy"]]
            per_seed.append({**row, "trained": trained, "training_seed": seed, "deployed": _deployed(row)})
            groups.setdefault((trained, _deployed(row)), []).append(row)
        for (trained, deployed), group in groups.items():
            rows.append({"scenario": name, "n_agents": group[0]["n_agents"], "trained": trained, "deployed": deployed}
                        | _pooled(group))  # fmt: skip
        progress(f"evaluated {len(policies)} policies behind {len({d for _, d in groups})} cells in {name}")
    elapsed = time.perf_counter() - started
    write_csv(out / "study.csv", rows, STUDY_COLUMNS)
    write_csv(out / "study_seeds.csv", per_seed, SEED_COLUMNS)
    (out / "study.md").write_text(_markdown(rows, config, trained_in, elapsed))
    (out / "study.json").write_text(
        json.dumps({"config": config_record(config), "training_s": trained_in, "total_s": elapsed}, indent=2) + "\n"
    )
    plot_study(rows, out / "study.png")
    return rows


def _markdown(rows: list[dict], config: StudyConfig, trained_in: float, elapsed: float) -> str:
    arms = ", ".join(arm.label for arm in config.arms)
    return "\n".join([
        "# Learned policies under every scheme (train x deploy)",
        "",
        f"PPO ({config.timesteps:,} robot-steps per run, training seeds {list(config.training_seeds)}) trained behind: "
        f"{arms}; PD and every trained policy deployed behind every cell, {config.episodes} episodes per policy "
        f"and cell (seeds from SeedSequence({config.seed}), the same episodes for every policy). Rows pool a "
        "policy's training seeds; intervals are 95 % Wilson intervals (no-solution and collision episodes in "
        f"episodes, success as a rate). Training {trained_in:.0f} s, all {elapsed:.0f} s.",
        "",
        markdown_table(rows, STUDY_MD_COLUMNS),
        "",
        "![success and no-solution rate per train x deploy cell](study.png)",
        "",
    ])  # fmt: skip


def plot_study(rows: list[dict], path: Path) -> None:
    """Success and no-solution rate (with their 95 % intervals) of every train x deploy cell,
    one row of panels per scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    fig, axes = plt.subplots(len(scenarios), 2, figsize=(14, 4.2 * len(scenarios)), squeeze=False)
    for k, name in enumerate(scenarios):
        mine = [r for r in rows if r["scenario"] == name]
        trained = list(dict.fromkeys(r["trained"] for r in mine))
        deployed = list(dict.fromkeys(r["deployed"] for r in mine))
        width = 0.8 / len(deployed)
        for panel, (key, low, high, title) in enumerate(
            [("success_rate", "success_low", "success_high", "success"),
             ("no_solution_episodes", "no_solution_low", "no_solution_high", "no-solution episodes (rate)")]
        ):  # fmt: skip
            ax = axes[k, panel]
            for d, cell in enumerate(deployed):
                xs, ys, lows, highs = [], [], [], []
                for t, arm in enumerate(trained):
                    row = next(r for r in mine if r["trained"] == arm and r["deployed"] == cell)
                    scale = 1.0 if panel == 0 else 1.0 / row["episodes"]
                    xs.append(t + (d - (len(deployed) - 1) / 2) * width)
                    ys.append(row[key] * scale)
                    lows.append(row[key] * scale - row[low] * scale)
                    highs.append(row[high] * scale - row[key] * scale)
                ax.bar(xs, ys, width, yerr=[lows, highs], capsize=2, label=f"deployed: {cell}")
            ax.set_xticks(range(len(trained)), trained, rotation=20, ha="right", fontsize=8)
            ax.set_ylim(0, 1.05)
            ax.set_title(f"{name}: {title}")
            if panel == 0:
                ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
