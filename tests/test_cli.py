"""The ``cbf-marl`` command: every option it accepts reaches the code that uses it."""

import argparse
import dataclasses

import pytest

from cbf_marl import cli
from cbf_marl.errors import InvalidArgumentError, UnknownNameError
from cbf_marl.experiments.executors import LocalExecutor, RunOptions


class Captured(Exception):
    """Raised by the stand-ins below once they have what the command passed."""


TARGETS = {  # subcommand -> the function its handler calls, as imported there
    "reproduce": "cbf_marl.experiments.paper.reproduce",
    "train": "cbf_marl.train.train",
    "evaluate": "cbf_marl.experiments.evaluation.evaluate",
    "benchmark": "cbf_marl.experiments.benchmark.benchmark",
    "render": "cbf_marl.render.render_schemes",
    "study": "cbf_marl.train.study.study",
}


def capture(monkeypatch, argv):
    seen = {}

    def stand_in(*args, **kwargs):
        seen["call"] = (args, kwargs)
        raise Captured

    monkeypatch.setattr(TARGETS[argv[0]], stand_in)
    with pytest.raises(Captured):
        cli.main(argv)
    args, kwargs = seen["call"]
    return repr([dataclasses.asdict(a) if dataclasses.is_dataclass(a) else a for a in args]) + repr(kwargs)


def other_value(action: argparse.Action, tmp_path):
    """A command-line value for ``action`` different from its default."""
    if action.nargs == 0:
        return []
    if action.dest == "out":
        return [str(tmp_path / "elsewhere")]
    if action.dest == "neighbors":
        return ["0.7"]
    if action.dest == "max_cycles":
        return ["travel"]
    if action.dest == "frame_velocity":
        return ["mean"]
    if action.choices:
        defaults = action.default if isinstance(action.default, list) else [action.default]
        choice = next(c for c in action.choices if c not in (*defaults, "auto"))
        return [choice] if action.nargs == "+" else [str(choice)]
    if action.type is int or getattr(action.type, "__name__", "").startswith("integer"):
        return [str((action.default or 2) + 3)]
    if action.type is float or getattr(action.type, "__name__", "") == "number > 0":
        return ["0.7"]
    return ["elsewhere"] if action.dest != "policy" else ["random"]


def options(command):
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    return [a for a in sub._actions if a.help != argparse.SUPPRESS and not isinstance(a, argparse._HelpAction)]


@pytest.mark.parametrize("command", list(TARGETS))
def test_every_option_changes_what_runs(monkeypatch, tmp_path, command):
    files = {"evaluate": "out.csv", "render": "out.gif"}
    base = [command, "--out", str(tmp_path / files[command])] if command in files else [command]
    monkeypatch.chdir(tmp_path)  # default output folders land here
    default = capture(monkeypatch, base)
    checked = []
    for action in options(command):
        flag = action.option_strings[0]
        if isinstance(action, argparse.BooleanOptionalAction):  # --discrete-time (default) / --no-discrete-time
            flag = next(f for f in action.option_strings if f.startswith("--no-"))
        values = other_value(action, tmp_path)
        changed = capture(monkeypatch, [*base, flag, *(values if isinstance(values, list) else [values])])
        assert changed != default, f"{command} {flag} {values} is parsed and dropped"
        checked.append(flag)
    assert "--compute" in checked and len(checked) >= 8
    if command not in ("train", "render"):
        assert "--resume" in checked and "--overwrite" in checked


@pytest.mark.parametrize("command", ["reproduce", "evaluate"])
def test_executor_ray_reaches_make_executor(monkeypatch, tmp_path, command):
    """``--executor ray`` asks for Ray's executor."""
    flag = "--executor"
    asked = []

    def make_executor(name="local", address=None, **kwargs):
        asked.append((name, address))
        raise Captured

    monkeypatch.setattr("cbf_marl.experiments.executors.make_executor", make_executor)
    argv = [command, flag, "ray", "--ray-address", "auto"]
    argv += ["--out", str(tmp_path / "out")] if command == "reproduce" else ["--episodes", "2"]
    if command == "reproduce":  # skip the figures: only the chunks' executor matters here
        monkeypatch.setattr("cbf_marl.experiments.paper.figures_1d", lambda *a, **k: {})
        monkeypatch.setattr("cbf_marl.experiments.paper.figures_robot_experiment", lambda *a, **k: {})
    with pytest.raises(Captured):
        cli.main(argv)
    assert asked == [("ray", "auto")]


