"""Networks of the low-level policy (paper App. low-level, Fig. policy_network) and normalisers.

Actor   pi(a|s,h): [norm(s), h] -> 1024 -> 512 -> n_a  (ReLU), outputs the *normalised* mean action;
        the Gaussian's std is the exploration noise (fixed/annealed, DeepMimic), not a parameter.
Critics V_t(s):    norm(s) -> 1024 -> 512 -> 1, one per task t, output in normalised value units.
Normalisers follow DeepMimic's `Normalizer`: x_norm = clip((x - mean) / std), std >= eps.
"""

from __future__ import annotations

import math
from typing import cast

import numpy as np
import torch
from torch import nn


class Normalizer(nn.Module):
    """Running mean/std normaliser (DeepMimic `Normalizer`): accumulates sums of x and x^2 and
    merges them into mean / mean-of-squares weighted by counts; std = max(sqrt(var), eps)."""

    # Buffers (float64), registered in __init__; declared so they type as Tensor, not Tensor | Module.
    mean: torch.Tensor
    mean_sq: torch.Tensor
    std: torch.Tensor
    count: torch.Tensor

    def __init__(self, size: int, eps: float = 0.02, clip: float = math.inf):
        super().__init__()
        self.size = size
        self.eps = eps
        self.clip = clip
        self.register_buffer("mean", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("mean_sq", torch.ones(size, dtype=torch.float64))
        self.register_buffer("std", torch.ones(size, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    def set_mean_std(self, mean, std) -> None:
        mean = torch.as_tensor(np.asarray(mean, dtype=np.float64)).reshape(self.size)
        std = torch.as_tensor(np.asarray(std, dtype=np.float64)).reshape(self.size)
        self.mean.copy_(mean)
        self.std.copy_(std)
        self.mean_sq.copy_(std**2 + mean**2)

    def update(self, x: torch.Tensor | np.ndarray) -> None:
        """Merge a batch x (N, size) into the statistics."""
        x = torch.as_tensor(x, dtype=torch.float64).reshape(-1, self.size)
        n = x.shape[0]
        if n == 0:
            return
        total = self.count + n
        w_old, w_new = self.count / total, n / total
        self.mean.copy_(w_old * self.mean + w_new * x.mean(0))
        self.mean_sq.copy_(w_old * self.mean_sq + w_new * (x**2).mean(0))
        self.count.copy_(total)
        var = (self.mean_sq - self.mean**2).clamp_min(0.0)
        self.std.copy_(var.sqrt().clamp_min(self.eps))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        y = (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)
        if math.isfinite(self.clip):
            y = y.clamp(-self.clip, self.clip)
        return y

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        return y * self.std.to(y.dtype) + self.mean.to(y.dtype)

    def numpy_mean_std(self) -> tuple[np.ndarray, np.ndarray]:
        return self.mean.numpy().astype(np.float32), self.std.numpy().astype(np.float32)


def _mlp(sizes: list[int], out_scale: float | None) -> nn.Sequential:
    """ReLU MLP; hidden layers Glorot-uniform (TF's default, as DeepMimic), output layer uniform
    in [-out_scale, out_scale] when given (DeepMimic's ActorInitOutputScale), biases zero."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        lin = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        if last and out_scale is not None:
            nn.init.uniform_(lin.weight, -out_scale, out_scale)
        else:
            nn.init.xavier_uniform_(lin.weight)
        nn.init.zeros_(lin.bias)
        layers.append(lin)
        if not last:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """pi(a|s,h) mean: (B, n_s) normalised s and (B, n_h) h -> (B, n_a) normalised mean action.

    The first layer is W_s s_norm + W_h h + b: the command weights W_h (H0, n_h) are a parameter of
    their own so they can get their own step size, and are zero when a 197-input policy is
    warm-started (then h starts without effect and the policy is exactly the original)."""

    def __init__(self, n_s: int, n_h: int, n_a: int, hidden: list[int], init_output_scale: float = 0.01):
        super().__init__()
        self.n_s, self.n_h, self.n_a = n_s, n_h, n_a
        full = _mlp([n_s + n_h, *hidden, n_a], init_output_scale)
        first = cast(nn.Linear, full[0])
        self.l0 = nn.Linear(n_s, hidden[0])
        with torch.no_grad():
            self.l0.weight.copy_(first.weight[:, :n_s])
            self.l0.bias.copy_(first.bias)
        self.w_h = nn.Parameter(first.weight[:, n_s:].detach().clone())  # (H0, n_h)
        self.trunk = nn.Sequential(*list(full)[1:])  # ReLU, Linear, ..., Linear

    def forward(self, s_norm: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        return self.trunk(self.l0(s_norm) + h @ self.w_h.T)

    def weight_params(self) -> list[torch.Tensor]:
        """Weights (no biases) that weight decay applies to, as in DeepMimic."""
        return [self.l0.weight, self.w_h] + [m.weight for m in self.trunk if isinstance(m, nn.Linear)]

    def numpy_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(W, b) float32 pairs with W (out, in); the first W is [W_s | W_h] for input [s_norm, h]."""
        w0 = torch.cat([self.l0.weight, self.w_h], dim=1)
        pairs = [(w0, self.l0.bias)] + [(m.weight, m.bias) for m in self.trunk if isinstance(m, nn.Linear)]
        return [(w.detach().cpu().numpy().astype(np.float32), b.detach().cpu().numpy().astype(np.float32)) for w, b in pairs]


class Critics(nn.Module):
    """One value network per task: V_t(s_norm) in normalised value units. Input (B, n_s), task ids
    (B,) -> (B,). Samples are grouped by task so each critic only sees its own task's states."""

    def __init__(self, n_s: int, n_tasks: int, hidden: list[int]):
        super().__init__()
        self.n_tasks = n_tasks
        self.nets = nn.ModuleList([_mlp([n_s, *hidden, 1], None) for _ in range(n_tasks)])

    def weight_params(self) -> list[torch.Tensor]:
        return [m.weight for net in self.nets for m in cast(nn.Sequential, net) if isinstance(m, nn.Linear)]

    def forward(self, s_norm: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        out = s_norm.new_zeros(s_norm.shape[0])
        for t in torch.unique(task).tolist():
            m = task == t
            out[m] = self.nets[t](s_norm[m]).squeeze(-1)
        return out
