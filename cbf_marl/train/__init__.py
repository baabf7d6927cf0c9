"""Training stable-baselines3 policies behind the CBF shield.

Needs the ``train`` extra (stable-baselines3, torch, tensorboard). :func:`evaluate` and
:func:`load_policy` live in :mod:`cbf_marl.experiments.evaluation` and :mod:`cbf_marl.policies`
(layers point one way: policies, then experiments, then training) and are re-exported here.
"""

from cbf_marl.experiments.evaluation import EVAL_COLUMNS, evaluate
from cbf_marl.policies import load_policy
from cbf_marl.train.supersuit import seedable
from cbf_marl.train.training import TrainConfig, train

__all__ = ["EVAL_COLUMNS", "TrainConfig", "evaluate", "load_policy", "seedable", "train"]
