"""How many threads torch and numba use in this process, and how their idle threads wait.

Why (issue 15): an episode alternates numba parallel kernels (``prange`` over plans, worlds,
tiles: iLQR, leaders, rasterizer, point counts) and torch ops (the policies' convolutions).
Both keep a pool of worker threads, and by default both are GNU OpenMP pools that *spin*
(busy-wait, about 300,000 iterations) after each parallel region before they sleep. On a
2-core machine, numba's spinning workers steal the cores torch's intra-op threads are waiting
for, and the other way round; beside a busy process it is worse (a 2-thread ``conv1d`` of the
U-Net's size: 0.25 ms alone, 19 ms beside a busy process). ``mpa eval --workers 2`` runs two
such processes on two cores, so every episode paid this.

:func:`configure`, called once per process before numba or torch do parallel work, fixes it:

* **cores**: the cores this process may use: ``os.sched_getaffinity`` (what taskset, cgroups'
  cpusets and schedulers give it), or the share its pool gives it: a worker of a pool of ``W``
  workers gets ``max(1, cores // W)`` (:func:`worker_share`), so workers x threads <= cores.
* **threads**: torch's intra-op threads and numba's are set to that number of cores. A library
  not imported yet reads it from the environment when it loads (``OMP_NUM_THREADS``: torch's
  default; ``NUMBA_NUM_THREADS``: the size of numba's pool and the default of every Python
  thread, the viewer's callback threads included), so configure() costs no import; a library
  already imported is set directly (``torch.set_num_threads`` and, at the first call,
  ``torch.set_num_interop_threads``; ``numba.set_num_threads``, which holds for the calling
  thread, at most the pool's size).
* **short spin**: ``GOMP_SPINCOUNT=10000`` (GNU OpenMP, torch's and numba's: an idle worker
  spins 10,000 iterations, about 10 us, instead of 300,000, then sleeps) and ``KMP_BLOCKTIME=1``
  (1 ms, the same for Intel's OpenMP), set in the environment before the OpenMP runtime loads
  (it reads them once, when ``import torch`` or numba's first parallel kernel loads it) and
  inherited by worker processes (spawned: they read them before they import anything).
  ``NUMBA_THREADING_LAYER=omp``: numba's pool is then an OpenMP pool with the same short spin.
  Measured (``python -m bench.bench_threads``, docs/benchmarks.md, 20-step ``mpa:ltf`` on a
  quiet machine): the default spin 2.7 s alone, 11.6 s beside two busy processes; no spin at all
  (``OMP_WAIT_POLICY=PASSIVE``) 4.8 s / 7.2 s (every wake-up costs a futex, and an episode runs
  thousands of small parallel regions); the short spin 2.7 s / 6.1 s: as fast as the default
  alone and faster than passive beside busy processes. ``workqueue`` (numba's non-OpenMP layer)
  is not safe when two Python threads launch parallel kernels at the same time (numba aborts the
  process: "Concurrent access has been detected"); the viewer drives the engine from viser's
  callback threads and its play loop, serialised today only by the app's lock, while the omp
  layer is safe for concurrent calls. ``tbb`` is not installed here (a user who has it can ask
  for it, below). So omp + a short spin.

Values the user set win: ``MPA_THREADS=N`` (the threads of every MPA process, worker or not),
and ``OMP_WAIT_POLICY``, ``GOMP_SPINCOUNT``, ``KMP_BLOCKTIME``, ``NUMBA_THREADING_LAYER`` already
in the environment are kept (a wait policy of the user's also leaves ``GOMP_SPINCOUNT`` unset);
``OMP_NUM_THREADS`` and ``NUMBA_NUM_THREADS``, when the user set them, are upper bounds. The
variables MPA set itself are listed in ``MPA_THREADS_SET``, so that a worker process,
which inherits them, does not take them for the user's.

Thread counts do not change results: the ``prange`` loops are over independent items, and the
tests check that an episode with 1 and 2 threads gives byte-identical records.

This module imports only the standard library at import time; numba and torch lazily."""

from __future__ import annotations

import os
import sys

#: the environment variables set here when the user has not: the OpenMP runtimes' wait policy
#: and numba's threading layer. They must be in place before the OpenMP runtime / numba's
#: threading layer start.
WAIT_ENV = {"GOMP_SPINCOUNT": "10000", "KMP_BLOCKTIME": "1", "NUMBA_THREADING_LAYER": "omp"}
#: what the user may have chosen instead (kept as given; a wait policy of theirs also keeps
#: GOMP_SPINCOUNT unset, so that libgomp follows their policy)
USER_WAIT_ENV = ("OMP_WAIT_POLICY", *WAIT_ENV)
#: the thread-count variables: set here (for torch / numba to read when they load) when the
#: library is not loaded yet; a value the user set is an upper bound.
COUNT_ENV = ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS")
#: names of the variables above that MPA (not the user) set; inherited by worker processes,
#: which then do not take them for the user's
MARK_ENV = "MPA_THREADS_SET"

