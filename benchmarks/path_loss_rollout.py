"""The path loss's rollout (`fit_latent.path_loss_weight`): forward + backward time of one step's
term, batched against the step-by-step code path it replaced, in one process, rounds interleaved.

The path loss rolls the latent SDE out without noise over S = 50 steps (5 s) from M = 256 starts
per optimiser step and integrates the decoded root motion. The previous code path decoded and
integrated inside the loop (about ten small ops per step, twice with the backward); the batched
one (`dishctl.latent.pathloss.rollout_positions`) loops only over the fused latent steps, decodes
the S states in one call and integrates with cumulative sums. The two agree to float rounding; the
largest difference is printed.

    PYTHONPATH=. .venv/bin/python benchmarks/path_loss_rollout.py artifacts/pl3kc/iter-1/fit-latent-dish
    PYTHONPATH=. .venv/bin/python benchmarks/path_loss_rollout.py artifacts/steprm/iter-1/fit-latent-dish  # '*_step' set
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from torch import Tensor

from dishctl.latent.io import load_model
from dishctl.latent.pathloss import rollout_positions


def rollout_positions_stepwise(model, z: Tensor, hs: Tensor, p0: Tensor) -> Tensor:
    """The previous code path: decode and integrate one step at a time (the baseline)."""
    X, Y, yaw = p0[:, 0], p0[:, 1], p0[:, 2]
    after = bool(model.meta.step_motion)
    out = []
    for k in range(hs.shape[1]):
        if after:
            z = model.step(z, hs[:, k], None)
        rm = model.root_motion(z)
        if after:
            yaw = yaw + rm[:, 2] * model.dt
        c, s = torch.cos(yaw), torch.sin(yaw)
        X = X + (c * rm[:, 0] - s * rm[:, 1]) * model.dt
        Y = Y + (s * rm[:, 0] + c * rm[:, 1]) * model.dt
        if not after:
            yaw = yaw + rm[:, 2] * model.dt
            z = model.step(z, hs[:, k], None)
        out.append(torch.stack([X, Y], -1))
    return torch.stack(out, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("artifact", help="a fit-latent-dish artifact folder (its model.pt)")
    ap.add_argument("--starts", type=int, default=256, help="starts per step (fit_latent.path_starts)")
    ap.add_argument("--steps", type=int, default=50, help="rollout steps (path_horizon_s / dt)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--reps", type=int, default=5, help="timed forward+backward passes per round (best round counts)")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    model = load_model(Path(a.artifact) / "model.pt")
    g = torch.Generator().manual_seed(0)
    n_z = model.dyn.n_x
    z = torch.randn(a.starts, n_z, generator=g)
    hs = (torch.rand(a.starts, a.steps, model.dyn.n_y, generator=g) * 3 - 1.5)
    p0 = torch.randn(a.starts, 3, generator=g)
    truth = torch.randn(a.starts, a.steps, 2, generator=g)
    with torch.no_grad():
        diff = float((rollout_positions(model, z, hs, p0) - rollout_positions_stepwise(model, z, hs, p0)).abs().max())

    impls = {"stepwise (previous)": rollout_positions_stepwise, "batched": rollout_positions}
    best = {k: float("inf") for k in impls}
    for _ in range(a.rounds):
        for name, f in impls.items():
            t = time.perf_counter()
            for _ in range(a.reps):
                zz = z.clone().requires_grad_(True)
                model.zero_grad(set_to_none=True)
                ((f(model, zz, hs, p0) - truth) ** 2).sum(-1).mean().backward()
            best[name] = min(best[name], (time.perf_counter() - t) / a.reps)
    base = best["stepwise (previous)"]
    print(f"{a.artifact}: {a.starts} starts x {a.steps} steps, {a.threads} thread(s), "
          f"step_motion={bool(model.meta.step_motion)}; largest position difference {diff:.2e} m")
    print("| rollout | forward+backward [ms] | x previous |\n|---|---|---|")
    for name, v in best.items():
        print(f"| {name} | {v * 1e3:.1f} | {base / v:.2f} |")


if __name__ == "__main__":
    main()
