"""`dishctl.pool.SeededPool` on plain jobs: results in job order whichever worker finishes first,
the same with 1 worker (in this process) and 2, and a setup error raised once. Killed and hung
workers: tests/test_robust_collect.py."""

from __future__ import annotations

import multiprocessing as mp
import os
import time

import numpy as np
import pytest

from dishctl.errors import ConfigError
from dishctl.pool import SeededPool


class Scaled:
    """A worker state: a factor, and the pid that built it."""

    def __init__(self, factor: float):
        self.factor, self.pid = factor, os.getpid()


def scaled_draw(w: Scaled, job: tuple[int, int, float]) -> tuple[float, int]:
    """A seeded draw times the factor, after `job[2]` seconds (so later jobs can finish first)."""
    i, seed, delay = job
    time.sleep(delay)
    return w.factor * float(np.random.default_rng(seed).random()), w.pid


def refusing_setup(factor: float) -> Scaled:
    raise ConfigError(f"factor {factor}: refused")


JOBS = [(i, 100 + i, 0.3 if i % 2 == 0 else 0.0) for i in range(6)]  # even jobs slow: odd ones finish first


def test_results_come_in_job_order_and_equal_the_in_process_ones():
    with SeededPool(1, Scaled, (2.0,), scaled_draw, timeout_s=60, label="test") as pool:
        here = list(pool.run(JOBS))
    with SeededPool(2, Scaled, (2.0,), scaled_draw, timeout_s=60, label="test") as pool:
        there = list(pool.run(JOBS))
    assert [i for i, _ in here] == [i for i, _ in there] == list(range(6))
    assert [v for _, (v, _) in here] == [v for _, (v, _) in there]
    assert {pid for _, (_, pid) in here} == {os.getpid()}  # one worker: no process started
    assert len({pid for _, (_, pid) in there}) == 2 and os.getpid() not in {pid for _, (_, pid) in there}
    assert not mp.active_children()


@pytest.mark.parametrize("workers", [1, 2])
def test_a_setup_error_is_raised_once(workers):
    with SeededPool(workers, refusing_setup, (3.0,), scaled_draw, timeout_s=60, label="test") as pool:
        with pytest.raises(ConfigError, match="factor 3.0: refused"):
            list(pool.run(JOBS))
        assert pool.restarts == 0
    assert not mp.active_children()
