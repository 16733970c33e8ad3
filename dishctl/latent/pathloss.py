"""The open-loop path loss of fit_latent.objective 'elbo+path': DISH's ELBO plus what the planner reads.

The APIAE ELBO spends the 3-D latent on reconstructing all n_x features of a 1 s window; the
planner reads only the root's planar path, seconds ahead. Issue 12 measured the gap: the
reference DISH model predicts the root 1.02 m off at 5 s, where shs' is 0.42 m off, and
the removed `benchmarks/latent_path_probe.py` (4727b8b) showed that the same 3-D latent and dynamics class reach
0.46-0.51 m when the inference and the dynamics are trained for the path too, with the ELBO kept
in the loss. This module is that term, inside `fit-latent`:

    loss = -ELBO (nats per window) + objective.weight * path MSE (m^2)

where the path MSE is the squared planar distance between the recorded root position and the
model's, averaged over the S = path_horizon_s / dt steps after each start and over a minibatch of
starts. The model's path is what the planner computes, without its noise and particles:

1. the state at the start t0 is inferred from the K frames ending at t0 (the model's window
   length) *differentiably*: the inference net's q0 mean at the first frame, stepped through the
   history under the recorded commands (times `command_scale`) plus the net's feed-forward
   controls (`det_state`, the mean path of the APIAE's first pass without its noise);
2. the latent SDE is rolled out without noise under the recorded commands of the next S steps;
3. the decoded root motion (v_fwd, v_left, yaw rate) is integrated from the recorded pose at t0,
   each feature set in its own order (`dishctl.latent.train.root_path`): instantaneous sets with
   the heading before the step, the '*_step' sets yaw first, from the state after the step.

Not the paper's objective: hashed into the artifact only when set, and the card says so.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

from dishctl.errors import DataError


@dataclass
class PathStarts:
    """Starts of the path loss: history frames xn (M, K, n_x) normalised, the K-1 commands applied
    in the history hh (M, K-1, n_h), the recorded commands of the next S steps hs (M, S, n_h), the
    planar pose at the start p0 (M, 3) and the recorded positions after steps 1..S truth (M, S, 2)."""

    xn: Tensor
    hh: Tensor
    hs: Tensor
    p0: Tensor
    truth: Tensor

    FIELDS = ("xn", "hh", "hs", "p0", "truth")

    def __len__(self) -> int:
        return int(self.xn.shape[0])

    def subset(self, idx: Tensor | slice) -> "PathStarts":
        return PathStarts(*(getattr(self, f)[idx] for f in self.FIELDS))

    def to(self, device: str | torch.device) -> "PathStarts":
        return PathStarts(*(getattr(self, f).to(device) for f in self.FIELDS))

    def arrays(self) -> tuple[np.ndarray, ...]:
        return tuple(getattr(self, f).numpy() for f in self.FIELDS)

    @classmethod
    def from_arrays(cls, arrays: Sequence[np.ndarray]) -> "PathStarts":
        return cls(*(torch.from_numpy(a) for a in arrays))


def path_starts(episodes: Sequence[Any], model: Any, K: int, horizon_s: float, every_s: float) -> PathStarts | None:
    """Every start t0 (every `every_s` seconds from the K-th frame) of `episodes` that has
    `horizon_s` seconds of recorded motion after it, with the model's normalisation; None if none."""
    S = int(round(horizon_s / model.dt))
    hop = max(1, int(round(every_s / model.dt)))
    cols: dict[str, list[np.ndarray]] = {f: [] for f in PathStarts.FIELDS}
    for ep in episodes:
        for t0 in range(K - 1, len(ep) - S, hop):
            cols["xn"].append(ep.x[t0 - K + 1:t0 + 1])
            cols["hh"].append(ep.h[t0 - K + 1:t0])
            cols["hs"].append(ep.h[t0:t0 + S])
            cols["p0"].append(ep.pose[t0])
            cols["truth"].append(ep.pose[t0 + 1:t0 + S + 1, :2])
    if not cols["xn"]:
        return None
    t = {f: torch.as_tensor(np.stack(v), dtype=torch.float32) for f, v in cols.items()}
    with torch.no_grad():
        t["xn"] = model.normalise(t["xn"].to(model.x_mean.device)).cpu()
    if not all(bool(torch.isfinite(v).all()) for v in t.values()):
        raise DataError("path loss: the episodes' frames, commands or poses hold NaN/inf")
    return PathStarts(**t)


def det_state(model: Any, xn: Tensor, hh: Tensor) -> Tensor:
    """(M, n_z): the inference net's q0 mean at the first of the K frames, stepped through the
    history under the recorded commands plus its feed-forward controls (no noise, no particles)."""
    mu0, _, uff = model.inf(xn)
    z = mu0
    scale = model.cfg.command_scale
    for k in range(xn.shape[1] - 1):
        z = model.dyn.euler(z, scale * hh[:, k] + uff[:, k], model.dt)
    return z


def rollout_positions(model: Any, z: Tensor, hs: Tensor, p0: Tensor) -> Tensor:
    """Planar root positions (M, S, 2) after steps 1..S of the noiseless latent rollout from z (M, n_z)
    under the commands hs (M, S, n_h), from the pose p0 (M, 3), in the feature set's order.

    Only the latent steps are a loop: the S states are decoded in one batched `root_motion` call and
    integrated with cumulative sums, so a step of the fit runs a few dozen ops for the path, not a
    few per step of it (the same sums as the step-by-step integration, to float rounding)."""
    after = bool(model.meta.step_motion)
    S = hs.shape[1]
    zs = [z]
    for k in range(S if after else S - 1):  # the last step's state is read only by the '*_step' sets
        zs.append(model.step(zs[-1], hs[:, k], None))
    # '*_step' features: the step's mean root motion, read at the frame after it; instantaneous ones:
    # the motion at the state before each step
    states = zs[1:] if after else zs
    rm = model.root_motion(torch.stack(states, 1)) * model.dt  # (M, S, 3) per-step increments
    turned = p0[:, 2:3] + torch.cumsum(rm[..., 2], 1)  # heading after each step
    # '*_step' sets move along the heading after the step's turn, instantaneous ones before it
    yaw = turned if after else torch.cat([p0[:, 2:3], turned[:, :-1]], 1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    dxy = torch.stack([c * rm[..., 0] - s * rm[..., 1], s * rm[..., 0] + c * rm[..., 1]], -1)
    return p0[:, None, :2] + torch.cumsum(dxy, 1)


def path_sq_error(model: Any, p: PathStarts) -> Tensor:
    """(M, S): squared planar distance [m^2] between the model's root path and the recorded one."""
    pos = rollout_positions(model, det_state(model, p.xn, p.hh), p.hs, p.p0)
    return ((pos - p.truth) ** 2).sum(-1)


def path_mse(model: Any, p: PathStarts) -> Tensor:
    """The path loss [m^2]: `path_sq_error` averaged over starts and steps (differentiable)."""
    return path_sq_error(model, p).mean()


@torch.no_grad()
def held_path_metrics(model: Any, p: PathStarts, batch: int = 512) -> dict[str, float]:
    """The path loss on held-out starts (`path_mse`) and its root at the horizon (`path_err_end`, the
    RMS distance after the last step), with the deterministic inference of the loss."""
    sq = torch.cat([path_sq_error(model, p.subset(slice(i, i + batch))) for i in range(0, len(p), batch)])
    return {"path_mse": float(sq.mean()), "path_rms_end": float(sq[:, -1].mean().sqrt())}


__all__ = ["PathStarts", "path_starts", "det_state", "rollout_positions", "path_sq_error", "path_mse",
           "held_path_metrics"]
