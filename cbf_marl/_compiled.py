"""The compiled path (numba): the same formulas as the numpy path, compiled from their source.

:func:`kernels` writes one Python file made of the source of :mod:`cbf_marl._formulas`, of every
scheme in :mod:`cbf_marl.schemes` (renamed ``scheme_<code>``), a generated
``scheme_rhs(code, ...)`` that dispatches on the registry code, and the loops of
:mod:`cbf_marl._kernel_source`; numba compiles that file. The file's name is the hash of its
text, so numba's on-disk cache can never serve code compiled from an older formula, and a
scheme registered at run time gets kernels of its own. Nothing here restates a formula.

Each kernel (a loop marked ``@kernel`` in :mod:`cbf_marl._kernel_source`) exists serial and
parallel (``<name>__parallel``); :func:`pick` takes the parallel one only for work large enough
to pay for a thread pool (see :data:`PARALLEL_MIN_WORK`). Only the numba back end
(:mod:`cbf_marl.backends.numba`) calls kernels.
"""

from __future__ import annotations

import ast
import contextlib
import hashlib
import importlib.util
import inspect
import os
import sys
import tempfile
import textwrap
import threading
from pathlib import Path
from types import ModuleType

import numpy as np

from cbf_marl import _formulas, _kernel_source, schemes
from cbf_marl.errors import MissingDependencyError

# Idle OpenMP threads sleep instead of spinning: on a busy machine a spinning worker takes a
# core from the main thread (and from other processes) between parallel regions. Read when the
# OpenMP layer loads, at the first parallel kernel; a value the user set is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("KMP_BLOCKTIME", "0")

try:  # optional dependency
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised where numba is missing
    numba = None  # type: ignore[assignment]
    HAVE_NUMBA = False

BLOCK = _kernel_source.BLOCK
"""Robots per block of a parallel kernel loop; the shield kernel's blocks hold whole envs up to it."""
FUSED_MARGIN_MAX = _kernel_source.FUSED_MARGIN_MAX
"""Up to this many robots (with more than one env and no sensing radius) the shield kernel's
blocks are whole envs, and it gives each env's lowest (10) in the same pass."""

PARALLEL_MIN_WORK = 100_000
"""Pair evaluations per call from which a kernel runs parallel (when numba has > 1 thread).
Below it a thread pool's start and wake-up cost more than the loop (measured in
``benchmarks/bench_step.py``); a batch of one 20-robot env is 400, 256 of them 102,400."""

HELPERS_WITHOUT_NRT = HAVE_NUMBA and hasattr(numba.core.cpu.CPUTargetOptions, "_nrt")
"""Compile the helpers (every function but the kernels and the ones marked ``@allocates``)
without numba's reference counting (its ``_nrt=False`` option, where this numba has it).

With it, every call of a helper that takes arrays increments and decrements each array's
reference count through the runtime, and numba does not prune those calls inside a loop with
branches, nor inline the helper: measured, a scan of 190 rows through :func:`qp_row_dot`
took 19 ns a row, 3.9 ns without (the loop written out by hand: 3.7 ns), and the centralized QP
of ``benchmarks/bench_centralized.py`` (N = 20, one thread) 83-94 -> 31-37 us an env, the
same bits. A helper borrows the arrays its kernel holds, so nothing is freed early."""

_MARKER = "# ----- compiled source starts below this line -----"
_HEADER = (
    "import numpy as np\nimport numba\n\nprange = numba.prange\n\n\ndef kernel(function):\n    return function\n\n"
    "\ndef allocates(function):\n    return function\n\n"
)
_lock = threading.Lock()
_modules: dict[tuple[str, ...], ModuleType] = {}


