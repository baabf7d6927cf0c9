"""``seedable``: SuperSuit's SB3 vector env with the ``seed`` that stable-baselines3 calls.

SB3 2.x seeds its env when an algorithm is made with ``seed=`` (``PPO(..., seed=0)`` calls
``venv.seed(0)``), and SuperSuit's ``concat_vec_envs_v1(..., base_class="stable_baselines3")``
forwards that call to a vector env that has no ``seed`` (``AttributeError: 'ConcatVecEnv'
object has no attribute 'seed'``). :func:`seedable` returns the same vector env with SB3's
seeding: ``seed(s)`` makes the next ``reset()`` reset copy ``c`` of the env with seed ``s + c``
(SuperSuit's own rule for ``reset(seed=s)``), so a run is reproducible from its seed.
"""

from __future__ import annotations

from typing import Any

from cbf_marl.errors import InvalidArgumentError, MissingDependencyError


def seedable(venv: Any) -> Any:
    """``venv`` (from ``supersuit.concat_vec_envs_v1(..., base_class="stable_baselines3")``) with
    the ``seed`` SB3 calls. Use::

        venv = seedable(ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(env), 2, base_class="stable_baselines3"))
        model = PPO("MlpPolicy", venv, seed=0)
    """
    try:
        from supersuit.vector.sb3_vector_wrapper import SB3VecEnvWrapper
    except ImportError as error:
        raise MissingDependencyError("seedable needs supersuit", extra="train") from error
    if not isinstance(venv, SB3VecEnvWrapper):
        raise InvalidArgumentError(
            "venv must be SuperSuit's SB3 vector env (concat_vec_envs_v1(..., base_class='stable_baselines3')), "
            f"got {type(venv).__name__}"
        )

    class SeededSB3VecEnv(SB3VecEnvWrapper):
        """SuperSuit's SB3 wrapper with SB3's ``seed``: the seed is kept for the next ``reset``."""

        def __init__(self, inner):
            super().__init__(inner)
            self._next_seed: int | None = None

        def seed(self, seed: int | None = None) -> list[int | None]:
            self._next_seed = seed
            copies = len(getattr(self.venv, "vec_envs", getattr(self.venv, "pipes", [None])))
            per_copy = self.num_envs // max(copies, 1)
            return [None if seed is None else seed + slot // per_copy for slot in range(self.num_envs)]

        def reset(self, seed: int | None = None, options: dict | None = None):
            seed = self._next_seed if seed is None else seed
            self._next_seed = None
            observations, self.reset_infos = self.venv.reset(seed=seed, options=options)
            return observations

    return SeededSB3VecEnv(venv.venv)
