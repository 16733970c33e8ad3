"""A cheap multi-task, command-conditioned environment with the humanoid env's interface.

Used by the RL tests and the smoke profile so PPO, samplers and checkpoints can be exercised in
seconds. It mimics the imitation setting: a phase variable cycles at 1 Hz, the task t picks a
reference trajectory x*_t(phase), the reward exp(-2 |x - x*_t|^2 / n) lies in [0, 1], leaving the
bounds is a fall (termination) and the time limit is a truncation. The task is *not* in the
observation: only the command h tells the policy which reference to follow, as for pi(a|s,h).

Dynamics (per step): x_{k+1} = 0.7 x_k + 0.6 B a_k, with a fixed well-conditioned B.
"""

from __future__ import annotations

import time

import numpy as np

from dishctl.rl.config import ToyEnvConfig


class CommandToyEnv:
    """reset(seed, options={'task', 'h', 'phase'}) / set_command(h) / step(a) like HumanoidImitationEnv."""

    def __init__(self, config: ToyEnvConfig | None = None):
        self.config = config or ToyEnvConfig()
        c = self.config
        self.n_x = c.n_s - 2
        self.observation_size = c.n_s
        self.action_size = c.n_a
        self.dt = c.dt
        g = np.random.default_rng(12345)  # fixed structure of the toy problem, not run randomness
        self._B = np.linalg.qr(g.normal(size=(self.n_x, max(self.n_x, c.n_a))))[0][:, : c.n_a]
        self._offsets = g.uniform(0, 2 * np.pi, size=self.n_x)
        self._rng = np.random.default_rng(0)
        self.task = 0
        self.h = np.zeros(1)
        self.phase = 0.0
        self.x = np.zeros(self.n_x)
        self.k = 0

    # DeepMimic-style action normaliser of this env: identity.
    @property
    def action_offset(self) -> np.ndarray:
        return np.zeros(self.action_size)

    @property
    def action_scale(self) -> np.ndarray:
        return np.ones(self.action_size)

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return -2.0 * np.ones(self.action_size), 2.0 * np.ones(self.action_size)

    def _target(self) -> np.ndarray:
        # task 0, 1, 2 -> amplitude +1, 0 (plus a constant), -1: the tasks need opposite actions
        amp = 1.0 - self.task
        return amp * np.sin(2 * np.pi * self.phase + self._offsets) + 0.3 * (self.task == 1)

    def _obs(self) -> np.ndarray:
        p = 2 * np.pi * self.phase
        return np.concatenate([[np.cos(p), np.sin(p)], self.x]).astype(np.float64)

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = options or {}
        self.task = int(options.get("task", 0))
        self.h = np.asarray(options.get("h", [0.0]), dtype=np.float64).reshape(-1)
        ph = options.get("phase")
        self.phase = float(self._rng.uniform()) if ph is None else float(ph)
        self.x = self._rng.normal(scale=0.1, size=self.n_x)
        self.k = 0
        return self._obs(), self._info(False)

    def set_command(self, h) -> None:
        self.h = np.asarray(h, dtype=np.float64).reshape(-1)

    def switch_task(self, task: int, h=None) -> None:
        """Change the task inside an episode (the phase carries on), as HumanoidImitationEnv."""
        self.task = int(task)
        if h is not None:
            self.set_command(h)

    def _info(self, fell: bool) -> dict:
        return {
            "task": self.task,
            "h": self.h.copy(),
            "features": self.x.copy(),
            "planar_pose": np.zeros(3),
            "fell": fell,
            "time": self.k * self.dt,
        }

    def step(self, a):
        if self.config.step_delay_s > 0:
            time.sleep(self.config.step_delay_s)
        a = np.clip(np.asarray(a, dtype=np.float64), *self.action_bounds)
        self.x = 0.7 * self.x + 0.6 * self._B @ a
        self.phase = (self.phase + self.dt) % 1.0
        self.k += 1
        err = self.x - self._target()
        reward = float(np.exp(-2.0 * np.dot(err, err) / self.n_x))
        fell = bool(np.any(np.abs(self.x) > self.config.fall_bound))
        truncated = (not fell) and self.k >= self.config.episode_steps
        return self._obs(), reward, fell, truncated, self._info(fell)

    def close(self) -> None:
        pass
