"""Speed on a busy machine: the default configuration against the best single-thread one.

    python benchmarks/bench_contention.py [--sections reproduce filter engine] [--repeats 2]

Each section runs three ways in one run: idle; with one competing busy process per core minus
one; with as many competing busy processes as cores (each a Python loop, ended when the
section ends). It prints the default configuration's time (or rate), the best single-thread
configuration's, and their ratio (default / single for times, single / default for rates, so
< 1 means the default is faster). Medians of ``--repeats`` interleaved runs.

- ``reproduce``: ``cbf-marl reproduce --quick --no-progress`` in a subprocess. Default: as
  installed (every CPU as a worker process); single: ``--workers 1`` and ``NUMBA_NUM_THREADS=1``.
- ``filter``: ``SafetyFilter(parallel_env())`` steps/s, N = 20, PD on observations (one env,
  serial kernels by design: a batch of one never starts a thread pool).
- ``engine``: ``ShieldedEngine``, N = 20, B = 1024, robot-steps/s (parallel kernels by default).

Asserts nothing about time.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BUSY = "import time\nend = time.time() + {seconds}\nwhile time.time() < end:\n    pass\n"


def cores() -> int:
    return len(os.sched_getaffinity(0))


class Busy:
    """``n`` competing processes that spin until the block ends (at most ``seconds``)."""

    def __init__(self, n: int, seconds: float = 1800.0):
        self.n, self.seconds = n, seconds
        self.procs: list[subprocess.Popen] = []

    def __enter__(self):
        code = BUSY.format(seconds=self.seconds)
        self.procs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(self.n)]
        time.sleep(0.5)
        return self

    def __exit__(self, *exc):
        for proc in self.procs:
            proc.kill()
            proc.wait()


def time_reproduce(single: bool) -> float:
    env = dict(os.environ)
    command = ["cbf-marl", "reproduce", "--quick", "--no-progress"]
    if single:
        env["NUMBA_NUM_THREADS"] = "1"
        command += ["--workers", "1"]
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        subprocess.run([*command, "--out", out], check=True, env=env, capture_output=True)
        return time.perf_counter() - start


def _in_subprocess(code: str, single: bool) -> float:
    env = dict(os.environ)
    if single:
        env["NUMBA_NUM_THREADS"] = "1"
    here = Path(__file__).parent
    done = subprocess.run([sys.executable, "-c", code], check=True, env=env, capture_output=True, text=True, cwd=here)
    return float(done.stdout.strip().splitlines()[-1])


FILTER = """
import time
from cbf_marl import rendezvous_v0
from cbf_marl.policies import PDPolicy
from cbf_marl.wrappers import SafetyFilter
env = SafetyFilter(rendezvous_v0.parallel_env())
pd = PDPolicy.from_env(env)
rates = []
for seed in range(4):
    obs, _ = env.reset(seed=seed)
    steps, start = 0, time.perf_counter()
    while env.agents:
        obs, *_ = env.step({a: pd(obs[a]) for a in env.agents})
        steps += 1
    rates.append(steps / (time.perf_counter() - start))
print(sorted(rates)[len(rates) // 2])
"""

ENGINE = """
from bench_step import time_steps, warm_engine
from cbf_marl.scenarios import make_scenario
scenario = make_scenario("paper_2d")
engine, shielded = warm_engine(scenario, 1024, "auto")
print(1024 * 20 / min(time_steps(engine, shielded, scenario, 30) for _ in range(3)))
"""


def rate_filter(single: bool) -> float:
    return _in_subprocess(FILTER, single)


def rate_engine(single: bool) -> float:
    return _in_subprocess(ENGINE, single)


SECTIONS = {
    "reproduce": ("`reproduce --quick` wall time, s", time_reproduce, "time"),
    "filter": ("`SafetyFilter(parallel_env())` steps/s, N = 20", rate_filter, "rate"),
    "engine": ("`ShieldedEngine` robot-steps/s, N = 20, B = 1024", rate_engine, "rate"),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sections", nargs="+", default=list(SECTIONS), choices=list(SECTIONS))
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    n = cores()
    print(f"{n} cores; OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(unset: cbf-marl sets PASSIVE)')}")
    for name in args.sections:
        title, measure, kind = SECTIONS[name]
        print(f"\n## {title}\n")
        print("| competing busy processes | default | best single-thread | ratio |")
        print("|---|---|---|---|")
        for load in (0, n - 1, n):
            with Busy(load):
                runs: dict[bool, list[float]] = {False: [], True: []}
                for _ in range(args.repeats):
                    for single in (False, True):  # interleaved
                        runs[single].append(measure(single))
            default, single = statistics.median(runs[False]), statistics.median(runs[True])
            ratio = default / single if kind == "time" else single / default
            fmt = (lambda x: f"{x:.1f} s") if kind == "time" else (lambda x: f"{x:,.0f}")
            print(f"| {load} | {fmt(default)} | {fmt(single)} | {ratio:.2f} |", flush=True)


if __name__ == "__main__":
    main()
