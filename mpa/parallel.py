"""Run independent tasks in order of submission: in this process, on a local process pool
(spawn: numba's OpenMP runtime does not survive fork), or on Ray. Results come back in job
order, so every backend gives the same output. An MPAError raised in a worker reaches the
caller as the same error (FormatError pickles with its file and field), not as a pickling or
Ray wrapper error.

Every worker sizes its threads to its share of the cores before it runs a task
(``mpa.threads.configure``: a pool of W workers on C cores gives each max(1, C // W) torch and
numba threads), so workers x threads <= cores and no worker's OpenMP threads spin against
another's."""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor

from mpa.errors import MPAError
from mpa.threads import configure, worker_share


def _configured(fn: Callable, cores: int | None, job, *shared):
    """A Ray task: size this worker's threads, then run ``fn(job, *shared)``."""
    configure(cores)
    return fn(job, *shared)


def run_tasks(
    fn: Callable,
    jobs: list,
    *shared,
    workers: int = 1,
    ray_address: str | None = None,
    progress: Callable | None = None,
) -> list:
    """[fn(job, *shared) for job in jobs]; ``progress(result)`` after each."""
    results = []
    share = worker_share(min(workers, max(1, len(jobs))))  # one worker's cores

    def done(r):
        results.append(r)
        if progress:
            progress(r)

    if ray_address is not None:
        import ray

        ray.init(
            address=None if ray_address == "local" else ray_address,
            num_cpus=workers if ray_address == "local" else None,
            ignore_reinit_error=True,
            log_to_driver=False,
        )
        task = ray.remote(_configured)
        # a local Ray: this machine's cores among the workers; a cluster: each worker's own cores
        # (Ray sets OMP_NUM_THREADS to a task's CPUs, which configure() keeps as a bound)
        cores = share if ray_address == "local" else None
        for ref in [task.remote(fn, cores, j, *shared) for j in jobs]:
            try:
                result = ray.get(ref)
            except ray.exceptions.RayTaskError as exc:
                if isinstance(exc.cause, MPAError):  # a worker's bad-input error, as the worker raised it
                    raise exc.cause from None
                raise
            done(result)
    elif workers > 1:
        with ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn"), initializer=configure, initargs=(share,)
        ) as pool:
            for r in pool.map(fn, jobs, *[[s] * len(jobs) for s in shared]):
                done(r)
    else:
        for j in jobs:
            done(fn(j, *shared))
    return results
