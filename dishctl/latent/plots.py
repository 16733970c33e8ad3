"""The fit's figures: the training curve (`plot_curve`) and open-loop model rollouts of the root
path coloured by the command (`plot_rollouts`, the paper's Fig. latent c/d)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dishctl.latent.base import InternalModel
from dishctl.latent.openloop import decoded_root_path, open_loop
from dishctl.latent.rollouts import WindowSet


def plot_curve(curve: list[dict[str, float]], path: str | Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in curve]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    key = "train_elbo" if "train_elbo" in curve[0] else "train_loss"
    axes[0].plot(ep, [r[key] for r in curve], label=key)
    he = [(r["epoch"], r["held_elbo"]) for r in curve if "held_elbo" in r]
    if he:
        axes[0].plot(*zip(*he), "o-", label="held_elbo")
    axes[0].set_xlabel("epoch")
    axes[0].legend()
    hr = [(r["epoch"], r["held_recon_rms"]) for r in curve if "held_recon_rms" in r]
    if hr:
        axes[1].plot(*zip(*hr), "o-")
    axes[1].set_xlabel("epoch")
    axes[1].set_ylabel("held-out recon RMS (fraction of std)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_rollouts(model: InternalModel, held: WindowSet, path: str | Path, h_values: list[float],
                  seconds: float = 5.0, n_starts: int = 9, seed: int = 0, title: str = "") -> dict[str, float]:
    """Open-loop model rollouts of the root path in the horizontal plane, coloured by a constant h
    (paper Fig. latent c/d). Action-driven models roll out under a constant random action per path.
    Returns the mean final yaw per h (a summary of the command's effect)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gen = torch.Generator().manual_seed(seed)
    steps = int(round(seconds / model.dt))
    starts = np.linspace(0, len(held) - 1, min(n_starts, len(held))).astype(int)
    fig, ax = plt.subplots(figsize=(6, 5.5))
    cmap = plt.get_cmap("coolwarm")
    summary: dict[str, float] = {}
    hmin, hmax = min(h_values), max(h_values)
    for hv in h_values:
        finals = []
        for i in starts:
            if model.control == "h":
                u = np.full((steps, model.n_u), hv, dtype=np.float32)
            else:
                rng = np.random.default_rng(seed + int(i))
                a = held.a_mean + 0.5 * held.a_std * rng.standard_normal(held.a_mean.shape)
                u = np.repeat(a[None].astype(np.float32), steps, 0)
            h_hist = np.concatenate([held.h[i], held.h[i][-1:]])  # commands of the observed window
            states = open_loop(model, held.x[i], u, 1, gen, h_hist=h_hist)  # (S+1, 1, n_state)
            with torch.no_grad():
                rm = model.root_motion(states.reshape(-1, model.n_state)).reshape(steps + 1, 1, 3).numpy()
            pose = decoded_root_path(rm, model.dt, model.meta.step_motion)
            finals.append(pose[-1, 0, 2])
            colour = cmap((hv - hmin) / (hmax - hmin + 1e-9)) if model.control == "h" else None
            ax.plot(pose[:, 0, 0], pose[:, 0, 1], color=colour, lw=1)
        summary[f"final_yaw_h={hv:g}"] = float(np.mean(finals))
        if model.control != "h":
            break  # no command: one set of paths
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    if model.control == "h":
        sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(hmin, hmax))
        fig.colorbar(sm, ax=ax, label="command h")
    ax.set_title(title or f"{model.kind}: open-loop root paths, {seconds:g} s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return summary
