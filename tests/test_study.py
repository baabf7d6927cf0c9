"""``cbf-marl study``: the train x deploy matrix, pooled over training seeds."""

import csv

import pytest

pytest.importorskip("stable_baselines3")

from cbf_marl.experiments.executors import RunOptions  # noqa: E402
from cbf_marl.experiments.tables import wilson_interval  # noqa: E402
from cbf_marl.train.study import Arm, StudyConfig, study  # noqa: E402


def tiny(out, **changes):
    return StudyConfig(
        out=out, scenarios=(("paper_2d", 4),), arms=(Arm("asymmetric", intervention_penalty=1.0),),
        training_seeds=(0, 1), timesteps=256, deploy_schemes=("none", "asymmetric"), deploy_liveness=("none",),
        episodes=2, n_envs=1, **{"run": RunOptions(workers=1), **changes},
    )  # fmt: skip


def test_study_pools_training_seeds_and_resumes(tmp_path):
    rows = study(tiny(tmp_path / "s"), progress=lambda message: None)
    assert {(r["trained"], r["deployed"]) for r in rows} == {
        (t, d) for t in ("PD (not learned)", "asymmetric + penalty 1") for d in ("none", "asymmetric")
    }
    with (tmp_path / "s" / "study_seeds.csv").open() as handle:
        seeds = list(csv.DictReader(handle))
    for row in rows:
        mine = [s for s in seeds if s["trained"] == row["trained"] and s["deployed"] == row["deployed"]]
        assert len(mine) == row["training_seeds"] == (1 if row["trained"].startswith("PD") else 2)
        assert row["episodes"] == sum(int(s["episodes"]) for s in mine)
        assert row["no_solution_episodes"] == sum(int(s["no_solution_episodes"]) for s in mine)
        low, high = wilson_interval(row["no_solution_episodes"], row["episodes"])
        assert (row["no_solution_low"], row["no_solution_high"]) == (low * row["episodes"], high * row["episodes"])
    for name in ("study.csv", "study.md", "study.png", "study.json"):
        assert (tmp_path / "s" / name).is_file()
    model = tmp_path / "s" / "runs" / "paper_2d" / "asymmetric__penalty_1" / "seed1" / "model.zip"
    stamp = model.stat().st_mtime_ns
    again = study(tiny(tmp_path / "s", run=RunOptions(workers=1, resume=True)), progress=lambda message: None)
    assert model.stat().st_mtime_ns == stamp  # a finished training run is kept
    assert repr(again) == repr(rows)  # the same numbers (NaN where no episode succeeded)
