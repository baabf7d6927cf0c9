"""The shielded rendezvous_v0 under RLlib's PettingZoo wrapper: a short PPO run on local Ray.

The env RLlib builds is a copy of a filtered env (unpickled, as a cluster ships it), and a
recorder above the filter sees every step RLlib takes: the shield holds on that path too.
"""

import pickle

import numpy as np
import pytest

pytest.importorskip("ray.rllib")

import ray  # noqa: E402
from pettingzoo.utils.wrappers import BaseParallelWrapper  # noqa: E402
from ray.rllib.algorithms.ppo import PPOConfig  # noqa: E402
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv  # noqa: E402
from ray.tune.registry import register_env  # noqa: E402

from cbf_marl import rendezvous_v0  # noqa: E402
from cbf_marl.wrappers import SafetyFilter  # noqa: E402

FILTERED = pickle.dumps(
    SafetyFilter(rendezvous_v0.parallel_env(n_agents=3, max_cycles=50, action_bound=2.0), scheme="asymmetric")
)


class Closest(BaseParallelWrapper):
    """Records the closest approach and the number of steps over every episode."""

    closest = np.inf
    steps = 0

    def step(self, actions):
        step = super().step(actions)
        Closest.closest = min(Closest.closest, min(info["nearest_distance"] for info in step[4].values()))
        Closest.steps += 1
        return step


def make_env(config):
    return ParallelPettingZooEnv(Closest(pickle.loads(FILTERED)))


@pytest.mark.slow
def test_ppo_trains_a_few_iterations_on_the_shielded_env():
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        register_env("cbf_marl_rendezvous_shielded", make_env)
        config = (
            PPOConfig()
            .environment("cbf_marl_rendezvous_shielded")
            .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, *args, **kwargs: "shared")
            .env_runners(num_env_runners=0)
            .training(train_batch_size_per_learner=300, minibatch_size=100, num_epochs=2)
        )
        algo = config.build_algo()
        iterations = [algo.train()["training_iteration"] for _ in range(3)]
        filtered = algo.env_runner.env.envs[0].env.par_env.env
        algo.stop()
        assert iterations == [1, 2, 3]
        assert filtered.unwrapped.shield is not None and filtered.unwrapped.shield.scheme == "asymmetric"
        assert Closest.steps >= 900 and Closest.closest >= 0.08 - 1e-6
    finally:
        ray.shutdown()
