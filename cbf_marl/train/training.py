"""``cbf_marl.train.train``: PPO (or SAC) with parameter sharing behind the CBF shield."""

from __future__ import annotations

import dataclasses
import json
import random
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cbf_marl._validation import check_choice
from cbf_marl.errors import InvalidArgumentError, MissingDependencyError
from cbf_marl.scenarios import make_scenario
from cbf_marl.shield import filter_schemes

ALGOS = ("ppo", "sac")


@dataclass
class TrainConfig:
    """Everything a training run depends on (written to ``config.json`` beside the model).

    Attributes:
        algo: ``"ppo"`` or ``"sac"``.
        scheme: shield scheme during training; ``"none"`` trains without the shield.
        scenario: scenario name.
        gamma: the CBF's gamma (None: the scenario's).
        n_agents: robots (None: the scenario's).
        timesteps: total robot-steps of experience (SB3 ``total_timesteps``).
        seed: seeds Python, numpy, torch and the envs.
        n_envs: rendezvous envs stepped together (slots = n_envs x n_agents).
        action_bound: bound of the policy's actions (nominal inputs).
        learning_rate: optimizer step size.
        n_steps: PPO rollout length per slot.
        batch_size: minibatch size.
        out: output folder (``model.zip``, ``config.json``, ``tb/``).
        progress_bar: show SB3's progress bar.
        compute: ``"auto"``, ``"numpy"`` or ``"numba"`` for the shielded engine.
        discrete_time: the shield's sampled-data rows for the scenario's ``dt`` (default) or,
            False, the paper's continuous-time rows.
        liveness: the shield's liveness method during training (:mod:`cbf_marl.liveness`).
        intervention_penalty: the shield-aware reward: each robot's reward loses this times
            ``|u - u_nom|^2``, the shield's squared correction of its action (0: the task's reward).
        checkpoint_every: save the model (weights, optimizer, step count) to
            ``out/checkpoints/`` about every this many robot-steps (SB3's ``CheckpointCallback``,
            rounded to whole vector steps); 0: never.
        resume: continue from the newest checkpoint in ``out/checkpoints/`` (a run that was
            killed) instead of starting again; the same other options are needed.
    """

    algo: str = "ppo"
    scheme: str = "asymmetric"
    scenario: str = "paper_2d"
    gamma: float | None = None
    n_agents: int | None = None
    timesteps: int = 200_000
    seed: int = 0
    n_envs: int = 4
    action_bound: float = 2.0
    learning_rate: float = 3e-4
    n_steps: int = 128
    batch_size: int = 1024
    out: str = "runs/ppo"
    progress_bar: bool = False
    compute: str = "auto"
    discrete_time: bool = True
    liveness: str = "none"
    intervention_penalty: float = 0.0
    checkpoint_every: int = 50_000
    resume: bool = False

    def __post_init__(self) -> None:
        check_choice("algo", self.algo, ALGOS)
        check_choice("scheme", self.scheme, filter_schemes())
        if self.timesteps < 1:
            raise InvalidArgumentError(f"timesteps must be >= 1, got {self.timesteps}")

    def make_scenario(self):
        changes = {}
        if self.gamma is not None:
            changes["gamma"] = self.gamma
        if self.n_agents is not None:
            changes["n_agents"] = self.n_agents
        return make_scenario(self.scenario, **changes)


def seed_everything(seed: int) -> None:
    """Seed Python's ``random``, numpy's global generator and torch in one place."""
    import torch

    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 (seeds libraries that still use the global generator)
    torch.manual_seed(seed)


def make_vec_env(config: TrainConfig):
    """The monitored, seeded training VecEnv of ``config``."""
    from stable_baselines3.common.vec_env import VecMonitor

    from cbf_marl.train.vec_env import RendezvousVecEnv

    venv = RendezvousVecEnv(
        config.make_scenario(),
        config.n_envs,
        scheme=config.scheme,
        action_bound=config.action_bound,
        compute=config.compute,
        discrete_time=config.discrete_time,
        intervention_penalty=config.intervention_penalty,
        liveness=config.liveness,
    )
    venv.seed(config.seed)
    return VecMonitor(venv)


