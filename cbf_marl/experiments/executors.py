"""Where chunks of episodes run (the *executor*): in this process, or on a Ray cluster; with checkpoints.

A run is a list of :class:`Chunk` s, each a plain description of a batch of seeded episodes
(``run_chunk`` turns it into an :class:`~cbf_marl.experiments.EpisodeBatch` on the batched
engine: never one task per step). An executor maps chunks to results; :func:`run_chunks`
writes each result to ``checkpoint_dir`` as it arrives and, with ``resume=True``, skips the
chunks already there, so an interrupted run loses only the chunks in flight. Chunk seeds come
from the run's seed and the chunk's index (``SeedSequence.spawn``), never from a worker, so a
result is the same on any executor and any number of workers. (How the arithmetic runs,
numpy or numba, is ``compute``, a :func:`run_episodes` argument; see :data:`cbf_marl.COMPUTES`.)
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cbf_marl import _compiled
from cbf_marl._validation import check_choice, check_count
from cbf_marl.backends import COMPUTES
from cbf_marl.errors import CheckpointError, InvalidArgumentError, MissingDependencyError, UnknownNameError
from cbf_marl.experiments.runner import EpisodeBatch, run_episodes
from cbf_marl.policies import load_policy
from cbf_marl.scenarios import make_scenario

EXECUTORS = ("local", "ray")
"""Where chunks run: ``"local"`` (this process, one after another) or ``"ray"``."""


def chunk_seeds(seed: int, n_chunks: int, chunk_size: int) -> list[list[int]]:
    """Episode seeds of every chunk: chunk ``c`` draws ``chunk_size`` seeds from the ``c``-th
    child of ``SeedSequence(seed)``."""
    children = np.random.SeedSequence(seed).spawn(n_chunks)
    return [[int(s) for s in child.generate_state(chunk_size, dtype=np.uint32)] for child in children]


def episode_chunks(seed: int, episodes: int, chunk_size: int) -> list[list[int]]:
    """Seeds of ``episodes`` episodes in chunks of at most ``chunk_size`` (the last one shorter):
    the first ``episodes`` of :func:`chunk_seeds` ``(seed, n_chunks, size)``, chunk by chunk."""
    if episodes < 1 or chunk_size < 1:
        raise InvalidArgumentError(f"episodes and chunk_size must be >= 1, got {episodes} and {chunk_size}")
    size = min(chunk_size, episodes)
    n_chunks = -(-episodes // size)
    seeds = chunk_seeds(seed, n_chunks, size)
    seeds[-1] = seeds[-1][: episodes - size * (n_chunks - 1)]
    return seeds


@dataclass(frozen=True)
class Chunk:
    """A batch of seeded episodes of one configuration, as plain data (picklable, JSON-able).

    Attributes:
        key: unique name, also the checkpoint file name.
        scenario: scenario name. changes: its changed fields (``gamma``, ``radius``, ...).
        scheme: filter scheme. seeds: one per episode.
        policy: ``"pd"`` (the scenario's PD on the true state), ``"random"`` or a model path.
        run_kwargs: more :func:`run_episodes` arguments.
    """

    key: str
    scenario: str
    scheme: str
    seeds: tuple[int, ...]
    changes: dict = field(default_factory=dict)
    policy: str = "pd"
    run_kwargs: dict = field(default_factory=dict)


def run_chunk(chunk: Chunk) -> EpisodeBatch:
    """Run one chunk (in whichever process the executor chose)."""
    scenario = make_scenario(chunk.scenario, **chunk.changes)
    if chunk.scheme == "orca":  # the velocity method of the benchmark's comparison, not a filter
        from cbf_marl.experiments.orca import OrcaOptions, run_orca

        kwargs = dict(chunk.run_kwargs)
        options = OrcaOptions(**kwargs.pop("orca", {}))
        return run_orca(scenario, seeds=list(chunk.seeds), options=options, **kwargs)
    policy: Callable[[np.ndarray], np.ndarray] | None = None
    if chunk.policy == "random":
        from cbf_marl.policies import RandomPolicy

        policy = RandomPolicy(bound=2.0, seed=int(chunk.seeds[0]))
    elif chunk.policy != "pd":
        policy = load_policy(chunk.policy)
    return run_episodes(scenario, chunk.scheme, seeds=list(chunk.seeds), policy=policy, **chunk.run_kwargs)


def _one_thread_call(fn: Callable, chunk: Chunk):
    """``fn(chunk)`` with this worker's kernels single-threaded (the parallelism is the workers)."""
    _compiled.use_one_thread()
    return fn(chunk)


class LocalExecutor:
    """Chunks on this machine: one after another in this process (``workers=1``, the default
    in Python), or on a pool of ``workers`` processes, each running its kernels single-threaded,
    yielded as they finish.

    Parallelism over independent chunks instead of threads inside each step: a busy machine
    slows a process pool down gracefully, while fine-grained parallel regions stall on every
    descheduled thread. ``fn`` and the chunks must pickle for ``workers > 1``.
    """

    name = "local"

    def __init__(self, workers: int = 1):
        self.workers = check_count("workers", workers)

    def map(self, fn: Callable, chunks: Sequence[Chunk]) -> Iterator[tuple[Chunk, object]]:
        workers = min(self.workers, len(chunks))
        if workers <= 1:
            for chunk in chunks:
                yield chunk, fn(chunk)
            return
        import multiprocessing
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        context = multiprocessing.get_context("spawn")  # no fork of a process with threads
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=context)
        finished = False
        try:
            with _compiled.one_thread_environment():  # the workers start here: one thread each
                pending = {pool.submit(_one_thread_call, fn, chunk): chunk for chunk in chunks}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    yield pending.pop(future), future.result()
            finished = True
        finally:
            if not finished:  # interrupted, failed or closed early: stop the workers' chunks now
                for process in list(getattr(pool, "_processes", {}).values()):
                    process.terminate()
            pool.shutdown(wait=finished, cancel_futures=True)


