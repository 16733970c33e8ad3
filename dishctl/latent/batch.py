"""The windows a fit steps on: `Batch` (what a model's `loss` and `evaluate` take) and
`WindowTensors` (a `WindowSet` normalised once into torch tensors, sliced per batch). Shared by the
fit loop (`train`), its metrics, the shard workers (`shards`) and the quality checks (`quality`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from dishctl.latent.base import InternalModel
from dishctl.latent.pathloss import PathStarts
from dishctl.latent.rollouts import WindowSet


@dataclass
class Batch:
    """Normalised windows: xn (B, K, n_x), commands h (B, K-1, n_h), actions a_n (B, K-1, n_a); with
    the 'elbo+path' objective, the path-loss starts of the step and the weight of their loss
    (`dishctl.latent.pathloss`; DISH's `loss` adds path_weight times their path MSE)."""

    xn: Tensor
    h: Tensor
    a_n: Tensor
    path: PathStarts | None = None
    path_weight: float = 0.0


class WindowTensors:
    """A WindowSet as normalised torch tensors (normalised once, sliced per batch)."""

    def __init__(self, ws: WindowSet, model: InternalModel, device: str = "cpu"):
        x = torch.as_tensor(ws.x, dtype=torch.float32)
        self.xn = ((x - model.x_mean.cpu()) / model.x_std.cpu()).to(device)
        self.h = torch.as_tensor(ws.h, dtype=torch.float32).to(device)
        a = torch.as_tensor(ws.a, dtype=torch.float32)
        a_mean = getattr(model, "a_mean", None)
        self.a_n = ((a - a_mean.cpu()) / model.a_std.cpu()).to(device) if a_mean is not None else a.to(device)

    def __len__(self) -> int:
        return int(self.xn.shape[0])

    def batch(self, idx: Tensor | slice) -> Batch:
        return Batch(self.xn[idx], self.h[idx], self.a_n[idx])
