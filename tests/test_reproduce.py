import csv
import subprocess
import sys

import pytest

from cbf_marl import InvalidArgumentError
from cbf_marl.experiments.executors import RunOptions
from cbf_marl.experiments.paper import reproduce
from cbf_marl.experiments.paper_setup import PAPER_TABLE3, SAMPLED_SCHEMES, SCHEMES, ReproduceConfig

EXPECTED_FILES = [
    "fig2_3_bounds_1d.png", "fig2_3_bounds_1d.csv", "fig10_11_bounds_robot_experiment.png",
    "fig10_11_bounds_robot_experiment.csv", "fig12_13_closest_approach.png", "robot_experiment_noise.csv",
    "table3.csv", "table3.md", "fig5_7_centralized_margin.png", "fig5_7_decentralized_margin.png",
    "sensitivity.csv", "sensitivity.md", "perturbation.csv", "perturbation_fit.csv",
    "robot_experiment_effects.csv", "fig12_13_robot_effects.png", "fig12_13_robot_2d.png", "report.md", "summary.json",
    "cost_of_decentralization.csv", "cost_of_decentralization.md", "cost_of_decentralization.png",
]  # fmt: skip


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    config = ReproduceConfig(
        out=out, trials=3, sweep_trials=1, radii=(0.5, 1.0), perturbations=(0.01,), perturbation_sizes=(0.001, 0.01),
        perturbation_trials=2, progress=False,
    )  # fmt: skip
    return out, reproduce(config)


def test_a_tiny_run_writes_every_file(tiny_run):
    out, _ = tiny_run
    for name in EXPECTED_FILES:
        assert (out / name).stat().st_size > 0, name
    report = (out / "report.md").read_text()
    assert "SeedSequence(0)" in report and "numpy" in report and "Run time" in report


def test_table3_columns_and_invariants(tiny_run):
    out, _ = tiny_run
    with (out / "table3.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    for column in [
        "scheme",
        "gamma",
        "trials",
        "no_solution_episodes",
        "paper_no_solution_episodes",
        "infeasible_step_fraction",
        "min_distance",
        "collisions",
    ]:
        assert column in rows[0]
    # three gammas x (the paper's rows: its three schemes, three readings of speed_ratio, need_share and
    # the centralized QP; the sampled rows: the paper's three, need_share and the centralized QP)
    assert len(rows) == 3 * (len(SCHEMES) + len(SAMPLED_SCHEMES)) == 3 * (8 + 5)
    assert {r["condition"] for r in rows} == {"paper", "sampled"}
    for row in rows:
        sampled = row["condition"] == "sampled"
        if sampled and row["scheme"] in ("centralized", "need_share", "asymmetric"):  # Theorem 2-D and the lemma
            assert int(row["no_solution_episodes"]) == 0 and float(row["pair_violation_fraction"]) == 0.0
            assert int(row["collisions"]) == 0  # no pair closer than r_s between the samples either
            assert float(row["min_distance"]) >= 0.08 * (1 - 1e-10)
        if row["scheme"] == "centralized":  # not in the paper: the reference of the cost of decentralization
            assert row["paper_no_solution_episodes"] == "" and int(row["no_solution_episodes"]) == 0
            assert float(row["cost_ratio_median"]) == float(row["cost_ratio_p90"]) == 1.0
            continue
        if sampled or row["scheme"] == "need_share":  # the paper has no count to compare with
            assert row["paper_no_solution_episodes"] == ""
            continue
        key = (row["scheme"], float(row["gamma"]))
        assert int(row["paper_no_solution_episodes"]) == PAPER_TABLE3[key]
        k, n = int(row["no_solution_episodes"]), int(row["trials"])
        assert float(row["no_solution_low"]) <= k <= float(row["no_solution_high"]) <= n
        inside = float(row["no_solution_low"]) <= PAPER_TABLE3[key] * n / 100 <= float(row["no_solution_high"])
        assert row["paper_outside_95"] == ("no" if inside else "yes")
        assert int(row["collision_episodes"]) <= min(n, int(row["collisions"]))
        assert float(row["min_decentralized_margin"]) >= -1e-12 or k > 0  # below zero only via the fallback
        if row["scheme"] == "asymmetric":
            assert int(row["no_solution_episodes"]) == 0
            assert float(row["infeasible_step_fraction"]) == 0.0
            assert float(row["min_distance"]) >= 0.08 - 1e-6  # the paper's rows: only the hold's dip
            # its rows, added in pairs, are (10): its inputs never break (10) and never beat the optimum
            assert float(row["pair_violation_fraction"]) == 0.0
            assert float(row["cost_ratio_median"]) >= 1.0 - 1e-6
        assert int(row["cost_steps"]) == n * 100  # every 4th of 400 steps
    sym5 = next(r for r in rows if r["scheme"] == "symmetric" and float(r["gamma"]) == 5.0)
    assert int(sym5["no_solution_episodes"]) > 0


def test_1d_bounds_cross_under_symmetric_only(tiny_run):
    _, summary = tiny_run
    assert summary["paper_1d"]["asymmetric"]["no_solution_steps"] == 0
    assert 1.35 <= summary["paper_1d"]["symmetric"]["first_no_solution_time"] <= 1.5
    with (tiny_run[0] / "fig2_3_bounds_1d.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    crossed = {
        s: any(float(r["lower"]) > float(r["upper"]) + 1e-9 for r in rows if r["scheme"] == s)
        for s in ("symmetric", "asymmetric")
    }
    assert crossed == {"symmetric": True, "asymmetric": False}