class RayExecutor:
    """Chunks as Ray tasks, retried if a worker dies (``max_retries``), yielded as they finish.

    Args:
        address: a running cluster's address (``"auto"``, ``"ray://host:10001"``, ...); None
            starts a local Ray instance.
        num_cpus: CPUs of a local instance (None: all).
        max_retries: retries of a task whose worker died.
        runtime_env: Ray runtime environment of the workers (e.g. ``{"env_vars": {...}}``);
            :data:`~cbf_marl._compiled.ONE_THREAD_ENV` (numba and BLAS threads 1) is added unless
            it sets them, and every task runs its
            kernels single-threaded, so workers x threads never exceeds the CPUs.
    """

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        *,
        num_cpus: int | None = None,
        max_retries: int = 3,
        runtime_env: dict | None = None,
    ):
        try:
            import ray
        except ImportError as error:
            raise MissingDependencyError("executor='ray' needs Ray", extra="ray") from error
        self.ray = ray
        self.max_retries = max_retries
        if not ray.is_initialized():
            kwargs = {"address": address} if address else {"num_cpus": num_cpus, "include_dashboard": False}
            env = dict(runtime_env or {})
            env["env_vars"] = {**_compiled.ONE_THREAD_ENV, **env.get("env_vars", {})}
            ray.init(log_to_driver=False, runtime_env=env, **kwargs)

    def map(self, fn: Callable, chunks: Sequence[Chunk]) -> Iterator[tuple[Chunk, object]]:
        ray = self.ray
        remote = ray.remote(max_retries=self.max_retries, num_cpus=1)(_one_thread_call)
        pending = {remote.remote(fn, chunk): chunk for chunk in chunks}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                yield pending.pop(ref), ray.get(ref)


def make_executor(name: str = "local", address: str | None = None, *, workers: int | None = None, **kwargs):
    """``"local"`` (``workers`` processes; None: every CPU this process may use) or ``"ray"``
    (with an optional cluster address)."""
    if name == "local":
        if address is not None:
            raise InvalidArgumentError("ray_address is only for executor='ray'")
        return LocalExecutor(_compiled.available_cpus() if workers is None else workers)
    if workers is not None:
        raise InvalidArgumentError("workers is only for executor='local' (Ray has its own: num_cpus)")
    if name == "ray":
        return RayExecutor(address, **kwargs)
    raise UnknownNameError(f"executor must be one of {', '.join(map(repr, EXECUTORS))}; got {name!r}")


