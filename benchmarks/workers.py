"""Running a benchmark's independent jobs side by side, in fresh processes.

Each job runs in a process of its own (``spawn``: nothing is inherited from the parent, so a job
gives the same numbers whether it runs alone or beside others). A failing job stops the run: the
jobs not yet started are cancelled instead of being waited for.
"""
from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from typing import Callable, Sequence


def pool_map(fn: Callable, items: Sequence, workers: int, on_done: Callable[[object], None] | None = None) -> list:
    """``[fn(item) for item in items]``, in order, with ``workers`` processes (1: in this process).

    ``fn`` and the items must pickle (a module-level function, ``functools.partial`` of one).
    ``on_done(result)``, if given, runs in this process as each job finishes (in the order they
    finish), e.g. to report progress.
    """
    if workers == 1:
        results = []
        for item in items:
            results.append(fn(item))
            if on_done is not None:
                on_done(results[-1])
        return results
    pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"))
    try:
        futures = [pool.submit(fn, item) for item in items]
        for done in as_completed(futures):
            result = done.result()  # re-raises a job's error as soon as it finishes
            if on_done is not None:
                on_done(result)
        results = [future.result() for future in futures]
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    return results
