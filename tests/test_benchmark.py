"""`cbf-marl benchmark`: every scheme on the same seeded episodes of a goal scenario."""

import csv
import json

import pytest

from cbf_marl import cli
from cbf_marl.errors import InvalidArgumentError
from cbf_marl.experiments.benchmark import BENCHMARK_COLUMNS, BenchmarkConfig, benchmark
from cbf_marl.experiments.executors import RunOptions
from cbf_marl.experiments.runner import run_episodes
from cbf_marl.scenarios import make_scenario


def test_benchmark_rows_are_the_runs_they_summarise(tmp_path):
    config = BenchmarkConfig(scenario="random_goals", out=tmp_path, n_agents=(6, 12), trials=3, max_cycles=120,
                             schemes=("symmetric", "asymmetric", "centralized"), cost_every=6,
                             run=RunOptions(chunk_size=2, workers=1))  # fmt: skip
    rows = benchmark(config, progress=False)
    assert [(r["n_agents"], r["scheme"]) for r in rows] == [
        (n, s) for n in (6, 12) for s in ("symmetric", "asymmetric", "centralized")
    ]
    with (tmp_path / "benchmark_random_goals.csv").open() as handle:
        assert list(csv.DictReader(handle))[0].keys() == set(BENCHMARK_COLUMNS)
    assert (tmp_path / "benchmark_random_goals.png").stat().st_size > 0
    assert json.loads((tmp_path / "benchmark_random_goals.json").read_text())["config"]["trials"] == 3
    # the same numbers as running the episodes directly (chunk seeds from SeedSequence(0))
    from cbf_marl.experiments.executors import episode_chunks

    seeds = [s for chunk in episode_chunks(0, 3, 2) for s in chunk]
    sc = make_scenario("random_goals", n_agents=12, max_cycles=120)
    direct = run_episodes(sc, "asymmetric", seeds=seeds, cost_every=6, neighbors=sc.sensing_radius)
    row = next(r for r in rows if r["n_agents"] == 12 and r["scheme"] == "asymmetric")
    assert row["min_distance"] == direct.min_distance and row["no_solution_episodes"] == 0
    assert row["cost_ratio_median"] == pytest.approx(direct.cost_quantile(0.5)) and row["cost_ratio_median"] >= 1 - 1e-6
    central = next(r for r in rows if r["n_agents"] == 12 and r["scheme"] == "centralized")
    assert central["cost_ratio_median"] == 1.0 and central["pair_violation_fraction"] == 0.0


def test_benchmark_cli_refuses_a_scenario_without_goals(capsys):
    with pytest.raises(SystemExit) as stop:
        cli.main(["benchmark", "--scenario", "paper_2d"])
    assert stop.value.code == 2 and "invalid choice: 'paper_2d'" in capsys.readouterr().err


def test_benchmark_cli_writes_the_table(tmp_path, capsys):
    argv = ["benchmark", "--scenario", "crossing_flows", "--n-agents", "4", "--trials", "2", "--max-cycles", "60",
            "--schemes", "asymmetric", "centralized", "--workers", "1", "--out", str(tmp_path),
            "--no-progress"]  # fmt: skip
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "| 4 | asymmetric | none | 2 |" in out and "| 4 | centralized | none | 2 |" in out
    assert (tmp_path / "benchmark_crossing_flows.md").read_text().count("\n") == 4


def test_benchmark_gamma_reaches_every_filter(tmp_path):
    """``gamma`` is the CBF gain of the filters' rows and the centralized QP's: the rows are the
    episodes run directly at that gamma, and a bad gamma fails before any work."""
    config = BenchmarkConfig(scenario="crossing_flows", out=tmp_path, n_agents=(8,), trials=2, max_cycles=150,
                             schemes=("asymmetric",), cost_every=0, gamma=5.0,
                             run=RunOptions(chunk_size=2, workers=1))  # fmt: skip
    (row,) = benchmark(config, progress=False)
    from cbf_marl.experiments.executors import episode_chunks

    seeds = episode_chunks(0, 2, 2)[0]
    sc = make_scenario("crossing_flows", n_agents=8, max_cycles=150, gamma=5.0)
    assert sc.cbf.gamma == 5.0
    direct = run_episodes(sc, "asymmetric", seeds=seeds)
    default = run_episodes(make_scenario("crossing_flows", n_agents=8, max_cycles=150), "asymmetric", seeds=seeds)
    assert row["min_distance"] == direct.min_distance != default.min_distance
    assert json.loads((tmp_path / "benchmark_crossing_flows.json").read_text())["config"]["gamma"] == 5.0
    with pytest.raises(InvalidArgumentError, match="gamma"):
        benchmark(BenchmarkConfig(scenario="crossing_flows", out=tmp_path, gamma=-1.0), progress=False)


def test_benchmark_frame_velocity_reaches_the_decentralized_filters(tmp_path, capsys):
    """``--frame-velocity mean``: the decentralized rows are the episodes run directly in the mean
    frame (not the ground frame's), the centralized QP runs as it is, and a bad value is one line."""
    argv = ["benchmark", "--scenario", "crossing_flows", "--n-agents", "8", "--trials", "2", "--max-cycles", "150",
            "--schemes", "need_share", "centralized", "--cost-every", "0", "--workers", "1",
            "--frame-velocity", "mean", "--out", str(tmp_path), "--no-progress"]  # fmt: skip
    assert cli.main(argv) == 0
    rows = json.loads((tmp_path / "benchmark_crossing_flows.json").read_text())
    assert rows["config"]["frame_velocity"] == "mean"
    from cbf_marl.experiments.executors import episode_chunks

    seeds = [s for chunk in episode_chunks(0, 2, RunOptions().chunk_size) for s in chunk]
    sc = make_scenario("crossing_flows", n_agents=8, max_cycles=150)
    radius = getattr(sc, "sensing_radius", None)
    framed = run_episodes(sc, "need_share", seeds=seeds, neighbors=radius, frame_velocity="mean")
    ground = run_episodes(sc, "need_share", seeds=seeds, neighbors=radius)
    row = next(r for r in rows["rows"] if r["scheme"] == "need_share")
    assert row["min_distance"] == framed.min_distance != ground.min_distance
    assert any(r["scheme"] == "centralized" for r in rows["rows"])
    with pytest.raises(SystemExit) as stop:
        cli.main(["benchmark", "--frame-velocity", "fast"])
    assert stop.value.code == 2 and "expected 'mean' or WX,WY" in capsys.readouterr().err