def test_sensitivity_cells(tiny_run):
    out, _ = tiny_run
    with (out / "sensitivity.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 9 * 2
    assert all(int(r["no_solution_episodes"]) == 0 for r in rows if r["scheme"] == "asymmetric")


def test_cli_help_runs_in_a_subprocess():
    result = subprocess.run(
        [sys.executable, "-m", "cbf_marl.cli", "reproduce", "--help"], capture_output=True, text=True, check=True
    )
    assert "--quick" in result.stdout and "--trials" in result.stdout


def test_perturbation_and_robot_effect_tables(tiny_run):
    out, summary = tiny_run
    with (out / "perturbation.csv").open() as handle:
        cells = list(csv.DictReader(handle))
    assert len(cells) == 3 * 2 * 3  # distributions x sizes x gammas
    fits = summary["perturbation_fit"]
    assert len(fits) == 3 * 2 and fits[0]["log_likelihood"] == max(f["log_likelihood"] for f in fits)
    effects = summary["robot_effects"]
    assert {r["scheme"] for r in effects} == {"symmetric", "asymmetric"} and len(effects) == 2 * 10
    baseline = {r["scheme"]: r for r in effects if r["effect"] == "none"}
    assert baseline["asymmetric"]["no_solution_steps"] == 0
    assert baseline["symmetric"]["closest_approach"] == pytest.approx(
        summary["robot_experiment"]["symmetric"]["closest_approach"]
    )
    report = (out / "report.md").read_text()
    headings = ["Which reading of the speed-ratio scheme", "Uncertainty", "The perturbation the paper did not state"]
    headings.append("The cost of decentralization (not in the paper)")
    for heading in [*headings, "What real robots add", "fig5_7_decentralized_margin.png", "Figs. 12-13 in 2D"]:
        assert heading in report
    in_2d = summary["robot_2d"]  # the paper's squeeze without the rails: only the symmetric split loses solutions
    assert in_2d["asymmetric"]["no_solution_steps"] == 0 < in_2d["symmetric"]["no_solution_steps"]
    assert f"{in_2d['symmetric']['closest_approach']:.4f} m" in report


@pytest.mark.slow
def test_a_resumed_run_writes_every_table_and_figure(tmp_path, capsys, monkeypatch):
    """Every chunk resumed: the figures and tables drawn while the workers would run are made
    after the (empty) run, the same table as the first run's. The first run's progress: a line
    per phase on stderr, the first at once; the bar counts episodes, not chunks. A run with
    neither ``resume`` nor ``overwrite`` on them stops with the error before its warm-up."""
    from dataclasses import replace

    run = RunOptions(chunk_size=1, workers=1)
    # one gamma and no cost column: every table and figure is still made, at a third of the work
    config = ReproduceConfig(out=tmp_path, trials=2, sweep=False, run=run, gammas=(1.0,), cost_every=0)
    reproduce(config)
    err = capsys.readouterr().err
    phases = [line for line in err.splitlines() if line.startswith("cbf-marl reproduce [")]
    assert float(phases[0].split("[")[1].split(" s]")[0]) < 1.0
    cells = len(config.gammas) * (len(config.schemes) + len(config.sampled_schemes))  # both conditions
    table = f"Table 3: {2 * cells} chunks, {2 * cells} episodes of 400 steps, on the local executor, 1 worker"
    for phase in ["Figs. 2-3", table, "writing"]:
        assert any(phase in line for line in phases), phase
    assert f"{2 * cells}/{2 * cells}" in err  # every configuration x 2 episodes
    first = (tmp_path / "table3.csv").read_bytes()
    for name in ("table3.csv", "fig5_7_centralized_margin.png", "fig2_3_bounds_1d.png", "report.md"):
        (tmp_path / name).unlink()
    reproduce(replace(config, progress=False, run=RunOptions(chunk_size=1, workers=1, resume=True)))
    assert (tmp_path / "table3.csv").read_bytes() == first
    assert (tmp_path / "fig5_7_centralized_margin.png").stat().st_size > 0
    assert (tmp_path / "fig2_3_bounds_1d.png").stat().st_size > 0 and (tmp_path / "report.md").exists()
    import cbf_marl.experiments.paper as paper

    def no_warm_up(config):
        raise AssertionError("warmed up before the checkpoints were checked")

    monkeypatch.setattr(paper, "_warm_up", no_warm_up)  # neither --resume nor --overwrite: the error first
    with pytest.raises(InvalidArgumentError, match="finished chunk"):
        reproduce(replace(config, progress=False))


def test_a_failed_warm_up_helper_is_reported_and_the_run_goes_on(monkeypatch, capsys):
    """With the kernel cache empty the warm-up compiles in a second process too; if that process
    dies, the warm-up says so on stderr (the workers then compile for themselves) and returns."""
    import multiprocessing

    import cbf_marl.experiments.paper as paper
    from cbf_marl import _compiled, backends

    class Died:
        exitcode = 3

        def __init__(self, target, args):
            self.target = target

        def start(self):
            pass

        def join(self):
            pass

    class Context:
        Process = Died

    monkeypatch.setattr(backends, "compiles", lambda compute: True)
    monkeypatch.setattr(_compiled, "compiled_before", lambda name: False)
    monkeypatch.setattr(multiprocessing, "get_context", lambda method: Context())
    monkeypatch.setattr(paper, "_compile_shield", lambda compute: None)
    paper._warm_up(ReproduceConfig.quick())
    assert "the warm-up's second process failed (exit code 3)" in capsys.readouterr().err
