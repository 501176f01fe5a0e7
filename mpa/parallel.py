"""Run independent tasks in order of submission: in this process, on a local process pool
(spawn: numba's OpenMP runtime does not survive fork), or on Ray. Results come back in job
order, so every backend gives the same output."""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor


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
        task = ray.remote(fn)
        for ref in [task.remote(j, *shared) for j in jobs]:
            done(ray.get(ref))
    elif workers > 1:
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            for r in pool.map(fn, jobs, *[[s] * len(jobs) for s in shared]):
                done(r)
    else:
        for j in jobs:
            done(fn(j, *shared))
    return results
