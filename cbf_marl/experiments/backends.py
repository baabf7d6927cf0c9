"""Deprecated name of :mod:`cbf_marl.experiments.executors` ("backend" now means only ``compute``)."""

from __future__ import annotations

import warnings

from cbf_marl.experiments.executors import *  # noqa: F403
from cbf_marl.experiments.executors import LocalExecutor, RayExecutor, make_executor

warnings.warn(
    "cbf_marl.experiments.backends is now cbf_marl.experiments.executors (LocalExecutor, RayExecutor, make_executor)",
    DeprecationWarning,
    stacklevel=2,
)
LocalBackend, RayBackend, make_backend = LocalExecutor, RayExecutor, make_executor
