"""The studies' one worker pool (isapf.pool): in process, spawned workers, errors."""

from __future__ import annotations

import math

import pytest

from isapf import pool


def test_map_in_process_and_over_spawned_workers_agree():
    args = [(n,) for n in range(12)]
    want = [math.factorial(n) for n in range(12)]
    assert pool.map(math.factorial, args, jobs=1) == want
    assert pool.map(math.factorial, args, jobs=2) == want


def test_a_failing_task_is_a_pool_error_naming_it():
    with pytest.raises(pool.PoolError, match="task 1 failed"):
        pool.map(math.factorial, [(3,), (-1,)], jobs=2)


def test_unknown_executor():
    with pytest.raises(ValueError, match="--executor 'ray'"):
        pool.map(math.factorial, [(1,)], executor="ray")
