"""`collect`: the humanoid under random commands with DeepMimic's walk policy, across workers,
streamed into a rollout file whose features, poses and windows agree with each other."""

from __future__ import annotations

import numpy as np
import pytest

from dishctl.errors import ConfigError
from dishctl.latent.collect import PolicySpec, build_policy, collect
from dishctl.latent.config import CollectConfig
from dishctl.latent.rollouts import read_attrs, read_windows


def zero_action_policy(scale: float = 0.0):
    """A policy factory for the tests: the zero action (the character collapses)."""
    return lambda s, h: np.zeros(36) + scale


@pytest.fixture(scope="module")
def walk_rollouts(tmp_path_factory):
    path = tmp_path_factory.mktemp("collect") / "rollouts.h5"
    cfg = CollectConfig(episodes=3, episode_seconds=2.5, workers=2)
    out = collect(path, cfg, PolicySpec("deepmimic", "deepmimic:humanoid3d_walk"), seed=3)
    return path, cfg, out


def test_parallel_collection_writes_every_episode_in_order(walk_rollouts):
    path, cfg, out = walk_rollouts
    attrs = read_attrs(path)
    assert out["n_episodes"] == attrs["n_episodes"] == 3
    assert attrs["feature_set"] == "vel90" and attrs["n_x"] == 90 and attrs["stride"] == 3
    assert attrs["policy"] == {"kind": "deepmimic", "ref": "deepmimic:humanoid3d_walk", "kwargs": {}}
    assert attrs["collection_config"]["seed"] == 3
    import h5py

    with h5py.File(path) as f:
        ep = f["steps/episode"][:]
        assert (np.diff(ep) >= 0).all() and set(ep) == {0, 1, 2}
        assert f["steps/s"].shape[1] == 197 and f["steps/a"].shape[1] == 36
        seeds = f["episodes/seed"][:]
        h = f["steps/h"][:]
        # each episode's commands follow its own seeded schedule: episodes differ
        assert len(set(seeds.tolist())) == 3
        assert len({float(h[ep == e][0, 0]) for e in range(3)}) > 1


def test_root_motion_features_integrate_to_the_recorded_planar_path(walk_rollouts):
    """The convention every model relies on: x[idx] * sign = (v_fwd, v_left, yaw_rate) and
    d(X, Y)/dt = R(yaw) (v_fwd, v_left), d yaw/dt = yaw_rate."""
    path, _, _ = walk_rollouts
    import h5py

    with h5py.File(path) as f:
        x, pose, ep = f["steps/x"][:], f["steps/pose"][:], f["steps/episode"][:]
        idx, sign, dt = f.attrs["root_motion_index"], f.attrs["root_motion_sign"], f.attrs["control_dt"]
    m = ep == 0
    rm = x[m][:, idx] * sign
    p = pose[m].astype(np.float64)
    yaw = np.unwrap(p[:, 2])
    c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    vX = (c * rm[:-1, 0] - s * rm[:-1, 1] + c * rm[1:, 0] - s * rm[1:, 1]) / 2
    vY = (s * rm[:-1, 0] + c * rm[:-1, 1] + s * rm[1:, 0] + c * rm[1:, 1]) / 2
    dX, dY = np.diff(p[:, 0]) / dt, np.diff(p[:, 1]) / dt
    assert np.sqrt(np.mean((dX - vX) ** 2)) < 0.1 * np.sqrt(np.mean(dX ** 2)) + 0.05
    assert np.sqrt(np.mean((dY - vY) ** 2)) < 0.1 * np.sqrt(np.mean(dX ** 2)) + 0.05
    assert rm[:, 0].mean() > 0.3  # the walk policy walks forwards


def test_windows_of_the_collection_load_for_fitting(walk_rollouts):
    path, cfg, out = walk_rollouts
    ws = read_windows(path, expect_feature_set="vel90")
    assert len(ws) == out["n_windows"] > 0
    assert ws.x.shape[1:] == (10, 90) and ws.h.shape[1:] == (9, 1) and ws.a.shape[1:] == (9, 36)
    assert np.isfinite(ws.x).all() and (ws.x_std > 0).all()


def test_falls_are_kept_and_flagged_and_their_windows_excluded(tmp_path):
    path = tmp_path / "fall.h5"
    cfg = CollectConfig(episodes=1, episode_seconds=4.0, workers=1)
    out = collect(path, cfg, PolicySpec("factory", "tests.test_latent_collect:zero_action_policy"), seed=0)
    import h5py

    with h5py.File(path) as f:
        fell = f["episodes/fell"][:]
        T = int(f["episodes/length"][0])
        assert out["n_fell"] == 1 and fell.all() and f["steps/fall"][T - 1] and f["steps/fall"][:].sum() == 1
        assert T < 4.0 * 30  # it fell before the end
        starts = f["windows/start"][:]
    if len(starts):
        assert starts.max() + 3 * 9 < T - 1  # no window reaches the fall row


def test_policy_specs_are_checked():
    with pytest.raises(ConfigError, match="expected 'package.module:function'"):
        build_policy(PolicySpec("factory", "no_colon"))
    with pytest.raises(ConfigError, match="expected 'checkpoint', 'deepmimic' or 'factory'"):
        build_policy(PolicySpec("tf", "x"))
    pol = build_policy(PolicySpec("factory", "tests.test_latent_collect:zero_action_policy", {"scale": 1.0}))
    assert np.allclose(pol(np.zeros(197), np.zeros(1)), 1.0)
