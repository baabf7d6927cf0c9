"""Table 3's chunks (9 configurations x 100 episodes, chunks of 25) locally and on Ray with 1 and 2 workers.

    python benchmarks/bench_ray.py [--trials 100]

Ray workers run numba with one thread each (NUMBA_NUM_THREADS=1), so the worker count is the
parallelism; the local run uses numba's own threads on both cores. On a 2-core machine the best
Ray can show is about 2x over one worker, minus Ray's start-up and scheduling.
"""

from __future__ import annotations

import argparse
import time

from cbf_marl.experiments.executors import LocalExecutor, RayExecutor, run_chunks
from cbf_marl.experiments.paper import ReproduceConfig, table3_chunks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=100)
    args = parser.parse_args()
    import ray

    chunks = table3_chunks(ReproduceConfig(trials=args.trials))
    print(f"| executor | workers | wall time s ({len(chunks)} chunks) |")
    print("|---|---|---|")
    start = time.perf_counter()
    run_chunks(chunks, LocalExecutor())
    print(f"| local (numba threads) | 1 process | {time.perf_counter() - start:.1f} |", flush=True)
    for workers in (1, 2):
        start = time.perf_counter()
        executor = RayExecutor(num_cpus=workers, runtime_env={"env_vars": {"NUMBA_NUM_THREADS": "1"}})
        started = time.perf_counter() - start
        run_chunks(chunks, executor)
        print(f"| ray | {workers} | {time.perf_counter() - start:.1f} (start-up {started:.1f}) |", flush=True)
        ray.shutdown()


if __name__ == "__main__":
    main()
