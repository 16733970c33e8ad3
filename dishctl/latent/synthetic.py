"""A commanded latent system with known ground truth, for tests and benchmarks of the internal models.

True latent y = (y1, y2, y3), driven by a command h (1-D), integrated with Euler-Maruyama at
`substeps` per model step of dt:

    gait:     (y1, y2) is a Hopf limit cycle of radius 1 whose phase speed depends on h,
              d(y1 + i y2) = [(1 - r^2) + i 2 pi (f0 + f_h h)] (y1 + i y2) dt + s_y dW
    heading:  dy3 = ((k_h h) - y3) / tau dt + s_y dW          (a yaw rate that follows h)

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


@dataclass
class SyntheticSystem:
    n_x: int = 24
    n_a: int = 6
    dt: float = 0.1
    substeps: int = 10
    f0: float = 1.0  # gait frequency at h = 0 [Hz]
    f_h: float = 0.3  # frequency change per unit h [Hz]
    k_h: float = 0.8  # steady yaw rate per unit h [rad/s]
    tau: float = 0.5  # yaw-rate time constant [s]
    s_y: float = 0.05  # latent diffusion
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
    def drift(self, y: np.ndarray, h: np.ndarray) -> np.ndarray:
        """dy/dt of states y (N, 3) under commands h (N,)."""
        y1, y2, y3 = y[:, 0], y[:, 1], y[:, 2]
        r2 = y1 * y1 + y2 * y2
        w = 2.0 * math.pi * (self.f0 + self.f_h * h)
        return np.stack([(1.0 - r2) * y1 - w * y2, (1.0 - r2) * y2 + w * y1, (self.k_h * h - y3) / self.tau], axis=1)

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
        """Sequences under commands h (N, T) (h[:, k] acts from step k to k+1).

        Returns y (N, T, 3), x (N, T, n_x), a (N, T, n_a), h (N, T) float32 arrays."""
        N, T = h.shape
        y = self.initial(N, rng) if y0 is None else np.array(y0, dtype=float)
        ys = np.empty((N, T, 3))
        d = self.dt / self.substeps
        for k in range(T):
            ys[:, k] = y
            for _ in range(self.substeps):
                y = y + self.drift(y, h[:, k]) * d
                if noise:
                    y = y + self.s_y * math.sqrt(d) * rng.standard_normal(y.shape)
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
