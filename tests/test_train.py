import csv

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3.common.vec_env import VecMonitor  # noqa: E402

from cbf_marl import rendezvous_v0  # noqa: E402
from cbf_marl.scenarios import make_scenario  # noqa: E402
from cbf_marl.train import EVAL_COLUMNS, TrainConfig, evaluate, load_policy, train  # noqa: E402
from cbf_marl.train.vec_env import RendezvousVecEnv  # noqa: E402
from cbf_marl.wrappers import SafetyFilter  # noqa: E402

TINY = {"n_agents": 3, "timesteps": 384, "n_envs": 2, "n_steps": 32, "batch_size": 64}


def test_vec_env_shapes_autoreset_and_monitor():
    scenario = make_scenario("paper_2d", n_agents=4, max_cycles=5)
    venv = VecMonitor(RendezvousVecEnv(scenario, 3, scheme="asymmetric"))
    venv.seed(7)
    obs = venv.reset()
    assert obs.shape == (12, venv.observation_space.shape[0]) and obs.dtype == np.float32
    assert venv.action_space.shape == (2,)
    inner = venv.venv
    totals = np.zeros(12)
    for t in range(5):
        actions = np.tile([0.1 * t, -0.2], (12, 1))
        before = inner.engine.observations().reshape(12, -1)
        obs, rewards, dones, infos = venv.step(actions)
        totals += rewards
        assert rewards.shape == (12,) and rewards.dtype == np.float32 and dones.dtype == bool
    assert dones.all() and len(infos) == 12
    for slot, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True
        assert info["terminal_observation"].shape == obs[slot].shape
        assert info["episode"]["l"] == 5 and info["episode"]["r"] == pytest.approx(totals[slot], rel=1e-5)
        assert info["cbf_no_solution_steps"] == 0
    # after the automatic reset, the observation is the new episode's first one
    assert not np.array_equal(obs, np.stack([i["terminal_observation"] for i in infos]))
    assert inner.engine.steps.tolist() == [0, 0, 0]
    assert before.shape == obs.shape


def test_vec_env_seeding():
    scenario = make_scenario("paper_2d", n_agents=3, max_cycles=4)

    def trace(seed):
        venv = RendezvousVecEnv(scenario, 2)
        venv.seed(seed)
        out = [venv.reset()]
        for _ in range(9):  # crosses two automatic resets
            out.append(venv.step(np.full((6, 2), 0.3))[0])
        return np.stack(out)

    np.testing.assert_array_equal(trace(3), trace(3))
    assert not np.array_equal(trace(3), trace(4))


def test_vec_env_bad_actions():
    venv = RendezvousVecEnv(make_scenario("paper_2d", n_agents=3), 2)
    venv.reset()
    with pytest.raises(ValueError, match=r"actions must have shape \(6, 2\)"):
        venv.step(np.zeros((5, 2)))


def test_tiny_training_saves_a_model_that_loads_and_acts(tmp_path):
    path = train(TrainConfig(out=str(tmp_path / "run"), **TINY))
    assert path.exists() and (path.parent / "config.json").exists() and (path.parent / "tb").is_dir()
    import json

    record = json.loads((path.parent / "config.json").read_text())
    assert record["scenario_params"]["n_agents"] == record["n_agents"] or record["n_agents"] is None
    assert isinstance(record["scenario_params"]["n_agents"], int)  # typed, not strings
    assert record["scenario_params"]["cbf"]["gamma"] == 1.0
    policy = load_policy(path)
    env = rendezvous_v0.parallel_env(n_agents=3)
    obs, _ = env.reset(seed=0)
    actions = policy(np.stack([obs[a] for a in env.agents]))
    assert actions.shape == (3, 2) and np.all(np.abs(actions) <= 2.0)


@pytest.mark.slow
def test_same_seed_same_actions(tmp_path):
    a = load_policy(train(TrainConfig(out=str(tmp_path / "a"), seed=5, **TINY)))
    b = load_policy(train(TrainConfig(out=str(tmp_path / "b"), seed=5, **TINY)))
    c = load_policy(train(TrainConfig(out=str(tmp_path / "c"), seed=6, **TINY)))
    obs = np.random.default_rng(0).normal(size=(50, 34)).astype(np.float32)
    np.testing.assert_array_equal(a(obs), b(obs))
    assert not np.array_equal(a(obs), c(obs))


