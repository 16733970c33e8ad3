"""Shards of a fit's batch in worker processes: the same gradient as threads, the optimiser's
update reaches the workers, a failing worker is one clear error, and no worker outlives its step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dishctl.errors import DataError
from dishctl.latent.apiae import DishModel
from dishctl.latent.baselines import SHSModel
from dishctl.latent.batch import Batch
from dishctl.latent.config import APIAEConfig, BaselineConfig, FitLatentConfig
from dishctl.latent.io import ModelMeta
from dishctl.latent.shards import ProcessShardedStep, ShardedStep, make_step

META = ModelMeta("test", n_x=7, root_motion_index=[4, 0, 2], root_motion_sign=[1.0, -1.0, 1.0], n_a=5, n_h=1)


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _batch(B: int = 6, K: int = 5) -> Batch:
    return Batch(torch.randn(B, K, 7, generator=_gen(1)), torch.randn(B, K - 1, 1, generator=_gen(2)),
                 torch.zeros(B, K - 1, 5))


def _grads(model) -> list[torch.Tensor]:
    return [p.grad.clone() for p in model.parameters()]


def _assert_same_gradient(got, want, rtol: float = 1e-4, atol: float = 1e-7) -> None:
    """Each parameter's gradient equals `want`'s up to fp32 summation order: the norm of the difference
    within rtol of the norm of the gradient (elementwise, an element near zero in a tensor of scale 1e-2
    can differ by 1e-5 between two summation orders of a stochastic objective on some CPUs)."""
    for a, b in zip(got, want):
        assert float((a - b).norm()) <= rtol * float(b.norm()) + atol * b.numel() ** 0.5, (float((a - b).norm()), float(b.norm()))


def test_processes_give_the_threads_gradient_and_follow_the_optimiser():
    torch.manual_seed(0)
    model = DishModel(APIAEConfig(K=5, L=8, R=2), META, seed=0)  # stochastic: the shard seeds must match
    batch = _batch()
    threads = ShardedStep(2)
    loss_t, stats_t = threads(model, batch, _gen(3))
    g_t = _grads(model)
    threads.close()
    model.zero_grad(set_to_none=True)
    with ProcessShardedStep(2, model) as procs:
        loss_p, stats_p = procs(model, batch, _gen(3))
        assert loss_p == pytest.approx(loss_t, rel=1e-5)
        assert stats_p.keys() == stats_t.keys()
        _assert_same_gradient([p.grad for p in model.parameters()], g_t)
        # an optimiser step in this process is what the worker computes with next
        opt = torch.optim.SGD(model.parameters(), lr=0.1)
        opt.step()
        model.zero_grad(set_to_none=True)
        loss_p2, _ = procs(model, batch, _gen(4))
        g_p2 = _grads(model)
        workers = list(procs.procs)
    assert all(not w.is_alive() for w in workers)  # closed with the block
    model.zero_grad(set_to_none=True)
    loss_t2, _ = ShardedStep(2)(model, batch, _gen(4))
    assert loss_p2 == pytest.approx(loss_t2, rel=1e-5) and loss_p2 != pytest.approx(loss_t, rel=1e-6)
    _assert_same_gradient(g_p2, [p.grad for p in model.parameters()])
    # not vacuous: the gradient before the step is far outside that tolerance of the one after it
    with pytest.raises(AssertionError):
        _assert_same_gradient(g_t, [p.grad for p in model.parameters()])


def test_a_deterministic_loss_adds_up_exactly_across_processes():
    model = SHSModel(BaselineConfig(), META, seed=0)
    batch = _batch(7)
    loss1, _ = ShardedStep(1)(model, batch, _gen(3))
    g1 = _grads(model)
    model.zero_grad(set_to_none=True)
    step = make_step(3, model, "processes")
    assert isinstance(step, ProcessShardedStep)
    try:
        loss3, _ = step(model, batch, _gen(3))
    finally:
        step.close()
    assert loss3 == pytest.approx(loss1, rel=1e-5)
    for a, p in zip(g1, model.parameters()):
        torch.testing.assert_close(p.grad, a, rtol=1e-4, atol=1e-5)


def test_a_failing_or_dead_worker_is_one_clear_error():
    model = SHSModel(BaselineConfig(), META, seed=0)
    with ProcessShardedStep(2, model) as step:
        bad = Batch(torch.randn(4, 5, 7), torch.randn(4, 4, 1), torch.zeros(4, 4, 5))
        bad.xn = torch.randn(4, 5, 9)  # the wrong feature count fails inside both shards
        with pytest.raises((DataError, RuntimeError)):
            step(model, bad, _gen(0))
        # after a failed step the workers are stopped: no later step reads an old reply
        with pytest.raises(DataError, match="an earlier step failed"):
            step(model, _batch(), _gen(0))
    with ProcessShardedStep(2, model) as step:
        step.procs[0].kill()
        step.procs[0].join(5)
        with pytest.raises(DataError, match="fit shard 1: its worker process"):
            step(model, _batch(), _gen(0))
        assert not step.procs  # stopped
    with pytest.raises(ValueError, match="another model"):
        with ProcessShardedStep(2, model) as step:
            step(SHSModel(BaselineConfig(), META, seed=1), _batch(), _gen(0))


def test_a_parameter_no_shard_reaches_keeps_grad_none_and_bf16_matmuls_run_in_workers():
    from dishctl.latent.train import matmul_precision

    model = SHSModel(BaselineConfig(), META, seed=0)
    extra = torch.nn.Parameter(torch.zeros(3))  # reached by no shard's loss
    model.register_parameter("unused", extra)
    batch = _batch()
    ShardedStep(1)(model, batch, _gen(3))
    g1 = _grads_or_none(model)
    for mode in ("fp32", "bf16"):
        model.zero_grad(set_to_none=True)
        with matmul_precision(mode):
            with ProcessShardedStep(2, model) as step:
                step(model, batch, _gen(3))
        assert model.unused.grad is None
        tol = dict(rtol=1e-4, atol=1e-5) if mode == "fp32" else dict(rtol=0.05, atol=0.05)
        for a, p in zip(g1, model.parameters()):
            if a is not None:
                torch.testing.assert_close(p.grad, a, **tol)


def _grads_or_none(model) -> list[torch.Tensor | None]:
    return [None if p.grad is None else p.grad.clone() for p in model.parameters()]


def test_shard_workers_is_validated():
    with pytest.raises(ValueError):
        FitLatentConfig(shard_workers="gpus")
    assert make_step(1, SHSModel(BaselineConfig(), META, seed=0)).__class__ is ShardedStep


def test_a_fit_in_processes_matches_the_fit_in_threads(tmp_path):
    from dishctl.latent.rollouts import WindowSet
    from dishctl.latent.train import fit

    rng = np.random.default_rng(0)
    n, K = 40, 5
    ws = WindowSet.from_arrays(rng.standard_normal((n, K, 7)), rng.standard_normal((n, K - 1, 1)),
                               rng.standard_normal((n, K - 1, 5)), np.arange(n) // 4, META)
    out = {}
    for workers in ("threads", "processes"):
        cfg = FitLatentConfig(model="shs", epochs=2, batch_size=8, num_threads=2, shard_workers=workers, eval_every=1)
        out[workers] = fit(ws, ws, cfg)
    a, b = out["threads"].model.state_dict(), out["processes"].model.state_dict()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)


def test_the_fit_identity_is_its_whole_section_but_execution_fields():
    """shard_workers and max_seconds are EXECUTION fields (not hashed); every other field is, at its
    default too, and so is the config schema version."""
    from pathlib import Path

    from dishctl.config import load_run_config
    from dishctl.configio import config_hash
    from dishctl.store import ArtifactStore
    from stages import fit_latent
    from stages._common import make_ctx

    repo = Path(__file__).resolve().parent.parent

    def prepared(sets):
        cfg = load_run_config(repo / "configs" / "humanoid.yaml", ["run=identity", *sets])
        ctx = make_ctx(fit_latent.STAGE, cfg, ArtifactStore(repo / "artifacts"), 1,
                       {"model": "dish", "rollouts": None, "init": None})
        ctx.found = {}
        return fit_latent._prepare(ctx).config

    base = prepared([])
    h = config_hash(base)
    assert "max_seconds" not in base["fit_latent"] and "shard_workers" not in base["fit_latent"]
    assert "epochs" in base["fit_latent"] and base["fit_latent"]["objective"]["kind"] == "elbo+path"
    assert config_hash(prepared(["fit_latent.shard_workers=threads", "fit_latent.max_seconds=5"])) == h
    assert config_hash(prepared(["fit_latent.apiae.likelihood_weight=0.1"])) != h
    assert config_hash(prepared(["fit_latent.lr=0.002"])) != h


def _make_in_daemon(q):
    model = SHSModel(BaselineConfig(), META, seed=0)
    step = make_step(2, model, "processes")
    q.put(type(step).__name__)
    step.close()


def test_a_daemonic_process_falls_back_to_threads():
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_make_in_daemon, args=(q,), daemon=True)
    p.start()
    assert q.get(timeout=60) == "ShardedStep"
    p.join(10)
