"""benchmarks/workers.pool_map: the benchmarks' jobs side by side, results in order, a failure stops the run."""
import math
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from workers import pool_map  # noqa: E402


@pytest.mark.parametrize("workers", [1, 2])
def test_pool_map_returns_in_order_and_reports_each_job(workers):
    done = []
    assert pool_map(math.sqrt, [16.0, 1.0, 9.0], workers, on_done=done.append) == [4.0, 1.0, 3.0]
    assert sorted(done) == [1.0, 3.0, 4.0]


@pytest.mark.parametrize("workers", [1, 2])
def test_pool_map_raises_a_job_error(workers):
    with pytest.raises(ValueError, match="math domain error"):
        pool_map(math.sqrt, [4.0, -1.0, 9.0], workers)


def fail_or_sleep(seconds: float) -> float:
    """A job: fails at once for a negative ``seconds``, else sleeps that long."""
    if seconds < 0:
        raise ValueError("this job fails")
    time.sleep(seconds)
    return seconds


def test_a_failing_job_stops_the_run_without_waiting_for_the_others():
    start = time.monotonic()
    with pytest.raises(ValueError, match="this job fails"):
        pool_map(fail_or_sleep, [-1.0, 20.0, 20.0, 20.0, 20.0], 2)
    assert time.monotonic() - start < 15  # the four 20 s jobs would take 40 s on 2 workers
