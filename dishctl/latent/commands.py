"""The random command schedule of `collect-rollouts` (paper Sec. 3.4: "collects another set of
rollouts by random sampling a latent variable h").

Each episode draws one of two kinds of schedule, so the data covers both how the character
responds to a step in h and how it tracks a slowly varying h:

* piecewise-constant (probability `p_piecewise`): levels held for U(hold_seconds) s each; a level
  is one of the task commands {-1, 0, +1} with probability `p_task_level` (the values iteration 1
  trained on) and otherwise U(-h_max, h_max);
* smooth: h(t) = clip(c + sum_i a_i sin(2 pi t / T_i + phi_i), -h_max, h_max) with `n_sines`
  periods T_i ~ U(period_seconds), phases phi_i ~ U(0, 2 pi), offset c ~ U(-h_max/2, h_max/2) and
  amplitudes a_i ~ U(0, 1) scaled so that sum_i a_i = h_max.

With the default h_max = 1.5 both kinds cover the trained range [-1, 1] and go beyond it. The task id
recorded per step is the task whose command is nearest to h (0: left h=-1, 1: straight h=0,
2: right h=+1 for the default weights w = [-1, 0, 1]).
"""

from __future__ import annotations

import math

import numpy as np

from dishctl.latent.config import CommandScheduleConfig


def sample_schedule(n_steps: int, control_dt: float, cfg: CommandScheduleConfig,
                    rng: np.random.Generator, n_h: int = 1) -> tuple[np.ndarray, str]:
    """Commands for one episode: (h (n_steps, n_h) float32, kind 'piecewise' | 'smooth').

    h[k] is applied at control step k. Each of the n_h components is drawn independently."""
    t = np.arange(n_steps) * control_dt
    piecewise = bool(rng.random() < cfg.p_piecewise)
    h = np.empty((n_steps, n_h))
    for j in range(n_h):
        if piecewise:
            k = 0
            while k < n_steps:
                hold = int(max(1, round(rng.uniform(*cfg.hold_seconds) / control_dt)))
                level = float(rng.choice([-1.0, 0.0, 1.0])) if rng.random() < cfg.p_task_level \
                    else float(rng.uniform(-cfg.h_max, cfg.h_max))
                h[k:k + hold, j] = level
                k += hold
        else:
            periods = rng.uniform(*cfg.period_seconds, size=cfg.n_sines)
            phases = rng.uniform(0.0, 2.0 * math.pi, size=cfg.n_sines)
            amps = rng.uniform(0.0, 1.0, size=cfg.n_sines)
            amps *= cfg.h_max / max(amps.sum(), 1e-9)
            c = rng.uniform(-0.5 * cfg.h_max, 0.5 * cfg.h_max)
            wave = (amps[:, None] * np.sin(2.0 * math.pi * t[None, :] / periods[:, None] + phases[:, None])).sum(0)
            h[:, j] = np.clip(c + wave, -cfg.h_max, cfg.h_max)
    return h.astype(np.float32), ("piecewise" if piecewise else "smooth")


def nearest_task(h: np.ndarray, task_h: list[list[float]] | None = None) -> np.ndarray:
    """Task id (int8) of the task command nearest to each h (..., n_h)."""
    levels = np.asarray(task_h if task_h is not None else [[-1.0], [0.0], [1.0]], dtype=np.float64)  # (T, n_h)
    h = np.asarray(h, dtype=np.float64)
    d = ((h[..., None, :] - levels) ** 2).sum(-1)
    return d.argmin(-1).astype(np.int8)