def _function_source(function, name: str) -> str:
    """``function``'s source without decorators, renamed ``name``."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(function)))
    node = tree.body[0]
    assert isinstance(node, ast.FunctionDef)
    node.decorator_list = []
    node.name = name
    return ast.unparse(node)


def _module_source(registered: tuple[schemes.Scheme, ...]) -> str:
    formulas = inspect.getsource(_formulas).replace("from __future__ import annotations\n", "")
    parts = [_HEADER, formulas]
    parts += [_function_source(s.rhs, f"scheme_{s.code}") for s in registered]
    args = "d, nx, ny, vx, vy, vix, viy, bend, t_c, gamma, r_s"
    dispatch = [f"def scheme_rhs(code, {args}):"]
    dispatch += [f"    if code == {s.code}:\n        return scheme_{s.code}({args})" for s in registered]
    dispatch.append("    return np.nan  # unreachable: codes come from the registry")
    parts.append("\n".join(dispatch))
    # the same dispatch around a loop over arrays: a branch per call, not per element, so the
    # compiler vectorizes the loop (a per-element dispatch keeps it scalar)
    arrays = "d[c], nx[c], ny[c], vx[c], vy[c], vix, viy, bend[c], t_c, gamma, r_s"
    dispatch = ["def scheme_rows(code, n, d, nx, ny, vx, vy, vix, viy, bend, t_c, gamma, r_s, out):"]
    for s in registered:
        loop = f"        for c in range(n):\n            out[c] = scheme_{s.code}({arrays})"
        dispatch.append(f"    if code == {s.code}:\n{loop}")
    parts.append("\n".join(dispatch))
    loops = inspect.getsource(_kernel_source).split(_MARKER, 1)[1]
    parts.append(loops)
    tree = ast.parse(loops)
    defined = [node for node in tree.body if isinstance(node, ast.FunctionDef)]
    kernels = kernel_names(loops)
    for node in defined:  # each kernel again, renamed, to be compiled parallel
        if node.name in kernels:
            text = ast.get_source_segment(loops, node)
            assert text is not None
            parts.append(text.replace(f"def {node.name}(", f"def {node.name}__parallel(", 1))
    helpers = _helper_names(formulas) + [f"scheme_{s.code}" for s in registered] + ["scheme_rhs", "scheme_rows"]
    helpers += [node.name for node in defined if node.name not in kernels]
    counted = _counted(defined, set(marked_names(loops, "allocates")))
    lean = ", _nrt=False" if HELPERS_WITHOUT_NRT else ""
    jit = [f"{n} = numba.njit(cache=True, error_model='numpy'{'' if n in counted else lean})({n})" for n in helpers]
    jit += [f"{n} = numba.njit(cache=True, error_model='numpy')({n})" for n in kernels]
    parallel = "numba.njit(parallel=True, cache=True, error_model='numpy')"
    jit += [f"{n}__parallel = {parallel}({n}__parallel)" for n in kernels]
    parts.append("\n".join(jit))
    return "\n\n".join(parts) + "\n"


def kernel_names(source: str | None = None) -> tuple[str, ...]:
    """The loops of :mod:`cbf_marl._kernel_source` marked ``@kernel`` (compiled serial and
    parallel), in source order: derived from the marks, never a list kept by hand."""
    return marked_names(source, "kernel")


def marked_names(source: str | None, mark: str) -> tuple[str, ...]:
    """The functions of :mod:`cbf_marl._kernel_source` (or ``source``) decorated ``@mark``."""
    if source is None:
        source = inspect.getsource(_kernel_source).split(_MARKER, 1)[1]
    functions = [node for node in ast.parse(source).body if isinstance(node, ast.FunctionDef)]
    marked = [f for f in functions if any(isinstance(d, ast.Name) and d.id == mark for d in f.decorator_list)]
    return tuple(f.name for f in marked)


def _counted(functions: list[ast.FunctionDef], allocating: set[str]) -> set[str]:
    """The helpers that keep reference counting: the ones marked ``@allocates`` and every one
    that calls such a helper, directly or through others (numba types a callee with its
    caller's flags, so an allocating callee needs a counting caller)."""
    calls = {f.name: {_called(n) for n in ast.walk(f)} for f in functions}
    counted = set(allocating)
    while True:
        more = {name for name, called in calls.items() if name not in counted and called & counted}
        if not more:
            return counted
        counted |= more


def _called(node: ast.AST) -> str:
    """The name a call calls (``""`` for other nodes)."""
    return node.func.id if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) else ""


def _helper_names(source: str) -> list[str]:
    return [node.name for node in ast.parse(source).body if isinstance(node, ast.FunctionDef)]


def _cache_dir() -> Path:
    base = os.environ.get("CBF_MARL_CACHE_DIR") or os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    for folder in (Path(base) / "cbf_marl", Path(tempfile.gettempdir()) / "cbf_marl"):
        try:
            folder.mkdir(parents=True, exist_ok=True)
            probe = folder / f".probe-{os.getpid()}"
            probe.write_text("")
            probe.unlink()
            return folder
        except OSError:
            continue
    raise OSError("no writable folder for cbf-marl's compiled kernels; set CBF_MARL_CACHE_DIR")  # pragma: no cover


