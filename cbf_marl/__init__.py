"""cbf-marl: decentralized control barrier function safety filters for multi-robot rendezvous.

Implements the symmetric, speed-ratio and asymmetric decentralized CBFs of Etchu, Origane and
Kurabayashi, "Asymmetric Design of Control Barrier Function for Multiagent Autonomous Robotic
Systems", with a batched exact QP solver, a PettingZoo rendezvous environment and a
``SafetyFilter`` wrapper.
"""

from __future__ import annotations

from cbf_marl import cbf, centralized, qp, schemes
from cbf_marl._registration import register_with_pettingzoo
from cbf_marl.backends import COMPUTES
from cbf_marl.errors import (
    CBFError,
    GuaranteeWarning,
    InfeasibleQPError,
    InvalidArgumentError,
    MissingDependencyError,
    UnknownNameError,
    UnsafeStateError,
)
from cbf_marl.params import CBFParams

register_with_pettingzoo()  # pettingzoo.make("parallel", "cbf_marl/rendezvous-v0") after import cbf_marl

__version__ = "0.1.0"

__all__ = [
    "COMPUTES",
    "CBFError",
    "CBFParams",
    "GuaranteeWarning",
    "InfeasibleQPError",
    "InvalidArgumentError",
    "MissingDependencyError",
    "UnknownNameError",
    "UnsafeStateError",
    "__version__",
    "cbf",
    "centralized",
    "qp",
    "schemes",
]
