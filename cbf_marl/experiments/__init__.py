"""Batched episode runs, the paper's reproduction and sweeps."""

from cbf_marl.experiments.runner import EpisodeBatch, run_episodes

__all__ = ["EpisodeBatch", "run_episodes"]
