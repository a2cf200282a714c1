import math
import os

import pytest

from jaxrisk.planner.workers import WorkerPool


def test_worker_pool_runs_calls_in_other_processes_and_reports_errors():
    pool = WorkerPool(2)
    try:
        futures = [pool.submit(math.comb, n, 2) for n in range(2, 12)]
        assert [f.result() for f in futures] == [n * (n - 1) // 2 for n in range(2, 12)]
        assert os.getpid() not in {pool.submit(os.getpid).result() for _ in range(4)}
        with pytest.raises(RuntimeError, match="ValueError"):
            pool.submit(math.sqrt, -1.0).result()
        assert pool.submit(math.sqrt, 4.0).result() == 2.0  # a failed call leaves the worker usable
    finally:
        pool.close()
    with pytest.raises(ValueError, match="at least one"):
        WorkerPool(0)
