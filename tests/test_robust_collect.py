"""collect-rollouts' worker pool when a worker is killed mid-episode, dies every time, or hangs:
retried once from the same seed, or one line, within a time bound (issue 13)."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time

import h5py
import numpy as np
import pytest

from dishctl.errors import DataError
from dishctl.latent.collect import PolicySpec, collect
from dishctl.latent.config import CollectConfig

WALK = PolicySpec("deepmimic", "deepmimic:humanoid3d_walk")


def killing_policy():
    """A policy factory for the tests: the first action kills its own worker (a crash in C)."""
    def act(s, h):
        os.kill(os.getpid(), signal.SIGKILL)
    return act


def hanging_policy():
    """A policy factory for the tests: the first action never returns."""
    def act(s, h):
        time.sleep(3600)
    return act


def _rows(path):
    with h5py.File(path) as f:
        return f["steps/x"][:], f["steps/episode"][:], f["episodes/seed"][:]


def test_worker_killed_mid_collection_is_replaced_and_its_episode_redone(tmp_path):
    cfg = CollectConfig(episodes=4, episode_seconds=2.0, workers=2)
    killed = []

    def progress(done, total, desc="", **info):
        if done == 1:  # the other worker is in an episode: SIGKILL it, as the OOM killer would
            victim = mp.active_children()[0]
            os.kill(victim.pid, signal.SIGKILL)
            killed.append(victim.pid)

    t0 = time.perf_counter()
    out = collect(tmp_path / "killed.h5", cfg, WALK, seed=3, progress=progress)
    assert time.perf_counter() - t0 < 200  # workers start slowly on a loaded 2-core machine; it was forever
    assert killed and out["worker_restarts"] == 1 and out["n_episodes"] == 4
    assert not mp.active_children()
    # the redone episode is the one it would have been: same seed, same steps as a collection without a kill
    clean = collect(tmp_path / "clean.h5", cfg.model_copy(update={"workers": 1}), WALK, seed=3)
    assert clean["worker_restarts"] == 0
    for a, b in zip(_rows(tmp_path / "killed.h5"), _rows(tmp_path / "clean.h5")):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("factory, why", [("killing_policy", "killed by SIGKILL, then killed by SIGKILL"),
                                          ("hanging_policy", "no answer within 4 s, then no answer within 4 s")])
def test_episode_that_loses_its_worker_twice_stops_with_one_line(tmp_path, factory, why):
    cfg = CollectConfig(episodes=3, episode_seconds=2.0, workers=2)
    t0 = time.perf_counter()
    with pytest.raises(DataError) as exc:
        collect(tmp_path / "r.h5", cfg, PolicySpec("factory", f"tests.test_robust_collect:{factory}"), seed=0,
                job_timeout_s=4)
    msg = str(exc.value)
    assert "lost its worker twice" in msg and why in msg and "\n" not in msg, msg
    assert time.perf_counter() - t0 < 200  # was: forever
    assert not mp.active_children()  # no worker left behind
