"""Chunked runs: checkpoints, resume, and the Ray executor (local Ray instance, 2 CPUs)."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cbf_marl import InvalidArgumentError
from cbf_marl.experiments.executors import Chunk, LocalExecutor, chunk_seeds, concatenate, run_chunk, run_chunks
from cbf_marl.experiments.runner import run_episodes
from cbf_marl.scenarios import make_scenario

CALLS = Path(os.environ.get("CBF_MARL_TEST_CALLS", "/tmp/cbf_marl_test_calls"))


def counting(chunk):
    with CALLS.open("a") as handle:
        handle.write(chunk.key + "\n")
    return sum(chunk.seeds)


def small_chunks(n=4):
    return [Chunk(key=f"c{i}", scenario="paper_2d", scheme="asymmetric", seeds=(i, i + 1)) for i in range(n)]


def test_chunk_seeds_come_from_the_seed_sequence():
    seeds = chunk_seeds(7, 3, 4)
    children = np.random.SeedSequence(7).spawn(3)
    assert seeds[2] == [int(s) for s in children[2].generate_state(4, dtype=np.uint32)]
    assert chunk_seeds(7, 3, 4) == seeds and chunk_seeds(8, 3, 4) != seeds


def test_resume_skips_finished_chunks(tmp_path, monkeypatch):
    calls = tmp_path / "calls"
    monkeypatch.setattr(sys.modules[__name__], "CALLS", calls)
    chunks = small_chunks()
    first = run_chunks(chunks[:2], checkpoint_dir=tmp_path / "ck", fn=counting)
    assert first == {"c0": 1, "c1": 3}
    # an interrupted run of all four chunks left c0 and c1: resume runs only c2 and c3
    stamp = tmp_path / "ck2"
    run_chunks(chunks, checkpoint_dir=stamp, fn=counting)
    (stamp / "c2.json").unlink()
    (stamp / "c3.json").unlink()
    calls.write_text("")
    resumed = run_chunks(chunks, checkpoint_dir=stamp, resume=True, fn=counting)
    assert calls.read_text().split() == ["c2", "c3"]
    assert resumed == {"c0": 1, "c1": 3, "c2": 5, "c3": 7}
    with pytest.raises(InvalidArgumentError, match="different run"):  # c3 finished but no longer in the run
        run_chunks(small_chunks(3), checkpoint_dir=stamp, resume=True, fn=counting)
    reseeded = [Chunk(key=c.key, scenario=c.scenario, scheme=c.scheme, seeds=(9, 9)) for c in chunks]
    with pytest.raises(InvalidArgumentError, match="different run"):  # the same keys, other seeds
        run_chunks(reseeded, checkpoint_dir=stamp, resume=True, fn=counting)
    grown = tmp_path / "ck3"  # a run that gained chunks (a column added) keeps the finished ones
    run_chunks(chunks[:2], checkpoint_dir=grown, fn=counting)
    calls.write_text("")
    assert run_chunks(chunks, checkpoint_dir=grown, resume=True, fn=counting) == resumed
    assert calls.read_text().split() == ["c2", "c3"]
    with pytest.raises(InvalidArgumentError, match="holds 4 finished chunk"):  # nothing deleted unasked
        run_chunks(chunks, checkpoint_dir=stamp, fn=counting)
    assert len(list(stamp.glob("*.json"))) == 5  # four chunks and run.json, untouched
    calls.write_text("")
    run_chunks(chunks, checkpoint_dir=stamp, overwrite=True, fn=counting)  # everything again
    assert len(calls.read_text().split()) == 4


def test_meanwhile_sees_every_result_so_far_and_the_workers_go_on(tmp_path, monkeypatch):
    """``meanwhile`` runs in this process after each result with all results so far (resumed
    ones included), on a pool too, where a slow call does not lose results."""
    monkeypatch.setattr(sys.modules[__name__], "CALLS", tmp_path / "calls")
    chunks = small_chunks()
    seen: list[list[str]] = []
    run_chunks(chunks, fn=counting, meanwhile=lambda results: seen.append(sorted(results)))
    assert seen == [["c0"], ["c0", "c1"], ["c0", "c1", "c2"], ["c0", "c1", "c2", "c3"]]
    folder = tmp_path / "ck"
    run_chunks(chunks[:2], checkpoint_dir=folder, fn=counting)
    seen.clear()
    run_chunks(chunks, checkpoint_dir=folder, resume=True, fn=counting, meanwhile=lambda r: seen.append(sorted(r)))
    assert seen == [["c0", "c1", "c2"], ["c0", "c1", "c2", "c3"]]
    seen.clear()

    def slow_first(results):
        if len(results) == 1:
            import time

            time.sleep(3.0)
        seen.append(sorted(results))

    out = run_chunks(chunks, LocalExecutor(2), fn=counting, meanwhile=slow_first)
    assert out == {"c0": 1, "c1": 3, "c2": 5, "c3": 7} and len(seen) == 4


def test_checkpoints_are_data_checked_on_load(tmp_path, capsys):
    """A checkpoint is an npz or JSON file that names its chunk: never unpickled, never merged
    when damaged or foreign (those chunks run again, with a line naming the file)."""
    chunks = [Chunk(key=f"k{g}", scenario="paper_2d", scheme="asymmetric", seeds=(1, 2), changes={"gamma": g},
                    run_kwargs={"steps": 30}) for g in (1.0, 5.0)]  # fmt: skip
    folder = tmp_path / "chunks"
    first = run_chunks(chunks, checkpoint_dir=folder)
    assert sorted(p.name for p in folder.iterdir()) == ["k1.0.npz", "k5.0.npz", "run.json"]
    again = run_chunks(chunks, checkpoint_dir=folder, resume=True, fn=pytest.fail)  # loads both, runs none
    for key in first:
        for name, value in vars(first[key]).items():
            np.testing.assert_array_equal(getattr(again[key], name), value)
    # another chunk's file copied in, a truncated file, and a pickle: each is refused and rerun
    (folder / "k5.0.npz").write_bytes((folder / "k1.0.npz").read_bytes())
    data = (folder / "k1.0.npz").read_bytes()
    (folder / "k1.0.npz").write_bytes(data[: len(data) // 2])
    (folder / "k9.pkl").write_bytes(b"cos\nsystem\n(S'echo pwned'\ntR.")
    rerun = run_chunks(chunks, checkpoint_dir=folder, resume=True)
    err = capsys.readouterr().err
    assert "k5.0.npz holds another chunk ('k1.0'), not 'k5.0'; running that chunk again" in err
    assert "k1.0.npz is damaged" in err and "pwned" not in err
    np.testing.assert_array_equal(rerun["k5.0"].centralized_margin, first["k5.0"].centralized_margin)
    np.testing.assert_array_equal(rerun["k1.0"].centralized_margin, first["k1.0"].centralized_margin)


def test_chunked_episodes_equal_one_batch():
    scenario = make_scenario("paper_2d", gamma=5.0)
    seeds = chunk_seeds(0, 2, 3)
    parts = [
        run_chunk(
            Chunk(
                key=f"k{c}",
                scenario="paper_2d",
                scheme="symmetric",
                seeds=tuple(seeds[c]),
                changes={"gamma": 5.0},
                run_kwargs={"steps": 120},
            )
        )
        for c in range(2)
    ]
    whole = run_episodes(scenario, "symmetric", seeds=seeds[0] + seeds[1], steps=120)
    merged = concatenate(parts)
    for name in ("no_solution_steps", "centralized_margin", "min_distance_per_step", "returns"):
        np.testing.assert_array_equal(getattr(merged, name), getattr(whole, name))


ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def ray_executor():
    from cbf_marl.experiments.executors import RayExecutor

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers cannot import this test file
    executor = RayExecutor(num_cpus=2)
    yield executor
    ray.shutdown()


def dies_once(chunk):
    marker = Path(chunk.run_kwargs["marker"])
    if not marker.exists():
        marker.write_text("died")
        os._exit(1)  # the worker process dies mid-task
    return chunk.key


@pytest.mark.slow
def test_ray_retries_a_killed_worker(ray_executor, tmp_path):
    chunk = Chunk(
        key="k", scenario="paper_2d", scheme="asymmetric", seeds=(0,), run_kwargs={"marker": str(tmp_path / "marker")}
    )
    assert run_chunks([chunk], ray_executor, fn=dies_once) == {"k": "k"}
    assert (tmp_path / "marker").read_text() == "died"


@pytest.mark.slow
def test_ray_results_equal_local(ray_executor, tmp_path):
    chunks = [Chunk(key=f"k{c}", scenario="paper_2d", scheme=scheme, seeds=tuple(s), changes={"gamma": 5.0},
                    run_kwargs={"steps": 100})
              for c, s in enumerate(chunk_seeds(3, 2, 2)) for scheme in ("symmetric",)]  # fmt: skip
    local = run_chunks(chunks, LocalExecutor())
    remote = run_chunks(chunks, ray_executor)
    for key in local:
        np.testing.assert_array_equal(local[key].no_solution_steps, remote[key].no_solution_steps)
        np.testing.assert_array_equal(local[key].centralized_margin, remote[key].centralized_margin)


@pytest.mark.slow
def test_reproduce_quick_on_ray_gives_the_same_table3(tmp_path, ray_executor):
    base = [sys.executable, "-m", "cbf_marl.cli", "reproduce", "--quick", "--no-sweep", "--no-progress",
            "--trials", "3", "--cost-every", "0", "--gammas", "5"]  # fmt: skip
    ray.shutdown()  # the CLI starts its own local instance
    # the local run in one process (no pool to start): the same chunks, seeds and table
    subprocess.run([*base, "--out", str(tmp_path / "local"), "--workers", "1"], check=True, capture_output=True)
    subprocess.run([*base, "--out", str(tmp_path / "ray"), "--executor", "ray"], check=True, capture_output=True)
    local = (tmp_path / "local" / "table3.csv").read_bytes()
    assert local == (tmp_path / "ray" / "table3.csv").read_bytes()
    from cbf_marl.experiments.paper_setup import ReproduceConfig

    quick = ReproduceConfig.quick()
    rows = local.decode().splitlines()
    assert len(rows) == 1 + len(quick.schemes) + len(quick.sampled_schemes)  # one gamma: a row per column
    gamma = rows[0].split(",").index("gamma")
    assert {float(row.split(",")[gamma]) for row in rows[1:]} == {5.0}


def episode_in_a_worker(run, env):
    states, closest = run(env)
    return states, closest, env.unwrapped.shield is not None


@pytest.mark.slow
def test_a_filter_sent_to_a_ray_worker_still_filters(ray_executor):
    """Ray ships the filtered env to a worker process by cloudpickle; the copy filters there."""
    import helpers

    from cbf_marl import rendezvous_v0
    from cbf_marl.wrappers import SafetyFilter

    ray.cloudpickle.register_pickle_by_value(helpers)
    env = SafetyFilter(rendezvous_v0.parallel_env(scenario="paper_2d", gamma=5.0), scheme="asymmetric")
    remote = ray.remote(episode_in_a_worker).remote(helpers.pd_episode, env)
    states, closest, shielded = ray.get(remote)
    reference, _ = helpers.pd_episode(env)
    assert shielded and closest >= 0.08 - 1e-6
    np.testing.assert_array_equal(states, reference)


@pytest.mark.parametrize("k, n", [(0, 10), (10, 10), (3, 10), (74, 100), (1, 1000), (999, 1000)])
def test_wilson_interval_against_scipy(k, n):
    from scipy.stats import binomtest

    from cbf_marl.experiments.tables import wilson_interval

    ref = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert wilson_interval(k, n) == pytest.approx((ref.low, ref.high), abs=1e-12)


def _thread_settings(chunk):
    """What a worker process sees (module level: it must pickle for the spawn pool)."""
    return {key: os.environ.get(key) for key in ("NUMBA_NUM_THREADS", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}


def test_local_workers_start_with_one_thread_each(monkeypatch):
    """workers x threads <= CPUs: numba and the BLAS under numpy start single-threaded in every
    worker; a value the user set is kept, and the parent's environment is left as it was."""
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.delenv("NUMBA_NUM_THREADS", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    chunks = [Chunk(key=f"c{i}", scenario="paper_2d", scheme="asymmetric", seeds=(i,)) for i in range(2)]
    seen = [result for _, result in LocalExecutor(workers=2).map(_thread_settings, chunks)]
    assert seen == [{"NUMBA_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "3"}] * 2
    assert "OPENBLAS_NUM_THREADS" not in os.environ and os.environ["OMP_NUM_THREADS"] == "3"


@pytest.mark.slow
def test_killing_the_command_stops_its_worker_processes(tmp_path):
    """``kill`` (SIGTERM) of ``cbf-marl benchmark --workers 2`` takes its worker processes with it
    (they used to run their chunks on for minutes)."""
    import os
    import signal
    import time
    from pathlib import Path

    command = [sys.executable, "-m", "cbf_marl.cli", "benchmark", "--scenario", "doorway", "--n-agents", "20",
               "--schemes", "asymmetric", "need_share", "--trials", "8", "--workers", "2", "--no-progress",
               "--out", str(tmp_path)]  # fmt: skip
    parent = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def children() -> list[int]:
        found = []
        for task in Path(f"/proc/{parent.pid}/task").glob("*/children"):
            found += [int(x) for x in task.read_text().split()]
        return found

    workers: list[int] = []
    deadline = time.time() + 60
    while time.time() < deadline and len(workers) < 2:  # the pool's two workers (and its tracker)
        time.sleep(0.5)
        workers = children()
    assert len(workers) >= 2, "the workers never started"
    parent.send_signal(signal.SIGTERM)
    assert parent.wait(timeout=30) == 128 + signal.SIGTERM
    time.sleep(1.0)
    alive = [pid for pid in workers if Path(f"/proc/{pid}").exists() and "Z" not in _state(pid)]
    for pid in alive:  # leave nothing behind if the test fails
        os.kill(pid, signal.SIGKILL)
    assert not alive, f"worker processes {alive} outlived the command"


def _state(pid: int) -> str:
    from pathlib import Path

    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return "Z"
