"""Model quality the way the planner uses a model, on held-out episodes.

* `open_loop_root_error`: from a start t0 of a held-out episode, infer the state from the K frames
  ending at t0 (`initial_state`, with the commands that were applied), roll the model forward
  open loop under the *recorded* controls (h for DISH / shs', the mean action for sas' / zaz'),
  decode the root motion (v_fwd, v_left, yaw_rate), integrate the planar root path from the
  recorded pose at t0 and compare the particle-mean position with the recorded one after each
  horizon (1 s and 5 s by default) — what the particle-filter planner's reward sees. The same
  integration applied to the *recorded* root-motion features gives the floor no model can beat
  at this dt (`floor_*`: the error of Euler-integrating the features themselves; ~0.4 m at 5 s for
  'vel90', whose sampled yaw rate aliases the gait, and 0 up to float round-off for 'vel90_step',
  whose root motion is the mean over each step).
* `latent_trajectories` / `latent_structure` / `plot_latent_trajectories`: the paper's latent-space
  figure (held-out latent trajectories coloured by h, two views) and a number for its structure:
  per command bin, the share of the latent trajectory's variance in the bands around the gait
  frequency and its first harmonic, and the frequency of the spectral peak.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from dishctl.latent.base import InternalModel
from dishctl.latent.batch import Batch
from dishctl.latent.openloop import decoded_root_path
from dishctl.latent.rollouts import EpisodeSequence


def open_loop_root_motion(model: InternalModel, ep: EpisodeSequence, t0: int, K: int, S: int, n_particles: int,
                          gen: torch.Generator) -> np.ndarray:
    """Decoded root motion (S+1, n, 3) at the states of `n_particles` open-loop rollouts of S steps
    from frame t0 of `ep` (row 0: the inferred state): the state inferred from the K frames ending at
    t0 (with the commands applied over them), then stepped under the recorded controls (h for DISH /
    shs', the mean action for sas' / zaz'). `train.step_rows` / `decoded_root_path` pick the rows
    covering the steps for the model's feature set."""
    x_hist = torch.as_tensor(ep.x[t0 - K + 1:t0 + 1])
    # commands applied at the K history frames (the last, applied from t0 on, is unused)
    h_hist = torch.as_tensor(np.concatenate([ep.h[t0 - K + 1:t0], ep.h[t0:t0 + 1]]), dtype=torch.float32)
    u = ep.h[t0:t0 + S] if model.control == "h" else ep.a[t0:t0 + S]
    with torch.no_grad():
        state = model.initial_state(x_hist, n_particles, gen, h_hist=h_hist)
        rms = [model.root_motion(state)]
        for k in range(S):
            noise = torch.randn(n_particles, model.n_noise, generator=gen) if model.n_noise else None
            state = model.step(state, torch.as_tensor(u[k], dtype=torch.float32).expand(n_particles, -1), noise)
            rms.append(model.root_motion(state))
    return torch.stack(rms).numpy().astype(np.float64)


def open_loop_root_error(model: InternalModel, episodes: Sequence[EpisodeSequence], K: int,
                         horizons_s: Sequence[float] = (1.0, 5.0), starts_every_s: float = 1.0,
                         n_particles: int = 32, seed: int = 0) -> dict[str, float]:
    """Mean planar-position error [m] of open-loop predictions after each horizon (see module doc).

    Returns `root_err_<h>s` (model), `floor_root_err_<h>s` (integrated recorded features) and
    `root_err_<h>s_n` (number of starts) per horizon; a horizon no episode is long enough for is
    left out. Starts are every `starts_every_s` seconds from frame K-1 on."""
    dt = float(model.dt)
    idx = np.asarray(model.meta.root_motion_index)
    sign = np.asarray(model.meta.root_motion_sign)
    steps = [int(round(hs / dt)) for hs in horizons_s]
    max(steps)
    hop = max(1, int(round(starts_every_s / dt)))
    gen = torch.Generator().manual_seed(int(seed))
    errs: dict[int, list[float]] = {s: [] for s in steps}
    floors: dict[int, list[float]] = {s: [] for s in steps}
    after = model.meta.step_motion
    model.eval()
    for ep in episodes:
        T = len(ep)
        for t0 in range(K - 1, T - 1, hop):
            reach = [s for s in steps if t0 + s < T]
            if not reach:
                break
            S = max(reach)
            rm = open_loop_root_motion(model, ep, t0, K, S, n_particles, gen)  # (S+1, n, 3)
            pose = decoded_root_path(rm, dt, after, np.repeat(ep.pose[t0][None], n_particles, 0))  # (S+1, n, 3)
            rec = (ep.x[t0:t0 + S + 1][:, idx] * sign)[:, None].astype(np.float64)  # (S+1, 1, 3)
            floor = decoded_root_path(rec, dt, after, ep.pose[t0][None])
            for s in reach:
                truth = ep.pose[t0 + s, :2]
                errs[s].append(float(np.linalg.norm(pose[s, :, :2].mean(0) - truth)))
                floors[s].append(float(np.linalg.norm(floor[s, 0, :2] - truth)))
    model.train()
    out: dict[str, float] = {}
    for hs, s in zip(horizons_s, steps):
        if errs[s]:
            out[f"root_err_{hs:g}s"] = float(np.mean(errs[s]))
            out[f"floor_root_err_{hs:g}s"] = float(np.mean(floors[s]))
            out[f"root_err_{hs:g}s_n"] = len(errs[s])
    return out


def _windows_ending_at_each_frame(ep: EpisodeSequence, K: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x (W, K, n_x), h (W, K-1, n_h), a (W, K-1, n_a) of the windows ending at frames K-1 .. T-1."""
    T = len(ep)
    ends = np.arange(K - 1, T)
    fr = ends[:, None] - K + 1 + np.arange(K)[None]
    return ep.x[fr], ep.h[fr[:, :-1]], ep.a[fr[:, :-1]]


@torch.no_grad()
def latent_trajectories(model: InternalModel, episodes: Sequence[EpisodeSequence], K: int, seed: int = 0,
                        batch_size: int = 256) -> list[dict[str, Any]]:
    """Per episode: the filtered latent state at every frame from K-1 on (posterior mean at the last
    frame of the window ending there), z (T-K+1, n_state), and the command applied from that frame,
    h (T-K+1,), and the episode index (int). sas'/shs' have no latent: their normalised features."""
    gen = torch.Generator().manual_seed(int(seed))
    a_mean, a_std = getattr(model, "a_mean", None), getattr(model, "a_std", None)
    out: list[dict[str, Any]] = []
    model.eval()
    for ep in episodes:
        if len(ep) < K:
            continue
        x, h, a = _windows_ending_at_each_frame(ep, K)
        xn = model.normalise(torch.as_tensor(x))
        hh = torch.as_tensor(h, dtype=torch.float32)
        aa = torch.as_tensor(a, dtype=torch.float32)
        if a_mean is not None:
            aa = (aa - a_mean) / a_std
        zs = [model.latent(Batch(xn[i:i + batch_size], hh[i:i + batch_size], aa[i:i + batch_size]), gen)[:, -1]
              for i in range(0, len(xn), batch_size)]
        h_next = np.concatenate([ep.h[K - 1:, 0], ep.h[-1:, 0]])  # command from each frame on
        out.append({"z": torch.cat(zs).numpy().astype(np.float64), "h": h_next[: len(xn)], "episode": ep.episode})
    model.train()
    return out


def _project3(trajs: list[dict[str, np.ndarray]]) -> tuple[list[np.ndarray], str]:
    """The latent itself when 3-D or less, else its first 3 principal components (pooled)."""
    allz = np.concatenate([t["z"] for t in trajs])
    if allz.shape[1] <= 3:
        return [t["z"] for t in trajs], "latent z"
    mean = allz.mean(0)
    _, _, vt = np.linalg.svd(allz - mean, full_matrices=False)
    return [(t["z"] - mean) @ vt[:3].T for t in trajs], "state PCA"


H_BINS: tuple[tuple[str, float, float], ...] = (("h<-0.5", -np.inf, -0.5), ("|h|<0.5", -0.5, 0.5), ("h>0.5", 0.5, np.inf))


def latent_structure(trajs: list[dict[str, np.ndarray]], dt: float, gait_hz: float, min_seconds: float = 3.0,
                     band_hz: float = 0.2) -> dict[str, float]:
    """Spectral structure of the latent trajectories, per command bin (`H_BINS`).

    Contiguous runs of at least `min_seconds` with h inside a bin are detrended (mean removed),
    Hann-windowed and Fourier-transformed (zero-padded to >= 256 points); the power of all latent
    dimensions is pooled over runs. Reported per bin: `gait_share` = fraction of the non-DC power
    within `band_hz` of the gait frequency or of its first harmonic (a step is half a gait cycle),
    `peak_hz` = the frequency of the largest power above 0.2 Hz, and `seconds` of data used."""
    zs, _ = _project3(trajs) if trajs else ([], "")
    out: dict[str, float] = {}
    fs = 1.0 / dt
    n_min = int(round(min_seconds / dt))
    for name, lo, hi in H_BINS:
        power, freqs, used = None, None, 0
        for z, t in zip(zs, trajs):
            inside = (t["h"] >= lo) & (t["h"] < hi)
            edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(int), [0]])))
            for a, b in zip(edges[::2], edges[1::2]):
                if b - a < n_min:
                    continue
                seg = z[a:b] - z[a:b].mean(0)
                nfft = max(256, 1 << int(np.ceil(np.log2(len(seg)))))
                spec = np.abs(np.fft.rfft(seg * np.hanning(len(seg))[:, None], n=nfft, axis=0)) ** 2
                p = spec.sum(1)
                f = np.fft.rfftfreq(nfft, d=1.0 / fs)
                power = p if power is None else power + p
                freqs = f
                used += b - a
        if power is None or used == 0:
            continue
        assert freqs is not None  # set together with power
        nz = freqs > 0.05
        total = power[nz].sum()
        band = nz & ((np.abs(freqs - gait_hz) <= band_hz) | (np.abs(freqs - 2 * gait_hz) <= band_hz))
        above = freqs > 0.2
        out[f"gait_share@{name}"] = float(power[band].sum() / total) if total > 0 else float("nan")
        out[f"peak_hz@{name}"] = float(freqs[above][np.argmax(power[above])])
        out[f"seconds@{name}"] = float(used * dt)
    return out


def plot_latent_trajectories(trajs: list[dict[str, np.ndarray]], path: str | Path, h_range: float = 1.5,
                             title: str = "", structure: dict[str, float] | None = None) -> None:
    """Held-out latent trajectories in 3-D coloured by the command h, from two viewpoints
    (the paper's Fig. latent a/b)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    zs, label = _project3(trajs)
    cmap, norm = plt.get_cmap("coolwarm"), plt.Normalize(-h_range, h_range)
    fig = plt.figure(figsize=(11, 5))
    allz = np.concatenate(zs) if zs else np.zeros((1, 3))
    if allz.shape[1] < 3:
        zs = [np.pad(z, ((0, 0), (0, 3 - z.shape[1]))) for z in zs]
        allz = np.concatenate(zs)
    for j, (elev, azim) in enumerate(((25, -60), (75, 30))):
        ax = fig.add_subplot(1, 2, j + 1, projection="3d")
        for z, t in zip(zs, trajs):
            seg = np.stack([z[:-1], z[1:]], axis=1)
            lc = Line3DCollection(seg, colors=cmap(norm(t["h"][:-1])), linewidths=0.8)
            ax.add_collection3d(lc)
        lo, hi = allz.min(0), allz.max(0)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.view_init(elev=elev, azim=azim)
        ax.set_xlabel(f"{label} 1")
        ax.set_ylabel(f"{label} 2")
        ax.set_zlabel(f"{label} 3")
        ax.set_title(f"view {j + 1} (elev {elev}, azim {azim})", fontsize=9)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=norm)
    fig.colorbar(sm, ax=fig.axes, shrink=0.7, label="command h")
    text = title
    if structure:
        shares = ", ".join(f"{k[len('gait_share@'):]}: {v:.2f}" for k, v in structure.items() if k.startswith("gait_share@"))
        text += f"\ngait-band share of latent variance per h: {shares}"
    fig.suptitle(text, fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def quality_report(model: InternalModel, episodes: Sequence[EpisodeSequence], K: int, gait_hz: float,
                   seed: int = 0, figure: str | Path | None = None, title: str = "",
                   h_range: float = 1.5, n_particles: int = 32) -> dict[str, Any]:
    """Open-loop root error, latent structure and (optionally) the latent figure in one call."""
    out: dict[str, Any] = dict(open_loop_root_error(model, episodes, K, n_particles=n_particles, seed=seed))
    trajs = latent_trajectories(model, episodes, K, seed=seed)
    structure = latent_structure(trajs, model.dt, gait_hz)
    out.update(structure)
    if figure is not None and trajs:
        plot_latent_trajectories(trajs, figure, h_range=h_range, title=title, structure=structure)
    return out
