"""Training stable-baselines3 policies behind the CBF shield, and evaluating policies.

Needs the ``train`` extra (stable-baselines3, torch, tensorboard) for :func:`train` and learned
policies; :func:`evaluate` with ``"pd"`` or ``"random"`` works without it.
"""

from cbf_marl.train.evaluate import EVAL_COLUMNS, evaluate, load_policy
from cbf_marl.train.training import TrainConfig, train

__all__ = ["EVAL_COLUMNS", "TrainConfig", "evaluate", "load_policy", "train"]