def _fingerprint(chunks: Sequence[Chunk]) -> str:
    text = json.dumps([asdict(c) for c in chunks], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


_CHECKPOINT_SUFFIXES = (".npz", ".json")


def save_result(directory: Path, chunk: Chunk, result: object) -> Path:
    """Write ``result`` of ``chunk`` as data, never a pickle: an :class:`EpisodeBatch` as ``.npz``
    (its arrays, and its other fields as JSON), anything JSON-able as ``.json``; each file
    carries the chunk's key and fingerprint. Atomic: a killed run leaves no half file."""
    meta: dict[str, Any] = {"key": chunk.key, "fingerprint": _fingerprint([chunk])}
    if isinstance(result, EpisodeBatch):
        fields = vars(result)
        arrays = {name: value for name, value in fields.items() if isinstance(value, np.ndarray)}
        meta["fields"] = {name: value for name, value in fields.items() if name not in arrays}
        path, tmp = directory / f"{chunk.key}.npz", directory / f"{chunk.key}.tmp.npz"
        np.savez(tmp, __meta__=np.array(json.dumps(meta)), **arrays)  # type: ignore[arg-type]
    else:
        try:
            text = json.dumps({**meta, "result": result})
        except TypeError as error:
            raise InvalidArgumentError(
                f"checkpoints hold an EpisodeBatch or JSON data; chunk {chunk.key!r} returned {type(result).__name__}"
            ) from error
        path, tmp = directory / f"{chunk.key}.json", directory / f"{chunk.key}.tmp.json"
        tmp.write_text(text)
    tmp.replace(path)
    return path


def load_result(path: Path, chunk: Chunk) -> object:
    """The result in checkpoint ``path`` if it is ``chunk``'s, read without running any code.

    Raises:
        CheckpointError: the file is damaged, or holds another chunk (key or fingerprint differ).
    """
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["__meta__"]))
                arrays = {name: data[name] for name in data.files if name != "__meta__"}
        else:
            meta = json.loads(path.read_text())
    except Exception as error:  # any unreadable file is damaged, whatever the reader raised
        raise CheckpointError(f"checkpoint {path} is damaged ({type(error).__name__}: {error})") from error
    if meta.get("key") != chunk.key or meta.get("fingerprint") != _fingerprint([chunk]):
        raise CheckpointError(f"checkpoint {path} holds another chunk ({meta.get('key')!r}), not {chunk.key!r}")
    if path.suffix == ".npz":
        try:
            return EpisodeBatch(**meta["fields"], **arrays)
        except TypeError as error:
            raise CheckpointError(f"checkpoint {path} is damaged (fields: {error})") from error
    return meta["result"]


def _grew(finished: Sequence[Path], chunks: Sequence[Chunk]) -> bool:
    """Every finished checkpoint is one of ``chunks``, unchanged (its key and fingerprint): the run
    only gained chunks (a Table 3 column added, say), so resuming keeps them and runs the rest."""
    by_key = {c.key: c for c in chunks}
    for path in finished:
        chunk = by_key.get(path.stem)
        if chunk is None or path.suffix not in _CHECKPOINT_SUFFIXES:
            return False
        try:
            load_result(path, chunk)
        except CheckpointError:
            return False
    return True


def _finished(directory: Path) -> list[Path]:
    return sorted(p for p in directory.iterdir() if p.suffix in (*_CHECKPOINT_SUFFIXES, ".pkl") and p.stem != "run")


def check_checkpoints(checkpoint_dir: Path, resume: bool, overwrite: bool) -> None:
    """Raise if ``checkpoint_dir`` holds finished chunks of an earlier run and neither ``resume``
    nor ``overwrite`` says what to do with them: what :func:`run_chunks` raises, for a caller to
    ask before work of its own (``reproduce``'s warm-up)."""
    checkpoint_dir = Path(checkpoint_dir)
    finished = _finished(checkpoint_dir) if checkpoint_dir.is_dir() else []
    if finished and not (resume or overwrite):
        raise InvalidArgumentError(
            f"{checkpoint_dir} holds {len(finished)} finished chunk(s) of an earlier run: --resume keeps "
            "them, --overwrite discards them"
        )


