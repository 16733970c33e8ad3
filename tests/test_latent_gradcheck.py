"""The row-sparse backward of the generative net (`grad_row_tol`) is the same objective: on a fixed
batch and seed, loss and every parameter gradient of the APIAE agree with the dense backward to
1e-5 relative, while most rows are actually left out."""

from __future__ import annotations

import torch

import dishctl.latent.nets as nets
from dishctl.latent.apiae import DishModel
from dishctl.latent.batch import Batch
from dishctl.latent.config import APIAEConfig
from dishctl.latent.io import ModelMeta
from dishctl.latent.nets import GaussianDecoder

torch.set_num_threads(1)


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _loss_and_grads(model: DishModel, batch: Batch, tol: float) -> tuple[float, dict[str, torch.Tensor]]:
    model.cfg.grad_row_tol = tol
    model.zero_grad(set_to_none=True)
    loss, _ = model.loss(batch, _gen(3))
    loss.backward()
    return loss.item(), {k: p.grad.clone() for k, p in model.named_parameters()}


def test_row_sparse_backward_gives_the_dense_gradient_of_the_same_loss(monkeypatch):
    meta = ModelMeta("test", n_x=20, root_motion_index=[0, 1, 2], root_motion_sign=[1.0, 1.0, 1.0], n_a=2, n_h=1)
    model = DishModel(APIAEConfig(K=6, L=16, R=3), meta, seed=0)
    with torch.no_grad():  # a peaked likelihood, as after training: particle weights far apart
        model.gen.l2.bias[20:] = -1.5
    # windows with the scale of real features: a few particles explain each, most are far off
    xn = 2.0 * torch.randn(8, 6, 20, generator=_gen(1))
    batch = Batch(xn, torch.randn(8, 5, 1, generator=_gen(2)), torch.zeros(8, 5, 2))

    kept: list[float] = []
    orig = nets._GaussianNLL.backward

    def spy(ctx, g):
        ga = g.abs().reshape(-1)
        kept.append(float((ga > ctx.row_tol * ga.max()).float().mean()))
        return orig(ctx, g)

    monkeypatch.setattr(nets._GaussianNLL, "backward", staticmethod(spy))
    loss_sparse, g_sparse = _loss_and_grads(model, batch, 1e-12)
    monkeypatch.setattr(nets._GaussianNLL, "backward", staticmethod(orig))
    loss_dense, g_dense = _loss_and_grads(model, batch, 0.0)

    assert sum(kept) / len(kept) < 0.6  # the sparse path ran and dropped most rows
    assert loss_sparse == loss_dense  # the forward is untouched
    for name, gd in g_dense.items():
        scale = gd.abs().max().clamp_min(1e-12)
        err = (g_sparse[name] - gd).abs().max() / scale
        assert err < 1e-5, (name, float(err))


def test_row_sparse_likelihood_backward_matches_dense_rows_and_zeroes_the_rest():
    dec = GaussianDecoder(3, 5, 7, log_std_min=-1.0, generator=_gen(0)).double()
    z = torch.randn(2, 6, 3, dtype=torch.float64, requires_grad=True, generator=_gen(1))
    x = torch.randn(2, 5, dtype=torch.float64, generator=_gen(2))
    up = torch.randn(2, 6, dtype=torch.float64, generator=_gen(3))
    up[:, 3:] = 1e-20  # negligible upstream gradient for half the rows

    def grads(tol):
        dec.zero_grad(set_to_none=True)
        z.grad = None
        (dec.nll(z, x, row_tol=tol) * up).sum().backward()
        return [z.grad.clone()] + [p.grad.clone() for p in dec.parameters()]

    dense, sparse = grads(0.0), grads(1e-12)
    for a, b in zip(dense, sparse):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-15)
    assert (sparse[0][:, 3:] == 0).all()  # dropped rows get exactly no gradient