_state: dict = {}  # the last configuration of this process (threads, cores, ...)
_user: dict[str, str] = {}  # the variables as the user gave them, read at the first configure


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity; the CPU count where there is none)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def worker_share(workers: int, cores: int | None = None) -> int:
    """The cores of one of ``workers`` worker processes: max(1, cores // workers)."""
    return max(1, (available_cores() if cores is None else int(cores)) // max(1, int(workers)))


def _positive(text: str | None) -> int | None:
    """A positive int (None when absent or not a positive int)."""
    try:
        value = int(str(text).strip())
    except ValueError:
        return None
    return value if value >= 1 else None


def _set_env(name: str, value: str) -> None:
    os.environ[name] = value
    marked = [m for m in os.environ.get(MARK_ENV, "").split(",") if m]
    if name not in marked:
        os.environ[MARK_ENV] = ",".join([*marked, name])


def configure(cores: int | None = None) -> dict:
    """Size this process's torch and numba threads and make their idle threads wait without
    spinning long. ``cores``: the cores this process may use (default: its affinity, or what an
    earlier call decided); ``MPA_THREADS`` in the environment overrides it. Safe to call more
    than once (a later call with ``cores`` re-sizes the threads; the wait policy is fixed at the
    first). Imports neither torch nor numba: a library not loaded yet reads the settings from
    the environment when it loads. Returns what it decided: threads, cores, the wait settings,
    and ``late``: the settings that came too late (the OpenMP runtime or numba's threading layer
    had already started)."""
    first = not _state
    late: list[str] = []
    torch_loaded = "torch" in sys.modules
    numba_loaded = "numba" in sys.modules
    if first:
        marked = set(os.environ.get(MARK_ENV, "").split(","))
        for name in ("MPA_THREADS", *COUNT_ENV, *USER_WAIT_ENV):
            if name in os.environ and name not in marked:
                _user[name] = os.environ[name]
        for name, value in WAIT_ENV.items():
            if name == "GOMP_SPINCOUNT" and "OMP_WAIT_POLICY" in _user:
                continue  # the user's policy decides how long idle threads spin
            if name not in _user:
                _set_env(name, value)
                if torch_loaded and name != "NUMBA_THREADING_LAYER":
                    late.append(name)  # torch's OpenMP runtime read its environment when it loaded
        if numba_loaded:
            from numba.core import config as numba_config
            from numba.np.ufunc import parallel

            if parallel._is_initialized:
                late.append("NUMBA_THREADING_LAYER")
            else:
                numba_config.THREADING_LAYER = os.environ["NUMBA_THREADING_LAYER"]

    override = _positive(_user.get("MPA_THREADS"))
    if override is not None:
        threads = override
    else:
        if cores is not None:
            threads = max(1, int(cores))
        elif _state:
            threads = _state["threads"]
        else:
            threads = available_cores()
        threads = min(threads, _positive(_user.get("OMP_NUM_THREADS")) or threads)

    # numba first: starting its OpenMP pool sets the OpenMP thread count, which torch reads
    numba_threads = _numba_threads(threads, late) if numba_loaded else None
    if not numba_loaded:
        cap = _positive(_user.get("NUMBA_NUM_THREADS"))
        _set_env("NUMBA_NUM_THREADS", str(min(threads, cap or threads)))  # numba's pool size, read at its import
    torch_threads = _torch_threads(threads, first) if torch_loaded else None
    if not torch_loaded:
        _set_env("OMP_NUM_THREADS", str(threads))  # torch's default intra-op threads, read at its import
    _state.update(
        threads=threads,
        cores=available_cores(),
        torch_threads=torch_threads,
        numba_threads=numba_threads,
        wait={name: os.environ.get(name) for name in USER_WAIT_ENV},
    )
    _state["late"] = sorted(set(_state.get("late", [])) | set(late))
    return dict(_state)


def _numba_threads(threads: int, late: list[str]) -> int:
    """Numba, already imported: the calling thread's count, at most its pool's size (other
    Python threads keep the pool's size)."""
    import numba

    n = min(threads, numba.config.NUMBA_NUM_THREADS)
    numba.set_num_threads(n)  # starts numba's threading layer (with the layer chosen above)
    return n


def _torch_threads(threads: int, first: bool) -> int:
    """Torch, already imported: its intra-op threads (and, at the first call, inter-op)."""
    import torch

    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    if first:
        try:
            torch.set_num_interop_threads(threads)
        except RuntimeError:  # inter-op work already ran (or it was set before): keep it
            pass
    return torch.get_num_threads()


def state() -> dict:
    """The last :func:`configure` of this process ({} before the first)."""
    return dict(_state)


def threads_now() -> dict:
    """The thread counts in effect for the calling thread (for tests and benchmarks); imports
    numba and torch."""
    import numba
    import torch
    from numba.np.ufunc import parallel

    return {
        "torch": torch.get_num_threads(),
        "torch_interop": torch.get_num_interop_threads(),
        "numba": numba.get_num_threads(),
        "numba_pool": numba.config.NUMBA_NUM_THREADS,
        "numba_layer": numba.threading_layer() if parallel._is_initialized else None,
        "cores": available_cores(),
        **{name: os.environ.get(name) for name in USER_WAIT_ENV},
    }


def probe(_job=None, *_shared) -> dict:
    """A task for ``mpa.parallel.run_tasks``: the thread counts of the worker that runs it."""
    return threads_now()
