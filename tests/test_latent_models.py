"""Unit tests of the internal models: the fused kernels against autograd, the APIAE particle
filter, the planner interface of every model, and saving/loading tensor-only files."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dishctl.errors import ArtifactError, DataError, SchemaError
from dishctl.latent.apiae import DishModel, systematic_resample
from dishctl.latent.baselines import SASModel, SHSModel, ZAZModel
from dishctl.latent.batch import Batch
from dishctl.latent.config import APIAEConfig, BaselineConfig
from dishctl.latent.io import ModelMeta, load_model
from dishctl.latent.nets import GaussianDecoder, LocallyLinear, _GaussianNLL, _LocallyLinearStep

torch.set_num_threads(1)
META = ModelMeta("test", n_x=7, root_motion_index=[4, 0, 2], root_motion_sign=[1.0, -1.0, 1.0], n_a=5, n_h=1)


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_fused_likelihood_matches_autograd_and_passes_gradcheck():
    dec = GaussianDecoder(3, 5, 7, log_std_min=-1.0, generator=_gen()).double()
    with torch.no_grad():
        dec.l2.bias[5:] = torch.tensor([-3.0, 0.2, -0.5, 0.1, -2.0])  # two outputs below the floor
    z = torch.randn(2, 4, 3, dtype=torch.float64, requires_grad=True, generator=_gen(1))
    x = torch.randn(2, 5, dtype=torch.float64, generator=_gen(2))
    torch.testing.assert_close(dec.nll(z, x), dec.nll_reference(z, x))
    f = lambda z, W1, b1, W2, b2: _GaussianNLL.apply(z, x, W1, b1, W2, b2, -1.0, 0.0)  # noqa: E731
    assert torch.autograd.gradcheck(f, (z, dec.l1.weight, dec.l1.bias, dec.l2.weight, dec.l2.bias))


def test_fused_dynamics_matches_autograd_and_passes_gradcheck():
    dyn = LocallyLinear(3, 2, 4, init_A=-1.0, init_sigma=0.3, generator=_gen()).double()
    with torch.no_grad():
        dyn.M.add_(0.3 * torch.randn(dyn.M.shape, dtype=torch.float64, generator=_gen(1)))
    z = torch.randn(6, 3, dtype=torch.float64, requires_grad=True, generator=_gen(2))
    v = torch.randn(6, 2, dtype=torch.float64, requires_grad=True, generator=_gen(3))
    torch.testing.assert_close(dyn.euler(z, v, 0.1), z + 0.1 * dyn(z, v))
    f = lambda z, v, W, c, M: _LocallyLinearStep.apply(z, v, W, c, M.view(4, -1), 0.1)  # noqa: E731
    assert torch.autograd.gradcheck(f, (z, v, dyn.gate.weight, dyn.gate.bias, dyn.M))
    A, b, sigma = dyn.coefficients(z)  # the explicit form of the same step
    zdot = (A @ z.unsqueeze(-1)).squeeze(-1) + b + (sigma @ v.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(z + 0.1 * zdot, dyn.euler(z, v, 0.1))


def test_dynamics_start_at_the_papers_initialisation():
    model = DishModel(APIAEConfig(), META, seed=3)
    z = 5 * torch.randn(50, 3, generator=_gen())
    A, b, sigma = model.dyn.coefficients(z)
    torch.testing.assert_close(A, -torch.eye(3).expand(50, 3, 3))
    torch.testing.assert_close(b, torch.zeros(50, 3))
    torch.testing.assert_close(sigma, torch.full((50, 3, 1), 0.01))


def test_systematic_resampling_follows_the_weights():
    w = torch.tensor([[0.5, 0.25, 0.125, 0.125, 0.0, 0.0, 0.0, 0.0]])
    idx = systematic_resample(torch.log(w), _gen())
    counts = torch.bincount(idx[0], minlength=8)
    assert counts.tolist() == [4, 2, 1, 1, 0, 0, 0, 0]


def test_elbo_is_a_particle_filter_bound_and_adaptation_moves_the_posterior():
    torch.manual_seed(0)
    model = DishModel(APIAEConfig(K=6, L=16, R=3), META, seed=0)
    xn = torch.randn(4, 6, 7, generator=_gen(1))
    h = torch.randn(4, 5, 1, generator=_gen(2))
    res = model.elbo_normalised(xn, h, _gen(3), keep_path=True)
    assert res.elbo.shape == (4,) and torch.isfinite(res.elbo).all()
    assert res.last.path.shape == (4, 16, 6, 3) and res.last.dw.shape == (4, 16, 5, 1)
    torch.testing.assert_close(res.last.path[:, :, 0], res.last.z0)  # lineage starts at its z0
    torch.testing.assert_close(res.last.logw.exp().sum(1), torch.ones(4))
    assert (res.ess > 0).all() and (res.ess <= 16).all()
    # the same random numbers give the same bound whichever gradient mode
    model.cfg.adapt_grad = "envelope"
    res2 = model.elbo_normalised(xn, h, _gen(3))
    torch.testing.assert_close(res.elbo, res2.elbo)
    # a single pass is R=1; its bound is the first pass of the R=3 run
    res1 = model.elbo_normalised(xn, h, _gen(3), R=1)
    torch.testing.assert_close(res1.elbo, res.elbo_first)


def test_gradients_reach_every_parameter_in_both_modes():
    for mode in ("full", "envelope"):
        model = DishModel(APIAEConfig(K=5, L=8, R=2, adapt_grad=mode), META, seed=0)
        batch = Batch(torch.randn(3, 5, 7, generator=_gen(1)), torch.randn(3, 4, 1, generator=_gen(2)), torch.zeros(3, 4, 5))
        loss, stats = model.loss(batch, _gen(3))
        loss.backward()
        for name, p in model.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), (mode, name)
        assert stats["elbo"] == pytest.approx(-loss.item())


def test_windows_of_the_wrong_shape_are_refused():
    model = DishModel(APIAEConfig(K=5), META)
    with pytest.raises(DataError, match=r"windows must be \(B, K, 7\)"):
        model.elbo_normalised(torch.zeros(2, 5, 6), torch.zeros(2, 4, 1))
    with pytest.raises(DataError, match="commands must be"):
        model.elbo_normalised(torch.zeros(2, 5, 7), torch.zeros(2, 5, 1))
    with pytest.raises(DataError, match="NaN"):
        model.initial_state(torch.full((3, 7), float("nan")), 4)


def _models():
    dish = DishModel(APIAEConfig(K=5, L=8, R=2), META, seed=1)
    return [dish, SASModel(BaselineConfig(), META, seed=1), SHSModel(BaselineConfig(), META, seed=1),
            ZAZModel(BaselineConfig(), META, seed=1)]


@pytest.mark.parametrize("model", _models(), ids=lambda m: m.kind)
def test_planner_interface_and_tensor_only_round_trip(model, tmp_path):
    g = torch.Generator().manual_seed(0)
    mean, std = torch.linspace(-1, 1, 7), torch.linspace(0.5, 2, 7)
    model.set_normalisation(x_mean=mean, x_std=std, a_mean=torch.ones(5), a_std=2 * torch.ones(5))
    x_hist = mean + std * torch.randn(6, 7, generator=g)
    with torch.no_grad():
        z = model.initial_state(x_hist, 11, g)
        assert z.shape == (11, model.n_state)
        u = torch.randn(11, model.n_u, generator=g)
        noise = torch.randn(11, model.n_noise, generator=g) if model.n_noise else None
        z2 = model.step(z, u, noise)
        assert z2.shape == z.shape and torch.isfinite(z2).all()
        x = model.decode(z2)
        assert x.shape == (11, 7)
        rm = model.root_motion(z2)
        torch.testing.assert_close(rm, x[:, [4, 0, 2]] * torch.tensor([1.0, -1.0, 1.0]), rtol=1e-4, atol=1e-5)
    assert model.control == ("a" if model.kind in ("sas", "zaz") else "h")
    assert model.n_u == (5 if model.control == "a" else 1)
    path = tmp_path / f"{model.kind}.pt"
    model.save(path)
    torch.load(path, weights_only=True)  # plain tensors and strings only
    loaded = load_model(path)
    assert type(loaded) is type(model) and loaded.meta == model.meta
    with torch.no_grad():
        torch.testing.assert_close(loaded.decode(z2), model.decode(z2))
        torch.testing.assert_close(loaded.step(z, u, noise), z2)
    assert type(model).load(path).kind == model.kind
    if model.kind == "dish":
        with pytest.raises(ArtifactError, match="holds a 'dish' model, expected 'sas'"):
            SASModel.load(path)


def test_dish_initial_state_conditions_on_the_history():
    model = DishModel(APIAEConfig(K=5, L=16, R=2), META, seed=2)
    g = _gen(0)
    a = model.initial_state(torch.zeros(5, 7), 200, g)
    b = model.initial_state(torch.full((5, 7), 3.0), 200, g)
    assert (a.mean(0) - b.mean(0)).abs().max() > 1e-3  # different histories, different particles
    one = model.initial_state(torch.zeros(1, 7), 10, g)  # a single frame works too
    assert one.shape == (10, 3)


def test_deterministic_step_and_noise_scaling():
    model = DishModel(APIAEConfig(init_sigma=0.5), META, seed=0)
    z = torch.zeros(4, 3)
    h = torch.ones(4, 1)
    with torch.no_grad():
        mean = model.step(z, h)
        noisy = model.step(z, h, torch.ones(4, 1))
    # z' = z + sigma h dt + sigma sqrt(dt) eps with sigma = 0.5, dt = 0.1
    torch.testing.assert_close(mean, torch.full((4, 3), 0.05))
    torch.testing.assert_close(noisy - mean, torch.full((4, 3), 0.5 * math.sqrt(0.1)))


def test_corrupt_or_foreign_model_files_are_refused(tmp_path):
    p = tmp_path / "bad.pt"
    p.write_bytes(b"garbage")
    with pytest.raises(ArtifactError, match="internal-model file is corrupt or truncated"):
        load_model(p)
    torch.save({"format": "something-else"}, p)
    with pytest.raises(SchemaError, match="not a dishctl internal-model file"):
        load_model(p)
    with pytest.raises(ArtifactError, match="not found"):
        load_model(tmp_path / "missing.pt")
    model = DishModel(APIAEConfig(), META)
    model.save(p)
    payload = torch.load(p, weights_only=True)
    payload["state"]["gen.l2.weight"] = torch.zeros(3, 3)
    torch.save(payload, p)
    with pytest.raises(SchemaError, match="do not match its config"):
        load_model(p)


def test_model_meta_is_validated():
    with pytest.raises(SchemaError, match="out of range"):
        ModelMeta("x", n_x=3, root_motion_index=[0, 1, 5])
    assert np.array_equal(ModelMeta("x", n_x=3).root_motion_index, [0, 1, 2])


def test_fitting_a_model_on_windows_of_another_feature_set_is_refused():
    from dishctl.latent.config import FitLatentConfig
    from dishctl.latent.rollouts import WindowSet
    from dishctl.latent.train import fit

    other = ModelMeta("vel90", n_x=7, n_a=5)
    ws = WindowSet.from_arrays(np.zeros((4, 10, 7)), np.zeros((4, 9, 1)), np.zeros((4, 9, 5)), np.arange(4), other)
    model = DishModel(APIAEConfig(), META)
    with pytest.raises(DataError, match="feature set 'vel90'.*built for 'test'"):
        fit(ws, ws, FitLatentConfig(epochs=1, num_threads=1), model=model)


def test_sharded_step_accumulates_the_whole_batch_gradient():
    from dishctl.latent.shards import ShardedStep

    model = SHSModel(BaselineConfig(), META, seed=0)  # deterministic loss: shards must add up exactly
    batch = Batch(torch.randn(6, 5, 7, generator=_gen(1)), torch.randn(6, 4, 1, generator=_gen(2)), torch.zeros(6, 4, 5))
    loss1, _ = ShardedStep(1)(model, batch, _gen(3))
    g1 = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    step = ShardedStep(2)
    loss2, _ = step(model, batch, _gen(3))
    step.close()
    assert loss2 == pytest.approx(loss1, rel=1e-5)
    for a, p in zip(g1, model.parameters()):
        torch.testing.assert_close(p.grad, a, rtol=1e-4, atol=1e-5)


def test_noise_dt_one_is_the_papers_discrete_prior():
    """apiae.noise_dt = 1: one step's noise has the command's scale, z' = z + dt (f + sigma (h + w))."""
    model = DishModel(APIAEConfig(init_sigma=0.5, noise_dt=1.0), META, seed=0)
    z, h = torch.zeros(4, 3), torch.ones(4, 1)
    with torch.no_grad():
        mean, noisy = model.step(z, h), model.step(z, h, torch.ones(4, 1))
    torch.testing.assert_close(noisy - mean, torch.full((4, 3), 0.5 * 0.1))  # sigma dt eps, not sigma sqrt(dt) eps
    # noise_dt = dt written out is the default, bit for bit; 1.0 is a different (finite) bound
    xn, hh = torch.randn(3, 6, 7, generator=_gen(1)), torch.randn(3, 5, 1, generator=_gen(2))
    a = DishModel(APIAEConfig(K=6, L=8, R=2), META, seed=4).elbo_normalised(xn, hh, _gen(3)).elbo
    b = DishModel(APIAEConfig(K=6, L=8, R=2, noise_dt=0.1), META, seed=4).elbo_normalised(xn, hh, _gen(3)).elbo
    c = DishModel(APIAEConfig(K=6, L=8, R=2, noise_dt=1.0), META, seed=4).elbo_normalised(xn, hh, _gen(3)).elbo
    assert torch.equal(a, b) and torch.isfinite(c).all() and not torch.allclose(a, c)


