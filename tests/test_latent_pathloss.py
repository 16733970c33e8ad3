"""`fit_latent.path_loss_weight`: the open-loop path loss added to DISH's ELBO (`dishctl.latent.pathloss`).

* the loss's path is the decoded root path of the noiseless latent rollout, integrated in each
  feature set's own order (`train.decoded_root_path`), from the recorded pose;
* sharded steps (threads and processes, uneven shares of windows and starts) add the path term up
  to exactly the whole batch's, so the gradient is the objective's;
* a fit with the path loss predicts the held-out path better than the same fit without it, its
  held-out objective is minus the ELBO plus the weighted held-out path MSE, and it resumes;
* DISH only; the setting is refused for the baselines and when no episode is long enough.
"""

from __future__ import annotations

import pytest
import torch

from dishctl.errors import DataError
from dishctl.latent.apiae import DishModel
from dishctl.latent.batch import Batch
from dishctl.latent.config import APIAEConfig, ElboPathObjective, FitLatentConfig
from dishctl.latent.io import ModelMeta
from dishctl.latent.metrics import held_objective
from dishctl.latent.openloop import decoded_root_path
from dishctl.latent.pathloss import det_state, held_path_metrics, path_mse, path_starts, rollout_positions
from dishctl.latent.shards import ProcessShardedStep, ShardedStep
from dishctl.latent.synthetic import SyntheticSystem, episode_sequences, make_windowsets
from dishctl.latent.train import fit

torch.set_num_threads(1)
SYSTEM = SyntheticSystem(n_x=8, seed=1)


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _model(feature_set: str = "synthetic", K: int = 6) -> DishModel:
    meta = ModelMeta(feature_set, 8, [0, 1, 2], [1.0, 1.0, 1.0], n_a=SYSTEM.n_a, n_h=1)
    m = DishModel(APIAEConfig(K=K, L=8, R=2, command_scale=1.5), meta, seed=3)
    g = _gen(4)
    with torch.no_grad():  # a model whose root motion moves and turns, so the order of integration matters
        for p in m.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g))
    m.set_normalisation(x_mean=torch.randn(8, generator=g) * 0.1, x_std=torch.rand(8, generator=g) + 0.5)
    return m


@pytest.mark.parametrize("feature_set", ["synthetic", "vel90_step"])
def test_the_loss_path_is_the_decoded_root_path_of_the_noiseless_rollout(feature_set):
    model = _model(feature_set)
    eps = episode_sequences(SYSTEM, n=2, T=40)
    p = path_starts(eps, model, K=6, horizon_s=2.0, every_s=0.5)
    assert p is not None and p.hs.shape[1] == 20 and len(p) == 2 * len(range(5, 40 - 20, 5))
    # the start's frames, commands and pose are the episode's
    torch.testing.assert_close(p.xn[1], model.normalise(torch.as_tensor(eps[0].x[5:11], dtype=torch.float32)))
    torch.testing.assert_close(p.truth[1, -1], torch.as_tensor(eps[0].pose[30, :2], dtype=torch.float32))
    with torch.no_grad():
        z0 = det_state(model, p.xn, p.hh)
        pos = rollout_positions(model, z0, p.hs, p.p0)
        for i in (0, len(p) - 1):
            zs = [z0[i:i + 1]]
            for k in range(20):
                zs.append(model.step(zs[-1], p.hs[i:i + 1, k], None))
            rm = model.root_motion(torch.cat(zs)).reshape(21, 1, 3).double().numpy()
            want = decoded_root_path(rm, model.dt, model.meta.step_motion, p.p0[i:i + 1].double().numpy())[1:, 0, :2]
            torch.testing.assert_close(pos[i].double(), torch.as_tensor(want), rtol=1e-4, atol=1e-4)
    assert model.meta.step_motion == (feature_set == "vel90_step")


def _batch_with_path(model, B=7, P=5):
    g = _gen(1)
    p = path_starts(episode_sequences(SYSTEM, n=2, T=40), model, K=6, horizon_s=2.0, every_s=0.5)
    xn = torch.randn(B, 6, 8, generator=g)
    h = torch.randn(B, 5, 1, generator=g)
    return Batch(xn, h, torch.zeros(B, 5, SYSTEM.n_a)), Batch(xn, h, torch.zeros(B, 5, SYSTEM.n_a), p.subset(slice(0, P)), 40.0)