def kernels() -> ModuleType:
    """The compiled module for the schemes registered now (built on first use, then cached)."""
    if not HAVE_NUMBA:
        raise MissingDependencyError("the compiled kernels need numba", extra="fast")
    count = schemes.registered_count()
    if _latest is not None and _latest[0] == count:  # every call of a step: skip the key
        return _latest[1]
    registered = schemes.all_schemes()
    key = tuple(s.name for s in registered)
    module = _modules.get(key)
    if module is not None:
        _remember(count, module)
        return module
    with _lock:
        if key in _modules:
            return _modules[key]
        text = _module_source(registered)
        digest = hashlib.sha256(text.encode()).hexdigest()[:16]
        path = _cache_dir() / f"kernels_{digest}.py"
        if not path.exists() or path.read_text() != text:
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(text)
            tmp.replace(path)  # atomic: concurrent workers never read half a file
        name = f"cbf_marl_kernels_{digest}"
        spec = importlib.util.spec_from_file_location(name, path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        _modules[key] = module
        _remember(count, module)
        return module


_latest: tuple[int, ModuleType] | None = None


def _remember(count: int, module: ModuleType) -> None:
    global _latest
    _latest = (count, module)


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        return os.cpu_count() or 1


def use_one_thread() -> None:
    """Run this process's kernels single-threaded (worker processes: workers x threads <= CPUs)."""
    if HAVE_NUMBA:
        numba.set_num_threads(1)


ONE_THREAD_ENV = {"NUMBA_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
"""What a worker process starts with (unless the user set it): one thread for numba and for the
BLAS under numpy and scipy. Measured: beside two busy workers, a 100 x 100 least-squares solve
with OpenBLAS's default threads took 147 ms; alone, 1.1 ms."""


@contextlib.contextmanager
def one_thread_environment():
    """Within it, processes started inherit :data:`ONE_THREAD_ENV` (a variable the user set is kept)."""
    added = {key: value for key, value in ONE_THREAD_ENV.items() if key not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for key in added:
            os.environ.pop(key, None)


def compiled_before(name: str) -> bool:
    """Whether numba's on-disk cache holds kernel ``name`` of the current kernel module (an
    earlier run compiled it): a hint for what to compile ahead, never read for correctness."""
    path = Path(kernels().__file__ or "")
    return any((path.parent / "__pycache__").glob(f"{path.stem}.{name}-*.nbi"))


def pick(name: str, work: int):
    """Kernel ``name``, parallel when ``work`` (pair evaluations) reaches :data:`PARALLEL_MIN_WORK`."""
    module = kernels()
    if work >= PARALLEL_MIN_WORK and numba.get_num_threads() > 1:
        return getattr(module, f"{name}__parallel")
    return getattr(module, name)


def grid(positions: np.ndarray, cell: float):
    """A uniform grid per env for the ``shield`` kernel: ``(order, sorted_keys, cells, n_y)``.

    Robot i's cell is ``floor((p_i - min_e p) / cell)``; its key ``c_x n_y + c_y`` with
    ``n_y`` = the largest ``c_y`` + 3, so the three cells ``c_y - 1 .. c_y + 1`` of a column
    are one key range, and robots sorted by key give each range by binary search.
    """
    low = np.stack([positions[..., 0].min(axis=1), positions[..., 1].min(axis=1)], axis=-1)[:, None]
    cells = np.floor((positions - low) / cell).astype(np.int64)
    n_y = int(cells[..., 1].max()) + 3
    keys = cells[..., 0] * n_y + cells[..., 1]
    order = np.argsort(keys, axis=1, kind="stable")
    return order, np.take_along_axis(keys, order, axis=1), cells, n_y


def extent(positions: np.ndarray) -> np.ndarray:
    """``(2,)`` the largest spread of any env's robots along x and along y (``positions (B, N, 2)``).
    Each coordinate is reduced apart: numpy reduces an axis with a last axis of 2 over ten times
    slower (0.3 ms for 10,000 robots)."""
    return np.array([float(np.ptp(positions[..., k], axis=1).max()) for k in range(2)])


GRID_MIN_AGENTS = 64
"""With a sensing radius, a neighbour grid pays off from about this many robots."""
