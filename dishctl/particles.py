"""Systematic resampling of particles, shared by APIAE's filter (training) and the planner."""

from __future__ import annotations

import torch
from torch import Tensor


def systematic_resample(logw: Tensor, generator: torch.Generator | None) -> Tensor:
    """Systematic resampling indices (B, L) from normalised log weights (B, L): one uniform per
    window, L evenly spaced positions; lower variance than multinomial draws."""
    B, L = logw.shape
    cdf = torch.cumsum(logw.exp(), dim=1)
    cdf[:, -1] = 1.0  # guard against round-off so every position finds a particle
    u = torch.rand(B, 1, generator=generator, dtype=logw.dtype, device=logw.device)
    pos = (u + torch.arange(L, dtype=logw.dtype, device=logw.device)) / L
    return torch.searchsorted(cdf, pos).clamp_max_(L - 1)