def latest_checkpoint(folder: Path) -> Path | None:
    """The newest complete ``model_<steps>_steps.zip`` SB3's ``CheckpointCallback`` wrote in
    ``folder`` (the most steps), or None. SB3 writes a checkpoint in place, so a run killed while
    writing one leaves it truncated: such a file is skipped (named on stderr) for the one before.

    Complete means a readable zip with SB3's ``data`` and ``policy.pth`` members: a file cut off
    after ``policy.pth`` (itself a zip, stored) ends in that inner archive's directory, which
    reads as a valid zip of the policy's tensors, without ``data``."""
    found = []
    for path in folder.glob("model_*_steps.zip"):
        middle = path.stem[len("model_") : -len("_steps")]
        if middle.isdigit():
            found.append((int(middle), path))
    for _, path in sorted(found, reverse=True):
        try:
            with zipfile.ZipFile(path) as archive:
                if {"data", "policy.pth"} <= set(archive.namelist()) and archive.testzip() is None:
                    return path
        except (zipfile.BadZipFile, OSError):
            pass
        print(f"cbf-marl: checkpoint {path} is incomplete (a run killed while writing it); using the one before",
              file=sys.stderr)  # fmt: skip
    return None


def train(config: TrainConfig | None = None, **overrides) -> Path:
    """Train a shared policy for every robot; returns the path of ``model.zip``.

    ``train(timesteps=50_000, scheme="none", out="runs/unshielded")`` and
    ``train(TrainConfig(...))`` both work. Writes ``model.zip``, ``config.json`` and
    TensorBoard logs under ``tb/`` in ``config.out``.
    """
    config = dataclasses.replace(config or TrainConfig(), **overrides)
    try:
        from stable_baselines3 import PPO, SAC
    except ImportError as error:
        raise MissingDependencyError("training needs stable-baselines3 and torch", extra="train") from error

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    seed_everything(config.seed)
    venv = make_vec_env(config)
    checkpoints = out / "checkpoints"
    start = latest_checkpoint(checkpoints) if config.resume else None
    if config.resume and start is None:
        raise InvalidArgumentError(
            f"--resume: no checkpoint in {checkpoints} (a run saves one every checkpoint_every steps)"
        )
    common: dict[str, Any] = {
        "seed": config.seed,
        "verbose": 0,
        "tensorboard_log": str(out / "tb"),
        "device": "cpu",
        "learning_rate": config.learning_rate,
    }
    model: Any
    algorithm = PPO if config.algo == "ppo" else SAC
    if start is not None:
        model = algorithm.load(start, env=venv, device="cpu", tensorboard_log=str(out / "tb"))
    elif config.algo == "ppo":
        model = PPO("MlpPolicy", venv, n_steps=config.n_steps, batch_size=config.batch_size, **common)
    else:
        model = SAC("MlpPolicy", venv, batch_size=config.batch_size, **common)
    # SB3 counts whole rollouts (PPO: n_steps x slots) or whole vector steps (SAC: slots): round
    # up to them, so that the progress bar's total is what runs
    unit = venv.num_envs * (config.n_steps if config.algo == "ppo" else 1)
    total = -(-config.timesteps // unit) * unit
    if total != config.timesteps and config.progress_bar:
        print(f"cbf-marl train: {total:,} robot-steps (timesteps rounded up to whole rollouts of {unit:,})")
    callbacks = []
    if config.checkpoint_every:
        from stable_baselines3.common.callbacks import CheckpointCallback

        every = max(1, config.checkpoint_every // venv.num_envs)  # the callback counts vector steps
        callbacks.append(CheckpointCallback(every, str(checkpoints), name_prefix="model"))
    record = dataclasses.asdict(config)
    record["scenario_params"] = dataclasses.asdict(config.make_scenario())  # numbers stay numbers
    (out / "config.json").write_text(json.dumps(record, indent=2) + "\n")  # before learning: a killed run has it
    remaining = total - (model.num_timesteps if start is not None else 0)
    if remaining > 0:
        model.learn(
            total_timesteps=remaining,
            callback=callbacks,
            progress_bar=config.progress_bar,
            tb_log_name=f"rendezvous_v0__{config.algo}__{config.scheme}__{config.seed}",
            reset_num_timesteps=start is None,
        )
    path = out / "model.zip"
    model.save(path)
    return path
