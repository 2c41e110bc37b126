"""Running a benchmark's independent jobs side by side, in fresh processes.

Each job runs in a process of its own (``spawn``: nothing is inherited from the parent, so a job
gives the same numbers whether it runs alone or beside others). A failing job stops the run: the
jobs not yet started are cancelled instead of being waited for.
"""
from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Callable, Sequence


def pool_map(fn: Callable, items: Sequence, workers: int) -> list:
    """``[fn(item) for item in items]``, in order, with ``workers`` processes (1: in this process).

    ``fn`` and the items must pickle (a module-level function, ``functools.partial`` of one).
    """
    if workers == 1:
        return [fn(item) for item in items]
    pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"))
    try:
        results = list(pool.map(fn, items))
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    return results
