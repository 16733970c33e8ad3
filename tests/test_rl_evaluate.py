"""Yaw-rate measurement: sign convention and survival bookkeeping on a scripted env."""

import numpy as np

from dishctl.rl.evaluate import summarize, yaw_by_command


class _Turner:
    """Planar yaw turns at -h rad/s (so h = -1 turns left, positive yaw); falls after 2 s if h > 0."""

    dt = 0.1

    def reset(self, seed=None, options=None):
        self.h = float(options["h"][0])
        self.k = 0
        self.yaw = 3.0  # near the +-pi wrap, so unwrapping matters
        return np.zeros(3), {"planar_pose": np.array([0.0, 0.0, self.yaw])}

    def step(self, a):
        self.k += 1
        self.yaw = (self.yaw - self.h * self.dt + np.pi) % (2 * np.pi) - np.pi
        fell = self.h > 0 and self.k * self.dt >= 2.0
        return np.zeros(3), 1.0, fell, False, {"planar_pose": np.array([self.k * 0.1, 0.0, self.yaw]), "fell": fell}


def test_yaw_rate_sign_and_survival():
    rows = yaw_by_command(_Turner(), lambda s, h: np.zeros(1), [-1.0, 0.0, 1.0], lambda h: 1, episodes=2, seconds=5.0)
    by_h = {r["h"]: r for r in summarize(rows)}
    assert np.isclose(by_h[-1.0]["yaw_rate_mean"], 1.0) and np.isclose(by_h[0.0]["yaw_rate_mean"], 0.0)
    assert np.isclose(by_h[1.0]["yaw_rate_mean"], -1.0)  # from the 1 s before the fall's last second
    assert np.isclose(by_h[-1.0]["survival_s_mean"], 5.0) and by_h[-1.0]["fall_frac"] == 0.0
    assert np.isclose(by_h[1.0]["survival_s_mean"], 2.0) and by_h[1.0]["fall_frac"] == 1.0
    assert np.isclose(by_h[0.0]["speed_mean"], 1.0)
