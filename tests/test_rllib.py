"""The shielded rendezvous_v0 under RLlib's PettingZoo wrapper: a short PPO run on local Ray."""

import pytest

pytest.importorskip("ray.rllib")

import ray  # noqa: E402
from ray.rllib.algorithms.ppo import PPOConfig  # noqa: E402
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv  # noqa: E402
from ray.tune.registry import register_env  # noqa: E402

from cbf_marl import rendezvous_v0  # noqa: E402
from cbf_marl.wrappers import SafetyFilter  # noqa: E402


def make_env(config):
    env = rendezvous_v0.parallel_env(n_agents=3, max_cycles=50, action_bound=2.0)
    return ParallelPettingZooEnv(SafetyFilter(env, scheme="asymmetric"))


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
        algo.stop()
        assert iterations == [1, 2, 3]
    finally:
        ray.shutdown()