def run_chunks(
    chunks: Sequence[Chunk],
    executor=None,
    *,
    checkpoint_dir: Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    fn: Callable = run_chunk,
    on_result: Callable[[Chunk], None] | None = None,
    meanwhile: Callable[[dict[str, object]], None] | None = None,
) -> dict[str, object]:
    """Run ``chunks`` on ``executor`` (default :class:`LocalExecutor`) and return ``{chunk.key: result}``.

    ``on_result(chunk)`` is called as each result arrives; ``meanwhile(results)`` after it, with
    every result so far (resumed ones included): work of this process that overlaps the
    executor's (its workers go on with the chunks already handed out while it runs).

    With ``checkpoint_dir`` every result is written there as it arrives (:func:`save_result`).
    ``resume=True`` loads the ones already there that belong to these chunks (each file is
    checked: a damaged or foreign one is named on stderr and its chunk run again; pickles are
    never loaded) and runs only the rest. Finished chunks are deleted only with
    ``overwrite=True``; a folder that has some and neither option raises.
    """
    executor = executor or LocalExecutor()
    keys = [c.key for c in chunks]
    if len(set(keys)) != len(keys):
        raise InvalidArgumentError("chunks must have unique keys")
    results: dict[str, object] = {}
    todo = list(chunks)
    if checkpoint_dir is not None:
        checkpoint_dir = Path(checkpoint_dir)
        checkpoint_dir.mkdir(parents=True, exist_ok=True)
        stamp = checkpoint_dir / "run.json"
        fingerprint = _fingerprint(chunks)
        finished = _finished(checkpoint_dir)
        if resume:
            changed = stamp.exists() and json.loads(stamp.read_text()).get("fingerprint") != fingerprint
            if changed and _grew(finished, chunks):
                print(
                    f"cbf-marl: resume: the run grew to {len(chunks)} chunks; "
                    f"its {len(finished)} finished ones are kept",
                    file=sys.stderr,
                )
            elif changed:
                raise InvalidArgumentError(
                    f"resume: the checkpoints in {checkpoint_dir} belong to a different run (other chunks or "
                    "seeds); use another --out, or --overwrite to discard them"
                )
            for chunk in chunks:
                for suffix in _CHECKPOINT_SUFFIXES:
                    path = checkpoint_dir / f"{chunk.key}{suffix}"
                    if path.exists():
                        try:
                            results[chunk.key] = load_result(path, chunk)
                        except CheckpointError as error:
                            print(f"cbf-marl: {error}; running that chunk again", file=sys.stderr)
            todo = [c for c in chunks if c.key not in results]
        elif finished and not overwrite:
            check_checkpoints(checkpoint_dir, resume, overwrite)
        elif finished:
            for old in finished:
                old.unlink()
        stamp.write_text(json.dumps({"fingerprint": fingerprint, "chunks": len(chunks)}) + "\n")
    for chunk, result in executor.map(fn, todo):
        results[chunk.key] = result
        if checkpoint_dir is not None:
            save_result(checkpoint_dir, chunk, result)
        if on_result is not None:
            on_result(chunk)
        if meanwhile is not None:
            meanwhile(results)
    return results


def concatenate(batches: Sequence[EpisodeBatch]) -> EpisodeBatch:
    """One :class:`EpisodeBatch` from several of the same configuration (episodes stacked)."""
    first = batches[0]
    fields: dict[str, Any] = {}
    for name, value in vars(first).items():
        if isinstance(value, np.ndarray):
            fields[name] = np.concatenate([getattr(b, name) for b in batches], axis=0)
        else:
            fields[name] = value
    return EpisodeBatch(**fields)


@dataclass(frozen=True)
class RunOptions:
    """How a batch of episodes runs, the same for ``reproduce``, ``benchmark`` and ``evaluate``
    (and their CLI commands, ``--executor``, ``--ray-address``, ``--workers``, ``--compute``,
    ``--resume``, ``--overwrite``).

    Attributes:
        executor: where chunks run, ``"local"`` or ``"ray"`` (:data:`EXECUTORS`).
        ray_address: a Ray cluster (None: start one locally); only with ``"ray"``.
        workers: processes of the local executor (None: every CPU this process may use; 1: in
            this process); only with ``"local"``.
        compute: how the arithmetic runs (:data:`cbf_marl.COMPUTES`).
        chunk_size: episodes per chunk (the unit of work and of checkpointing).
        resume: keep the finished chunks of an interrupted run of the same configuration.
        overwrite: discard the finished chunks in the checkpoint folder and run all.
    """

    executor: str = "local"
    ray_address: str | None = None
    workers: int | None = None
    compute: str = "auto"
    chunk_size: int = 25
    resume: bool = False
    overwrite: bool = False

    def __post_init__(self) -> None:
        check_choice("executor", self.executor, EXECUTORS)
        check_choice("compute", self.compute, COMPUTES)
        check_count("chunk_size", self.chunk_size)
        if self.workers is not None:
            check_count("workers", self.workers)

    def make_executor(self):
        """The executor these options name (:func:`make_executor`)."""
        return make_executor(self.executor, self.ray_address, workers=self.workers)

    def check_checkpoints(self, checkpoint_dir: Path) -> None:
        """:func:`check_checkpoints` with these options: before a run's own work, the error its
        :meth:`run` would raise on an earlier run's chunks."""
        check_checkpoints(checkpoint_dir, self.resume, self.overwrite)

    def run(
        self,
        chunks: Sequence[Chunk],
        checkpoint_dir: Path | None = None,
        *,
        executor=None,
        on_result: Callable[[Chunk], None] | None = None,
        meanwhile: Callable[[dict[str, object]], None] | None = None,
    ) -> dict[str, object]:
        """:func:`run_chunks` with these options (``executor``: one already made from them)."""
        return run_chunks(
            chunks, executor or self.make_executor(), checkpoint_dir=checkpoint_dir, resume=self.resume,
            overwrite=self.overwrite, on_result=on_result, meanwhile=meanwhile,
        )  # fmt: skip