def test_evaluate_runs_on_the_executor_it_is_given(monkeypatch):
    ran = []

    class Recording(LocalExecutor):
        def map(self, fn, chunks):
            ran.extend(chunks)
            return super().map(fn, chunks)

    monkeypatch.setattr("cbf_marl.experiments.executors.make_executor", lambda name, address=None, **_: Recording())
    from cbf_marl.experiments.evaluation import evaluate

    rows = evaluate(["pd"], ["asymmetric"], episodes=2, run=RunOptions(executor="ray"), steps=5)
    assert len(ran) == 1 and rows[0]["episodes"] == 2


def test_a_renamed_option_names_the_new_one(capsys):
    with pytest.raises(SystemExit) as stop:
        cli.main(["reproduce", "--backend", "ray"])
    assert stop.value.code == 2
    assert "--backend was renamed --executor" in capsys.readouterr().err


def test_run_options_are_checked_where_they_are_made():
    with pytest.raises(UnknownNameError, match="executor must be one of 'local', 'ray'; got 'slurm'"):
        RunOptions(executor="slurm")
    with pytest.raises(InvalidArgumentError, match="chunk_size must be an integer >= 1, got 0"):
        RunOptions(chunk_size=0)


def test_user_mistakes_are_one_line(capsys):
    with pytest.raises(SystemExit) as stop:
        cli.main(["evaluate", "--scenario", "paper_3d", "--episodes", "1"])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cbf-marl: error: scenario must be one of") and "\n" not in err


def test_version(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--version"])
    from cbf_marl import __version__

    assert capsys.readouterr().out.strip() == f"cbf-marl {__version__}"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["reproduce", "--trials", "0"], "--trials: expected an integer >= 1, got 0"),
        (["evaluate", "--episodes", "x"], "--episodes: expected an integer >= 1, got 'x'"),
        (["evaluate", "--seed", "-1"], "--seed: expected an integer >= 0, got -1"),
        (["evaluate", "--policy", "PD"], "--policy: 'PD' is neither 'pd', 'random' nor a model.zip file"),
        (["evaluate", "--resume"], "--resume and --overwrite need --out"),
    ],
)
def test_mistakes_are_one_line_before_any_work(argv, message, capsys):
    with pytest.raises(SystemExit) as stop:
        cli.main(argv)
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert message in err[-1]


def test_output_folder_checked_before_any_work(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(SystemExit) as stop:
        cli.main(["reproduce", "--quick", "--out", str(blocker / "results")])
    assert stop.value.code == 2 and "--out: cannot write to" in capsys.readouterr().err


def test_ctrl_c_exits_130_naming_resume(monkeypatch, tmp_path, capsys):
    def interrupted(config):
        raise KeyboardInterrupt

    monkeypatch.setattr("cbf_marl.experiments.paper.reproduce", interrupted)
    monkeypatch.setattr("sys.argv", ["cbf-marl", "reproduce", "--out", str(tmp_path)])
    with pytest.raises(SystemExit) as stop:
        cli.main(["reproduce", "--out", str(tmp_path)])
    assert stop.value.code == 130
    assert f"cbf-marl reproduce --out {tmp_path} --resume" in capsys.readouterr().err


def test_debug_shows_the_traceback():
    with pytest.raises(UnknownNameError):
        cli.main(["--debug", "evaluate", "--scenario", "paper_3d", "--episodes", "1"])


def test_a_missing_extra_names_its_pip_install(monkeypatch, tmp_path, capsys):
    """Without stable-baselines3, ``train`` and ``evaluate --policy model.zip`` say what to install."""
    import builtins

    real_import = builtins.__import__

    def no_sb3(name, *args, **kwargs):
        if name.startswith("stable_baselines3"):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_sb3)
    model = tmp_path / "model.zip"
    model.write_bytes(b"")
    for argv in (["train", "--out", str(tmp_path / "run")], ["evaluate", "--policy", str(model), "--episodes", "1"]):
        with pytest.raises(SystemExit) as stop:
            cli.main(argv)
        assert stop.value.code == 2
        assert 'pip install "cbf-marl[train]"' in capsys.readouterr().err