def test_sharded_steps_add_the_path_term_up_to_the_whole_batchs():
    """Uneven shares (7 windows, 5 starts, 2 shards): the same shard seeds give the same ELBO term, so
    the difference of the losses with and without the starts is 40 x the whole batch's path MSE, and
    the gradients differ by its gradient; processes give the threads' numbers."""
    model = _model()
    plain, with_path = _batch_with_path(model)
    want = path_mse(model, with_path.path)
    model.zero_grad(set_to_none=True)
    (40.0 * want).backward()
    g_path = [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in model.parameters()]
    out = {}
    for name in ("threads", "processes"):
        res = []
        step = ShardedStep(2) if name == "threads" else ProcessShardedStep(2, model)
        try:
            for b in (plain, with_path):
                model.zero_grad(set_to_none=True)
                loss, stats = step(model, b, _gen(3))
                res.append((loss, stats, [p.grad.clone() for p in model.parameters()]))
        finally:
            step.close()
        (l0, s0, g0), (l1, s1, g1) = res
        assert l1 - l0 == pytest.approx(40.0 * want.item(), rel=1e-4)
        assert "path_mse" in s1 and "path_mse" not in s0 and s1["elbo"] == pytest.approx(s0["elbo"], rel=1e-6)
        for a, b, d in zip(g0, g1, g_path):
            torch.testing.assert_close(b - a, d, rtol=1e-3, atol=1e-4)
        out[name] = (l1, g1)
    assert out["threads"][0] == pytest.approx(out["processes"][0], rel=1e-5)
    for a, b in zip(out["threads"][1], out["processes"][1]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


# low process noise, so that the path 2 s ahead is predictable from the state and the commands
QUIET = SyntheticSystem(n_x=8, seed=1, s_w=0.1)


@pytest.fixture(scope="module")
def data():
    return make_windowsets(QUIET, n_seq=24, T=30, K=6, hop=3, seed=1)


def _cfg(**kw):
    base = dict(model="dish", apiae=APIAEConfig(K=6, L=8, R=2), epochs=12, batch_size=16, eval_every=6,
                eval_windows=64, lr=1e-2, num_threads=1, seed=0, early_stop_patience=None)
    weight = kw.pop("path_loss_weight", None)
    if weight is not None:
        kw["objective"] = ElboPathObjective(weight=weight, horizon_s=2.0, starts=32)
    base.update(kw)
    return FitLatentConfig(**base)


def test_a_fit_with_the_path_loss_predicts_the_held_out_path_better(data):
    train, held = data
    train_eps = episode_sequences(QUIET, n=6, T=60, seed=21)
    held_eps = episode_sequences(QUIET, n=3, T=60, seed=22)
    plain = fit(train, held, _cfg())
    joint = fit(train, held, _cfg(path_loss_weight=300.0), episodes=held_eps, train_episodes=train_eps)
    hp = path_starts(held_eps, joint.model, K=6, horizon_s=2.0, every_s=0.5)
    assert hp is not None
    m_plain, m_joint = held_path_metrics(plain.model, hp), held_path_metrics(joint.model, hp)
    assert m_joint["path_mse"] < 0.6 * m_plain["path_mse"]
    assert joint.metrics["held_path_mse"] == pytest.approx(m_joint["path_mse"], rel=1e-5)
    rows = [r for r in joint.curve if "held_elbo" in r]
    assert len(rows) == 3 and all("held_path_mse" in r for r in rows) and all("train_path_mse" in r for r in joint.curve)
    assert held_objective("dish", rows[0], 300.0) == pytest.approx(-rows[0]["held_elbo"] + 300.0 * rows[0]["held_path_mse"])
    assert "held_path_mse" not in plain.metrics and "train_path_mse" not in plain.curve[0]


def test_an_interrupted_fit_with_the_path_loss_resumes_on_the_same_curve(data, tmp_path):
    train, held = data
    eps = dict(episodes=episode_sequences(QUIET, n=2, T=40, seed=22), train_episodes=episode_sequences(QUIET, n=2, T=40, seed=21))
    full = fit(train, held, _cfg(path_loss_weight=300.0, epochs=4, eval_every=2), **eps)
    ck = tmp_path / "state.pt"
    fit(train, held, _cfg(path_loss_weight=300.0, epochs=2, eval_every=2, checkpoint_every=1), checkpoint=ck, **eps)
    resumed = fit(train, held, _cfg(path_loss_weight=300.0, epochs=4, eval_every=2), checkpoint=ck, **eps)
    assert [r["train_path_mse"] for r in resumed.curve] == pytest.approx([r["train_path_mse"] for r in full.curve], rel=1e-5)
    assert resumed.metrics["held_path_mse"] == pytest.approx(full.metrics["held_path_mse"], rel=1e-5)


def test_the_path_loss_is_for_dish_only_and_needs_long_enough_episodes(data):
    with pytest.raises(ValueError, match="DISH model only"):
        FitLatentConfig(model="shs", objective={"kind": "elbo+path", "weight": 10.0})
    with pytest.raises(ValueError):
        FitLatentConfig(objective={"kind": "elbo+path", "weight": 0.0})
    train, held = data
    short = episode_sequences(SYSTEM, n=2, T=20)
    with pytest.raises(DataError, match="no training episode is long enough"):
        fit(train, held, _cfg(path_loss_weight=1.0), episodes=episode_sequences(SYSTEM, n=2, T=60), train_episodes=short)
    with pytest.raises(DataError, match="no held-out episode is long enough"):
        fit(train, held, _cfg(path_loss_weight=1.0), episodes=short, train_episodes=episode_sequences(SYSTEM, n=2, T=60))
