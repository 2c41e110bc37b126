"""benchmarks/workers.pool_map: the benchmarks' jobs side by side, results in order, a failure stops the run."""
import math
import sys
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