def test_evaluate_counts_like_a_hand_count(tmp_path):
    """paper_1d, u_nom = 0, symmetric: count through the PettingZoo SafetyFilter by hand."""
    from cbf_marl.experiments.executors import chunk_seeds

    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_1d"), scheme="symmetric")
    env.reset(seed=chunk_seeds(0, 1, 1)[0][0])  # the seed evaluate gives its one episode
    infeasible, steps, closest, corrections = 0, 0, np.inf, []
    while env.agents:
        _, _, _, _, infos = env.step({a: np.zeros(2) for a in env.agents})
        steps += 1
        infeasible += sum(not infos[a]["cbf"]["feasible"] for a in infos)
        closest = min(closest, min(infos[a]["nearest_distance"] for a in infos))
        corrections.append(np.mean([infos[a]["cbf"]["correction"] for a in infos]))
    rows = evaluate(["pd"], ["symmetric"], [None], episodes=1, scenario="paper_1d", out=tmp_path / "e.csv")
    row = rows[0]
    assert row["no_solution_episodes"] == 1 and row["episodes"] == 1
    assert row["infeasible_step_fraction"] == pytest.approx(infeasible / (3 * steps))
    assert row["min_distance"] == pytest.approx(closest)
    assert row["mean_correction"] == pytest.approx(np.mean(corrections))
    with (tmp_path / "e.csv").open() as handle:
        assert list(csv.DictReader(handle))[0].keys() == set(EVAL_COLUMNS)


def test_tiny_sac_run_loads_and_acts(tmp_path):
    path = train(TrainConfig(algo="sac", out=str(tmp_path / "sac"), n_agents=3, timesteps=600, n_envs=2, batch_size=64))
    actions = load_policy(path)(np.zeros((4, 34), dtype=np.float32))
    assert actions.shape == (4, 2) and np.all(np.abs(actions) <= 2.0)


def test_evaluate_runs_a_model_where_it_was_trained(tmp_path):
    """Without scenario options, evaluate takes them from the model's config.json; given, they win.
    The counts come with the Wilson intervals Table 3 has."""
    from cbf_marl.experiments.tables import wilson_interval

    path = train(TrainConfig(out=str(tmp_path / "run"), scenario="antipodal_swap", gamma=2.0, **TINY))
    trained = evaluate([str(path)], ["asymmetric"], episodes=2)[0]
    assert (trained["scenario"], trained["n_agents"], trained["gamma"]) == ("antipodal_swap", 3, 2.0)
    told = evaluate([str(path)], ["asymmetric"], [1.0], episodes=2, scenario="antipodal_swap", n_agents=4)[0]
    assert (told["n_agents"], told["gamma"]) == (4, 1.0)
    pd = evaluate(["pd"], ["asymmetric"], episodes=2)[0]
    assert (pd["scenario"], pd["n_agents"]) == ("paper_2d", 20)
    low, high = wilson_interval(round(pd["success_rate"] * 2), 2)
    assert (pd["success_low"], pd["success_high"]) == (low, high)
    assert pd["no_solution_low"] == wilson_interval(pd["no_solution_episodes"], 2)[0] * 2


def test_a_killed_training_run_resumes_from_its_checkpoint(tmp_path):
    """``cbf-marl train`` killed after its first checkpoint; ``--resume`` continues from it (the
    step count goes on from the checkpoint's) and ends at the run's total."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time
    import zipfile

    from stable_baselines3 import PPO

    from cbf_marl.train.training import latest_checkpoint

    out = tmp_path / "run"
    argv = [sys.executable, "-m", "cbf_marl.cli", "train", "--n-agents", "3", "--n-envs", "2", "--timesteps", "7680",
            "--checkpoint-every", "768", "--out", str(out), "--no-progress"]  # fmt: skip
    process = subprocess.Popen(argv, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.monotonic() + 300
    while latest_checkpoint(out / "checkpoints") is None and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    first = latest_checkpoint(out / "checkpoints")
    assert first is not None and not (out / "model.zip").exists(), "the run finished before it could be killed"
    assert json.loads((out / "config.json").read_text())["n_agents"] == 3
    done = PPO.load(first).num_timesteps
    assert 0 < done < 7680
    truncated = out / "checkpoints" / "model_99999_steps.zip"  # what a kill while SB3 writes one leaves
    truncated.write_bytes(first.read_bytes()[:1000])
    assert latest_checkpoint(out / "checkpoints") == first
    truncated.unlink()
    with zipfile.ZipFile(first) as archive:  # cut off after policy.pth: reads as that inner zip
        inner = archive.read("policy.pth")
    truncated.write_bytes(first.read_bytes()[:64] + inner)
    assert zipfile.ZipFile(truncated).testzip() is None and "data" not in zipfile.ZipFile(truncated).namelist()
    assert latest_checkpoint(out / "checkpoints") == first
    truncated.unlink()
    path = train(TrainConfig(out=str(out), n_agents=3, n_envs=2, timesteps=7680, checkpoint_every=768, resume=True))
    assert PPO.load(path).num_timesteps == 7680
    with pytest.raises(ValueError, match="no checkpoint"):
        train(TrainConfig(out=str(tmp_path / "empty"), n_agents=3, n_envs=2, timesteps=3840, resume=True))