def test_likelihood_weight_tempers_only_the_reconstruction_term():
    """apiae.likelihood_weight (the authors' taus): with one particle and no resampling the bound is
    log p0/q0 - w * sum_k nll_k - control cost, so it is affine in w with slope -sum_k nll_k."""
    xn, h = torch.randn(3, 6, 7, generator=_gen(1)), torch.randn(3, 5, 1, generator=_gen(2))

    def bound(w: float) -> torch.Tensor:
        m = DishModel(APIAEConfig(K=6, L=1, R=1, resample=False, likelihood_weight=w), META, seed=4)
        return m.elbo_normalised(xn, h, _gen(3), keep_path=True)

    full, half, tenth = bound(1.0), bound(0.5), bound(0.1)
    m = DishModel(APIAEConfig(K=6, L=1, R=1, resample=False), META, seed=4)
    nll = sum(m.gen.nll(full.last.path[:, :, k], xn[:, k]) for k in range(6)).squeeze(1)  # (3,)
    torch.testing.assert_close(full.elbo - half.elbo, -0.5 * nll.detach(), rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(full.elbo - tenth.elbo, -0.9 * nll.detach(), rtol=1e-4, atol=1e-3)
    with pytest.raises(ValueError):
        APIAEConfig(likelihood_weight=0.0)


def test_weighted_likelihood_counts_a_feature_as_if_observed_w_times_and_passes_gradcheck():
    """apiae.root_motion_weight: the fused kernel with per-feature weights equals the autograd form,
    passes gradcheck (row-sparse backward too), and weight 2 on a column is the likelihood of the data
    with that column observed twice (the decoder's row duplicated)."""
    dec = GaussianDecoder(3, 5, 7, log_std_min=-1.0, generator=_gen()).double()
    with torch.no_grad():
        dec.l2.bias[5:] = torch.tensor([-3.0, 0.2, -0.5, 0.1, -2.0])
    w = torch.tensor([1.0, 3.0, 1.0, 0.5, 2.0], dtype=torch.float64)
    dec.set_feature_weight(w)
    z = torch.randn(2, 4, 3, dtype=torch.float64, requires_grad=True, generator=_gen(1))
    x = torch.randn(2, 5, dtype=torch.float64, generator=_gen(2))
    torch.testing.assert_close(dec.nll(z, x), dec.nll_reference(z, x))
    for tol in (0.0, 1e-12):
        f = lambda z, W1, b1, W2, b2, tol=tol: _GaussianNLL.apply(z, x, W1, b1, W2, b2, -1.0, tol, w)  # noqa: E731
        assert torch.autograd.gradcheck(f, (z, dec.l1.weight, dec.l1.bias, dec.l2.weight, dec.l2.bias))
    # weight 2 on column 1 == a 6-feature decoder whose column 5 repeats column 1
    two = GaussianDecoder(3, 5, 7, log_std_min=-1.0, generator=_gen()).double()
    dup = GaussianDecoder(3, 6, 7, log_std_min=-1.0, generator=_gen()).double()
    with torch.no_grad():
        dup.l1.load_state_dict(two.l1.state_dict())
        rows = [0, 1, 2, 3, 4, 1]
        dup.l2.weight.copy_(torch.cat([two.l2.weight[rows], two.l2.weight[[5 + r for r in rows]]]))
        dup.l2.bias.copy_(torch.cat([two.l2.bias[rows], two.l2.bias[[5 + r for r in rows]]]))
    two.set_feature_weight(torch.tensor([1.0, 2.0, 1.0, 1.0, 1.0]))
    torch.testing.assert_close(two.nll(z, x), dup.nll(z, x[:, rows]))
    with pytest.raises(ValueError):
        dec.set_feature_weight(torch.ones(4))


def test_root_motion_weight_weights_only_the_root_motion_columns():
    m = DishModel(APIAEConfig(root_motion_weight=10.0), META, seed=0)
    assert m.gen.feature_weight is not None
    assert m.gen.feature_weight.tolist() == [10.0, 1.0, 10.0, 1.0, 10.0, 1.0, 1.0]  # META's columns 4, 0, 2
    assert "feature_weight" not in m.state_dict()  # derived from the config, so old files load
    assert DishModel(APIAEConfig(), META, seed=0).gen.feature_weight is None  # the paper's likelihood
    plain = DishModel(APIAEConfig(), META, seed=0)
    plain.load_state_dict(m.state_dict())
    xn, h = torch.randn(3, 6, 7, generator=_gen(1)), torch.randn(3, 5, 1, generator=_gen(2))
    cfg = dict(K=6, L=1, R=1, resample=False)
    a = DishModel(APIAEConfig(**cfg, root_motion_weight=10.0), META, seed=4).elbo_normalised(xn, h, _gen(3)).elbo
    b = DishModel(APIAEConfig(**cfg), META, seed=4).elbo_normalised(xn, h, _gen(3)).elbo
    assert torch.isfinite(a).all() and not torch.allclose(a, b)
    with pytest.raises(ValueError):
        APIAEConfig(root_motion_weight=0.0)


def test_command_scale_multiplies_the_command_in_training_and_planning():
    """apiae.command_scale (the authors' u_ratio): h enters as c * h; the noise keeps its scale."""
    scaled = DishModel(APIAEConfig(init_sigma=0.5, command_scale=2.0), META, seed=0)
    plain = DishModel(APIAEConfig(init_sigma=0.5), META, seed=0)
    z, h, eps = torch.randn(4, 3, generator=_gen(1)), torch.full((4, 1), 0.7), torch.randn(4, 1, generator=_gen(2))
    with torch.no_grad():
        torch.testing.assert_close(scaled.step(z, h, eps), plain.step(z, 2 * h, eps))
    xn, hh = torch.randn(3, 6, 7, generator=_gen(3)), torch.randn(3, 5, 1, generator=_gen(4))
    a = DishModel(APIAEConfig(K=6, L=8, R=2, command_scale=2.0), META, seed=4).elbo_normalised(xn, hh, _gen(5)).elbo
    b = DishModel(APIAEConfig(K=6, L=8, R=2), META, seed=4).elbo_normalised(xn, 2 * hh, _gen(5)).elbo
    torch.testing.assert_close(a, b)
    from dishctl.planning.planner import folded_dish_dynamics

    with torch.no_grad():
        folded = folded_dish_dynamics(scaled)
    assert folded is not None  # the planner's fused step carries the scale, so it is still used
    za = torch.cat([z, torch.ones(4, 1)], 1)
    with torch.no_grad():
        torch.testing.assert_close(folded[0](za, h, eps)[:, :3], scaled.step(z, h, eps))
