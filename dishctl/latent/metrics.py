"""A fit's held-out metrics: the window-weighted ELBO / reconstruction RMS (`evaluate`), the
objective early stopping and the lr schedule minimise (`held_objective`), and the open-loop root
error's curve columns (`open_loop_row`)."""

from __future__ import annotations

import math
from typing import Any, Sequence

import torch

from dishctl.latent.base import InternalModel
from dishctl.latent.batch import WindowTensors
from dishctl.latent.config import FitLatentConfig
from dishctl.latent.quality import open_loop_root_error
from dishctl.latent.rollouts import EpisodeSequence
from dishctl.registry import DISH


def evaluate(model: InternalModel, data: WindowTensors, seed: int, batch_size: int = 256,
             **kw: Any) -> dict[str, float]:
    """Held-out metrics averaged over `data` (window-weighted), with a generator seeded by `seed`;
    `kw` goes to the model's `evaluate` (DISH: R, the path-integral passes)."""
    gen = torch.Generator().manual_seed(int(seed))
    acc: dict[str, float] = {}
    n = len(data)
    model.eval()
    with torch.no_grad():
        for i in range(0, n, batch_size):
            b = data.batch(slice(i, i + batch_size))
            w = b.xn.shape[0] / n
            for k, v in model.evaluate(b, gen, **kw).items():
                # RMS values are averaged as mean squares
                acc[k] = acc.get(k, 0.0) + w * (v * v if "rms" in k else v)
    model.train()
    return {k: (math.sqrt(v) if "rms" in k else v) for k, v in acc.items()}


def held_objective(model_kind: str, row: dict[str, float], path_loss_weight: float | None = None) -> float:
    """The held-out quantity early stopping and the lr schedule minimise: minus the ELBO for DISH
    (nats/window), plus `path_loss_weight` times the held-out path MSE when the fit adds the path
    loss; the held-out training loss for the baselines (their appendix losses)."""
    if model_kind != DISH:
        return row["held_loss"]
    return -row["held_elbo"] + (path_loss_weight * row["held_path_mse"] if path_loss_weight else 0.0)


def open_loop_row(model: InternalModel, episodes: Sequence[EpisodeSequence], cfg: FitLatentConfig) -> dict[str, float]:
    """The held-out open-loop root error at 1 s and 5 s as curve columns (held_root_err_1s/5s): starts
    every 2 s, `cfg.open_loop_history` frames of history, a fixed seed, so points are comparable."""
    m = open_loop_root_error(model, episodes, cfg.open_loop_history or cfg.apiae.K, starts_every_s=2.0,
                             n_particles=cfg.quality_particles, seed=cfg.seed + 777)
    return {f"held_{k}": v for k, v in m.items() if k in ("root_err_1s", "root_err_5s")}
