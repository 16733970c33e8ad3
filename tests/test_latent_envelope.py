"""`apiae.adapt_grad: envelope` optimises the same objective as the full backward, on the shipped
DISH model: the same loss (the forward pass is identical), and a gradient that points where the
full one points. The envelope mode treats the R-1 path-integral adaptation increments of the
controls as constants in the backward (exact at the optimum of u, by the envelope theorem), so its
gradient differs.

Here, on 32 standard-normal windows (the reference rollouts do not ship), cosine to the full
gradient 1.0000 (dyn), 1.0000 (gen), 0.9993 (inf), norms within 0.2%. On the reference rollouts'
real windows the difference is larger: overall cosine 0.997, the dynamics' norm ratio 0.86 (commit
72bbfc5). Its speed is a row of `benchmarks/latent_throughput.py` (dish-envelope).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from dishctl.latent.batch import Batch
from dishctl.latent.io import load_model

torch.set_num_threads(1)
MODEL = Path(__file__).resolve().parents[1] / "artifacts" / "reference" / "iter-1" / "fit-latent-dish" / "model.pt"


@pytest.fixture(scope="module")
def losses_and_grads():
    model = load_model(str(MODEL))
    K = model.cfg.K
    g = torch.Generator().manual_seed(0)
    batch = Batch(torch.randn(32, K, model.n_x, generator=g), 2 * torch.rand(32, K - 1, 1, generator=g) - 1,
                  torch.zeros(32, K - 1, 36))
    out = {}
    for mode in ("full", "envelope"):
        model.cfg.adapt_grad = mode
        model.zero_grad(set_to_none=True)
        loss, _ = model.loss(batch, torch.Generator().manual_seed(3))
        loss.backward()
        out[mode] = (loss.item(), {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None})
    return out


def _group(grads: dict[str, torch.Tensor], prefix: str) -> torch.Tensor:
    return torch.cat([g.flatten() for k, g in sorted(grads.items()) if k.startswith(prefix)])


def test_envelope_has_the_same_loss(losses_and_grads):
    assert losses_and_grads["envelope"][0] == losses_and_grads["full"][0]


@pytest.mark.parametrize("net", ["dyn", "gen", "inf"])
def test_envelope_gradient_points_where_the_full_one_does(losses_and_grads, net):
    full, env = _group(losses_and_grads["full"][1], net), _group(losses_and_grads["envelope"][1], net)
    assert float(torch.nn.functional.cosine_similarity(full, env, dim=0)) > 0.99
    assert float(env.norm() / full.norm()) == pytest.approx(1.0, abs=0.02)


def test_envelope_drops_the_adaptations_gradient_of_the_inference_net(losses_and_grads):
    """The envelope mode is in effect: the inference net's gradient is not the full one."""
    full, env = _group(losses_and_grads["full"][1], "inf"), _group(losses_and_grads["envelope"][1], "inf")
    assert not torch.allclose(full, env, rtol=1e-5, atol=0.0)
