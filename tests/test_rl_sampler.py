"""Sampling backends: same segments from every backend, dead workers replaced, errors surfaced."""

import os
import signal
import threading

import numpy as np
import pytest
import torch

from dishctl.rl.config import ToyEnvConfig
from dishctl.rl.envs import EnvSpec
from dishctl.rl.networks import Actor
from dishctl.rl.sampler import (
    InlineSampler,
    LocalSampler,
    RolloutWorker,
    WorkerArgs,
    WorkerFailure,
    gaussian_logp,
    make_sampler,
    numpy_mlp_forward,
)

torch.set_num_threads(1)
W = [-1.0, 0.0, 1.0]


def _params(n_s=8, n_a=4, noise=0.2, rate=0.5):
    torch.manual_seed(0)
    actor = Actor(n_s, 1, n_a, [32, 32], 0.5)
    return {"layers": actor.numpy_layers(), "s_mean": np.zeros(n_s, np.float32), "s_std": np.ones(n_s, np.float32),
            "a_mean": np.zeros(n_a), "a_std": np.ones(n_a), "noise": noise, "rate": rate}


def _args(spec, n_workers=2, n_envs=2, seed=7):
    return [WorkerArgs(spec, n_envs, i, seed, W, [0, 1, 2]) for i in range(n_workers)]


def _assert_same(sa, sb):
    assert len(sa) == len(sb)
    for a, b in zip(sa, sb):
        for k in ("s", "h", "task", "a_norm", "logp", "exp", "r", "terminated", "truncated", "trunc_idx", "s_last"):
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
        assert a.episodes == b.episodes


def test_segment_contents_follow_the_interface():
    spec = EnvSpec("toy", ToyEnvConfig(episode_steps=20).model_dump())
    w = RolloutWorker(spec, 3, 0, 1, W, [0, 1, 2])
    w.reseed(5)
    seg = w.sample(_params(rate=0.5), 50)
    assert seg.s.shape == (3, 50, 8) and seg.a_norm.shape == (3, 50, 4) and seg.h.shape == (3, 50, 1)
    # h = w^T onehot(t) at iteration 1
    np.testing.assert_array_equal(seg.h[..., 0], np.asarray(W)[seg.task])
    # episodes of 20 steps: truncations at their ends, with the final state kept for bootstrapping
    assert seg.truncated.sum() == len(seg.trunc_idx) == len(seg.trunc_s) > 0
    assert 0.3 < seg.exp.mean() < 0.7 and np.all(seg.logp[~seg.exp] == 0) and np.all(seg.logp[seg.exp] != 0)
    assert all(e["length"] == 20 for e in seg.episodes if not e["fell"])



def test_recorded_actions_and_log_densities_are_those_of_the_policy():
    # the worker's buffered forward and its one-pass log-densities give what the formulas give per step
    spec = EnvSpec("toy", ToyEnvConfig(episode_steps=25).model_dump())
    p = _params(noise=0.3, rate=0.5)
    w = RolloutWorker(spec, 3, 0, 1, W, [0, 1, 2], switch_every_s=(0.2, 0.4))
    w.reseed(4)
    seg = w.sample(p, 60)
    x = np.concatenate([(seg.s.astype(np.float64) - p["s_mean"]) / p["s_std"], seg.h], axis=-1).astype(np.float32)
    mu = numpy_mlp_forward(p["layers"], x.reshape(-1, x.shape[-1])).reshape(3, 60, -1)
    np.testing.assert_allclose(seg.a_norm[~seg.exp], mu[~seg.exp], rtol=1e-5, atol=1e-6)  # other batch size: ulps
    ref = gaussian_logp(seg.a_norm[seg.exp].astype(np.float64) - mu[seg.exp], 0.3)
    np.testing.assert_allclose(seg.logp[seg.exp], ref, rtol=1e-4, atol=1e-4)
    assert np.all(seg.logp[~seg.exp] == 0) and len(np.unique(seg.task)) == 3


def test_buffered_forward_is_bit_identical():
    g = np.random.default_rng(0)
    layers = _params()["layers"]
    for B in (1, 3):
        x = g.standard_normal((B, 9)).astype(np.float32)
        out = [np.empty((B, W_.shape[0]), np.float32) for W_, _ in layers]
        np.testing.assert_array_equal(numpy_mlp_forward(layers, x, out), numpy_mlp_forward(layers, x))

def test_local_processes_give_the_same_segments_as_inline():
    spec = EnvSpec("toy", ToyEnvConfig(episode_steps=30).model_dump())
    p = _params()
    inline = InlineSampler(_args(spec))
    inline.reseed(3)
    a = inline.sample(p, 40) + inline.sample(p, 40)
    with LocalSampler(_args(spec)) as local:
        local.reseed(3)
        b = local.sample(p, 40) + local.sample(p, 40)
    _assert_same(a, b)


def test_dead_worker_is_replaced_and_its_partial_batch_discarded():
    # slow steps so the kill lands in the middle of worker 0's segment
    spec = EnvSpec("toy", ToyEnvConfig(step_delay_s=0.01).model_dump())
    p = _params()
    with LocalSampler(_args(spec), timeout_s=60) as local:
        local.reseed(2)
        pid0 = local.worker_pids()[0]
        threading.Timer(0.4, lambda: os.kill(pid0, signal.SIGKILL)).start()
        segs = local.sample(p, 100)  # about 1 s per worker
        assert local.restarts == 1 and local.worker_pids()[0] != pid0
        assert [s.restart for s in segs] == [1, 0]
        assert all(s.s.shape == (2, 100, 8) for s in segs)
        # the replacement's segment is entirely its own: exactly what a fresh restart-1 worker samples
        fresh = RolloutWorker(spec, 2, 0, 7, W, [0, 1, 2], restart=1)
        fresh.reseed(2)
        _assert_same([segs[0]], [fresh.sample(p, 100)])
        # and the sampler keeps working
        assert len(local.sample(p, 10)) == 2


def test_worker_error_is_reported_not_hidden():
    spec = EnvSpec("toy", ToyEnvConfig(n_s=8).model_dump())
    bad = _params(n_s=5)  # wrong normaliser size: the worker raises
    with LocalSampler(_args(spec, n_workers=1)) as local:
        with pytest.raises(WorkerFailure, match="raised"):
            local.sample(bad, 5)


def test_ray_backend_matches_inline_and_replaces_dead_actors():
    import ray  # the ray extra is part of `make install`: CI runs this on a local Ray, never skips it
    spec = EnvSpec("toy", ToyEnvConfig(episode_steps=30).model_dump())
    p = _params()
    inline = InlineSampler(_args(spec))
    inline.reseed(3)
    a = inline.sample(p, 40)
    try:
        s = make_sampler("ray", spec, 2, 2, 7, W, [0, 1, 2])
        s.reseed(3)
        b = s.sample(p, 40)
        ray.kill(s.actors[0])  # a dead Ray actor is replaced too
        c = s.sample(p, 40)
        assert s.restarts == 1 and [seg.restart for seg in c] == [1, 0]
        # the lost actor's segment is sampled again, by a replacement that is a fresh restart-1 worker
        fresh = RolloutWorker(spec, 2, 0, 7, W, [0, 1, 2], restart=1)
        fresh.reseed(3)
        _assert_same([c[0]], [fresh.sample(p, 40)])
        s.close()
    finally:
        ray.shutdown()
    _assert_same(a, b)
