"""Is `apiae.adapt_grad: envelope` the same objective? Loss and gradients against the full backward.

    PYTHONPATH=. .venv/bin/python benchmarks/latent_envelope_check.py \
        [--model artifacts/reference/iter-1/fit-latent-dish/model.pt] \
        [--rollouts artifacts/reference/iter-1/collect-rollouts/rollouts.h5] [--batch 128]

On one batch of real windows and one seed, the loss (minus the APIAE ELBO) of the two modes is the
same number (the forward pass is identical); the envelope mode treats the R-1 path-integral
adaptation increments as constants in the backward (exact at the optimum of u, by the envelope
theorem), so its gradient differs. Printed: the cosine and the norm ratio of the two gradients per
network (dynamics, generative, inference) and overall. The speed of each mode is
`benchmarks/latent_throughput.py` (rows dish and dish-envelope).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from dishctl.latent.io import load_model
from dishctl.latent.rollouts import read_windows
from dishctl.latent.train import Batch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="artifacts/reference/iter-1/fit-latent-dish/model.pt")
    ap.add_argument("--rollouts", default="artifacts/reference/iter-1/collect-rollouts/rollouts.h5")
    ap.add_argument("--batch", type=int, default=128)
    args = ap.parse_args()
    torch.set_num_threads(2)
    m = load_model(args.model)
    ws = read_windows(args.rollouts, K=m.cfg.K)
    idx = np.random.default_rng(0).permutation(len(ws))[: args.batch]
    b = Batch(m.normalise(torch.as_tensor(ws.x[idx])), torch.as_tensor(ws.h[idx], dtype=torch.float32),
              torch.zeros(len(idx), m.cfg.K - 1, ws.a.shape[-1]))

    def grads(mode: str):
        m.cfg.adapt_grad = mode
        m.zero_grad(set_to_none=True)
        loss, _ = m.loss(b, torch.Generator().manual_seed(3))
        loss.backward()
        return loss.item(), {k: p.grad.clone() for k, p in m.named_parameters() if p.grad is not None}

    lf, gf = grads("full")
    le, ge = grads("envelope")
    print(f"loss: full {lf:.6f}, envelope {le:.6f} (same objective: {lf == le})")
    cos = torch.nn.functional.cosine_similarity
    for grp in ("dyn", "gen", "inf"):
        f = torch.cat([gf[k].flatten() for k in gf if k.startswith(grp)])
        e = torch.cat([ge[k].flatten() for k in gf if k.startswith(grp)])
        print(f"{grp}: gradient cosine {float(cos(f, e, dim=0)):.4f}, norm ratio {float(e.norm() / f.norm()):.4f}")
    f = torch.cat([g.flatten() for g in gf.values()])
    e = torch.cat([ge[k].flatten() for k in gf])
    print(f"all: gradient cosine {float(cos(f, e, dim=0)):.4f}")


if __name__ == "__main__":
    main()
