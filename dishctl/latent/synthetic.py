"""A commanded latent system with known ground truth, for tests and benchmarks of the internal models.

True latent y = (y1, y2, y3), driven by a command h (1-D) in DISH's own model class: the command
shifts the mean of a unit-variance input noise that enters through one input direction G(y)
(paper Eq. prior, z' = f(z) + sigma(z)(h + w)), integrated with Euler-Maruyama at `substeps` per
model step of dt:

    dy = f(y) dt + G(y) (h dt + s_w dW)
    gait:     (y1, y2) is a Hopf limit cycle of radius 1 at f0 Hz,
              f_12 = (1 - r^2) (y1, y2) + 2 pi f0 (-y2, y1),   G_12 = c_phase (-y2, y1)
              (h speeds the phase up: c_phase rad/s per unit h)
    heading:  f_3 = -y3 / tau,  G_3 = c_yaw              (a yaw rate that follows c_yaw tau h)

Observations (n_x features) x = [root motion (3), a fixed random nonlinear map of y] + noise:

    x[0:3] = (v_fwd, v_left, yaw_rate) = (1 + 0.2 y1, 0.1 y2, y3)     (m/s, m/s, rad/s)
    x[3:]  = W2 tanh(W1 y + c1) + c2                                    (random, fixed by `seed`)

so the root motion is read from x with root_motion_index = [0, 1, 2] and signs [1, 1, 1], like the
humanoid's features. Actions a (n_a), for the action-driven baselines, are a fixed random smooth
function of (y, h) (a stand-in for a policy pi(a | s, h)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from dishctl.registry import DISH


@dataclass
class SyntheticSystem:
    n_x: int = 24
    n_a: int = 6
    dt: float = 0.1
    substeps: int = 10
    f0: float = 1.0  # gait frequency [Hz]
    c_phase: float = 0.6  # phase speed per unit h [rad/s]
    c_yaw: float = 0.8  # yaw-rate input per unit h [rad/s^2]; steady yaw rate c_yaw * tau * h
    tau: float = 1.0  # yaw-rate time constant [s]
    s_w: float = 1.0  # scale of the input noise (1: the command is a unit-variance noise's mean)
    s_x: float = 0.05  # observation noise std
    seed: int = 0
    _W1: np.ndarray = field(init=False, repr=False)
    _c1: np.ndarray = field(init=False, repr=False)
    _W2: np.ndarray = field(init=False, repr=False)
    _c2: np.ndarray = field(init=False, repr=False)
    _Wa: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        n_hid = 16
        self._W1 = rng.normal(0.0, 1.0, (n_hid, 3))
        self._c1 = rng.normal(0.0, 0.5, n_hid)
        self._W2 = rng.normal(0.0, 1.0 / math.sqrt(n_hid), (self.n_x - 3, n_hid))
        self._c2 = rng.normal(0.0, 0.5, self.n_x - 3)
        self._Wa = rng.normal(0.0, 1.0, (self.n_a, 4))

    # ------------------------------------------------------------------ dynamics
    def drift(self, y: np.ndarray) -> np.ndarray:
        """f(y) (N, 3): the autonomous part of dy/dt."""
        y1, y2, y3 = y[:, 0], y[:, 1], y[:, 2]
        r2 = y1 * y1 + y2 * y2
        w = 2.0 * math.pi * self.f0
        return np.stack([(1.0 - r2) * y1 - w * y2, (1.0 - r2) * y2 + w * y1, -y3 / self.tau], axis=1)

    def input_direction(self, y: np.ndarray) -> np.ndarray:
        """G(y) (N, 3): where the command (and the input noise) pushes the state."""
        return np.stack([-self.c_phase * y[:, 1], self.c_phase * y[:, 0], np.full(len(y), self.c_yaw)], axis=1)

    def observe(self, y: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """x (..., n_x) of states y (..., 3); noiseless when rng is None."""
        root = np.stack([1.0 + 0.2 * y[..., 0], 0.1 * y[..., 1], y[..., 2]], axis=-1)
        rest = np.tanh(y @ self._W1.T + self._c1) @ self._W2.T + self._c2
        x = np.concatenate([root, rest], axis=-1)
        if rng is not None:
            x = x + self.s_x * rng.standard_normal(x.shape)
        return x

    def action(self, y: np.ndarray, h: np.ndarray) -> np.ndarray:
        """a (..., n_a) = tanh(Wa [y, h])."""
        return np.tanh(np.concatenate([y, h[..., None]], axis=-1) @ self._Wa.T)

    def initial(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """States on the limit cycle with random phase and small yaw rate (n, 3)."""
        phase = rng.uniform(0, 2 * math.pi, n)
        return np.stack([np.cos(phase), np.sin(phase), 0.1 * rng.standard_normal(n)], axis=1)

    def simulate(self, h: np.ndarray, rng: np.random.Generator, y0: np.ndarray | None = None,
                 noise: bool = True) -> dict[str, np.ndarray]:
        """Sequences under commands h (N, T) (h[:, k] acts from step k to k+1); `noise=False` gives
        the noiseless process and observations (the mean-field path a model's drift should follow).

        Returns y (N, T, 3), x (N, T, n_x), a (N, T, n_a), h (N, T) float32 arrays."""
        N, T = h.shape
        y = self.initial(N, rng) if y0 is None else np.array(y0, dtype=float)
        ys = np.empty((N, T, 3))
        d = self.dt / self.substeps
        for k in range(T):
            ys[:, k] = y
            for _ in range(self.substeps):
                v = h[:, k] * d
                if noise:
                    v = v + self.s_w * math.sqrt(d) * rng.standard_normal(N)
                y = y + self.drift(y) * d + self.input_direction(y) * v[:, None]
        x = self.observe(ys, rng if noise else None)
        return {
            "y": ys.astype(np.float32), "x": x.astype(np.float32),
            "a": self.action(ys, h).astype(np.float32), "h": h.astype(np.float32),
        }


def piecewise_commands(n: int, T: int, rng: np.random.Generator, h_max: float = 1.0,
                       hold: tuple[int, int] = (5, 20)) -> np.ndarray:
    """Piecewise-constant commands (n, T), levels ~ U(-h_max, h_max), holds of `hold` steps."""
    h = np.empty((n, T))
    for i in range(n):
        k = 0
        while k < T:
            d = int(rng.integers(hold[0], hold[1] + 1))
            h[i, k:k + d] = rng.uniform(-h_max, h_max)
            k += d
    return h


def windows(seq: dict[str, np.ndarray], K: int, hop: int = 1) -> dict[str, np.ndarray]:
    """Cut sequences (N, T, ...) into windows of K steps: x (W, K, n_x), h (W, K-1, 1),
    a (W, K-1, n_a), y (W, K, 3), episode (W,)."""
    N, T = seq["h"].shape
    starts = range(0, T - K + 1, hop)
    x = np.stack([seq["x"][:, s:s + K] for s in starts], axis=1).reshape(-1, K, seq["x"].shape[-1])
    y = np.stack([seq["y"][:, s:s + K] for s in starts], axis=1).reshape(-1, K, 3)
    h = np.stack([seq["h"][:, s:s + K - 1] for s in starts], axis=1).reshape(-1, K - 1, 1)
    a = np.stack([seq["a"][:, s:s + K - 1] for s in starts], axis=1).reshape(-1, K - 1, seq["a"].shape[-1])
    ep = np.repeat(np.arange(N), len(starts))
    return {"x": x, "y": y, "h": h, "a": a, "episode": ep}


def make_windowsets(system: SyntheticSystem, n_seq: int = 64, T: int = 40, K: int = 10, hop: int = 3,
                    holdout_fraction: float = 0.2, seed: int = 0):
    """(train, held-out) WindowSets of piecewise-constant-command sequences of `system`
    (held-out = whole sequences; normalisation from all frames)."""
    from dishctl.latent.io import ModelMeta
    from dishctl.latent.rollouts import WindowSet

    rng = np.random.default_rng(seed)
    seq = system.simulate(piecewise_commands(n_seq, T, rng), rng)
    w = windows(seq, K, hop=hop)
    meta = ModelMeta("synthetic", system.n_x, [0, 1, 2], [1.0, 1.0, 1.0], n_a=system.n_a, n_h=1)
    ws = WindowSet.from_arrays(w["x"], w["h"], w["a"], w["episode"], meta, dt=system.dt)
    return ws.split_by_episode(holdout_fraction, np.random.default_rng(seed + 1))


def held_out_commands(n: int, T: int, dt: float, rng: np.random.Generator) -> np.ndarray:
    """A command family never seen in training: smooth sinusoids h = A sin(2 pi t / P + phi), (n, T)."""
    t = np.arange(T) * dt
    amp = rng.uniform(0.3, 1.0, (n, 1))
    per = rng.uniform(1.5, 4.0, (n, 1))
    phi = rng.uniform(0, 2 * math.pi, (n, 1))
    return amp * np.sin(2 * math.pi * t[None] / per + phi)


def open_loop_errors(model, system: SyntheticSystem, x_mean: np.ndarray, x_std: np.ndarray, K: int = 10,
                     n: int = 16, particles: int = 64, seed: int = 5) -> dict[str, np.ndarray]:
    """Open-loop prediction error of `model` under held-out command sequences.

    For n fresh sequences: infer the state from K observed (noisy) frames, then predict the next K
    frames from the commands alone (particle mean of the decoded features, no process noise in the
    model), against the noiseless continuation of the true system from its true state at the last
    observed frame. Returns RMS per predicted step in units of the feature std: 'model', 'mean'
    (always predicting the data mean) and 'noise' (the observation noise floor)."""
    import torch

    from dishctl.latent.openloop import open_loop

    rng = np.random.default_rng(seed)
    H = held_out_commands(n, 2 * K, system.dt, rng)
    S = system.simulate(H, rng)
    # the target: the noiseless continuation from the true state at the last observed frame
    fut = system.simulate(H[:, K - 1:], rng, y0=S["y"][:, K - 1], noise=False)
    future = fut["x"][:, 1:]
    u_key = "a" if model.control == "a" else "h"
    err = np.zeros((n, K, system.n_x))
    for i in range(n):
        u = fut["a"][i, :K] if u_key == "a" else H[i, K - 1:2 * K - 1, None]
        kw = {"h_hist": H[i, :K, None]} if model.kind == DISH else {}
        states = open_loop(model, S["x"][i, :K], u, particles, torch.Generator().manual_seed(seed + i),
                           noise=False, **kw)
        with torch.no_grad():
            xp = model.decode(states[1:].reshape(-1, model.n_state)).reshape(K, particles, -1).mean(1).numpy()
        err[i] = (xp - future[i]) / x_std
    mean_err = (x_mean - future) / x_std
    return {
        "model": np.sqrt((err ** 2).mean(axis=(0, 2))),
        "mean": np.sqrt((mean_err ** 2).mean(axis=(0, 2))),
        "noise": np.full(K, np.sqrt(np.mean((system.s_x / x_std) ** 2))),
    }


def episode_sequences(system: SyntheticSystem, n: int = 6, T: int = 100, seed: int = 11,
                      hold: tuple[int, int] = (30, 60)):
    """Whole held-out episodes (`EpisodeSequence`, model rate) of `system` under piecewise-constant
    commands held 3-6 s, with the planar root pose integrated (Euler, as `root_path`) from the
    noiseless root motion x[0:3] of the true state; for the planner-style open-loop checks."""
    from dishctl.latent.openloop import root_path
    from dishctl.latent.rollouts import EpisodeSequence

    rng = np.random.default_rng(seed)
    h = piecewise_commands(n, T, rng, hold=hold)
    seq = system.simulate(h, rng)
    rm = system.observe(seq["y"].astype(np.float64))[..., :3]  # (n, T, 3) true root motion
    pose = root_path(np.transpose(rm, (1, 0, 2))[:-1], system.dt)  # (T, n, 3)
    return [EpisodeSequence(x=seq["x"][i], h=seq["h"][i, :-1, None], a=seq["a"][i, :-1],
                            pose=pose[:, i], episode=i) for i in range(n)]
