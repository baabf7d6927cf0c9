"""Batched episode runs, the paper's reproduction, evaluation of policies and sweeps."""

from cbf_marl.experiments.evaluation import EVAL_COLUMNS, evaluate
from cbf_marl.experiments.runner import EpisodeBatch, run_episodes

__all__ = ["EVAL_COLUMNS", "EpisodeBatch", "evaluate", "run_episodes"]
