"""Where chunks run: in this process, on a local process pool, and on Ray with 1 and 2 workers.

    python benchmarks/bench_ray.py [--trials 100] [--sections chunks cli]

``chunks``: Table 3's chunks (9 configurations x ``--trials`` episodes, chunks of 25) through
``run_chunks`` on each executor. ``cli``: ``cbf-marl reproduce --quick --no-progress`` with
``--executor local`` and ``--executor ray`` (2 CPUs), wall time of the whole command, and
whether their ``table3.csv`` are byte-identical. Worker processes (pool or Ray) run their
kernels single-threaded, so the worker count is the parallelism. Asserts nothing about time.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

from cbf_marl.experiments.executors import LocalExecutor, RayExecutor, run_chunks
from cbf_marl.experiments.paper import table3_chunks
from cbf_marl.experiments.paper_setup import ReproduceConfig


def section_chunks(trials: int) -> None:
    import ray

    chunks = table3_chunks(ReproduceConfig(trials=trials))
    print(f"\n## Table 3's {len(chunks)} chunks\n")
    print("| executor | workers | wall time s |")
    print("|---|---|---|")
    for workers in (1, 2):
        start = time.perf_counter()
        run_chunks(chunks, LocalExecutor(workers))
        where = "this process" if workers == 1 else f"{workers} processes"
        print(f"| local | {where} | {time.perf_counter() - start:.1f} |", flush=True)
    for workers in (1, 2):
        start = time.perf_counter()
        executor = RayExecutor(num_cpus=workers)
        started = time.perf_counter() - start
        run_chunks(chunks, executor)
        print(f"| ray | {workers} | {time.perf_counter() - start:.1f} (start-up {started:.1f}) |", flush=True)
        ray.shutdown()


def section_cli() -> None:
    print("\n## `cbf-marl reproduce --quick`, local against Ray (2 CPUs)\n")
    print("| executor | wall time s |")
    print("|---|---|")
    tables = {}
    with tempfile.TemporaryDirectory() as tmp:
        for executor in ("local", "ray"):
            out = Path(tmp) / executor
            command = ["cbf-marl", "reproduce", "--quick", "--no-progress", "--out", str(out), "--executor", executor]
            start = time.perf_counter()
            subprocess.run(command, check=True, capture_output=True)
            print(f"| {executor} | {time.perf_counter() - start:.1f} |", flush=True)
            tables[executor] = (out / "table3.csv").read_bytes()
    print(f"\ntable3.csv byte-identical: {tables['local'] == tables['ray']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--sections", nargs="+", default=["chunks", "cli"], choices=["chunks", "cli"])
    args = parser.parse_args()
    for name in args.sections:
        section_chunks(args.trials) if name == "chunks" else section_cli()


if __name__ == "__main__":
    main()
