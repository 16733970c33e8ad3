"""`play`: the converted walk policy in our environment, side by side with pybullet's port."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dishctl.errors import ConfigError
from dishctl.rl.deepmimic import load_actor
from dishctl.rl.playback import episode_phases, load_policy, summarise
from dishctl.sim.config import EnvConfig
from stages.play import play_env_config, run_play
from tests._port_runner import PortRunner

torch.set_num_threads(1)


def test_walk_policy_walks_in_our_env():
    # seed 0's first phase is 0.637; DeepMimic's walk goes ~0.87 m/s
    rows = run_play("deepmimic:humanoid3d_walk", episodes=1, seconds=2.0, seed=0)
    r = rows[0]
    assert r["phase"] == pytest.approx(episode_phases(0, 1)[0], abs=1e-6)
    assert not r["fell"] and r["seconds"] == pytest.approx(2.0)
    assert r["distance"] > 1.4 and r["mean_reward"] > 0.5
    assert abs(r["yaw_rate"]) < 0.3  # walks straight
    assert r["steps"] == 60


def test_a_neutral_policy_falls_and_ends_the_episode():
    a_mean = load_actor().a_mean.double().numpy()
    rows = run_play(lambda s, h: a_mean, clip="humanoid3d_walk", episodes=2, seconds=3.0, seed=1)
    assert all(r["fell"] and r["seconds"] < 1.5 for r in rows)
    s = summarise(rows, 3.0)
    assert s["survived_full"] == 0 and s["episodes"] == 2


def test_task_and_command_reach_the_policy():
    seen = []
    a_mean = load_actor().a_mean.double().numpy()

    def policy(s, h):
        seen.append(np.array(h))
        return a_mean

    rows = run_play(policy, task="left", episodes=1, seconds=0.2, seed=0)
    assert rows[0]["task"] == 0 and rows[0]["h"] == -1.0 and np.all(np.array(seen) == -1.0)
    seen.clear()
    rows = run_play(policy, task="right", command=0.25, episodes=1, seconds=0.2, seed=0)
    assert rows[0]["task"] == 2 and np.all(np.array(seen) == 0.25)


def test_play_errors_are_named():
    with pytest.raises(ConfigError, match="either --clip or --task"):
        run_play("deepmimic:humanoid3d_walk", clip="humanoid3d_walk", task="left", episodes=1, seconds=1)
    with pytest.raises(ConfigError, match="--task 'sideways'"):
        run_play("deepmimic:humanoid3d_walk", task="sideways", episodes=1, seconds=1)
    with pytest.raises(ConfigError, match="no artifact store"):
        run_play("paper/iter-1/imitate", task="left", episodes=1, seconds=1)
    with pytest.raises(ConfigError, match="no loader"):
        load_policy("nosuchscheme:thing")


def test_play_env_config_single_clip_and_long_enough():
    cfg, single = play_env_config(EnvConfig(), "humanoid3d_walk", seconds=30.0)
    assert single and cfg.clips == ["humanoid3d_walk.txt"] and cfg.task_h == [[0.0]]
    assert cfg.episode_seconds == 30.0


def test_our_env_tracks_pybullets_port_step_by_step():
    """Same start phase, each side driven by the converted policy from its own state (the port with
    exactly 8 substeps per action, as ours): the states agree to 1e-3 over 1 s. A different state
    layout, action mapping, PD gain or substep handling would diverge within one control step."""
    from dishctl.sim.env import HumanoidImitationEnv

    actor = load_actor()
    port = PortRunner("humanoid3d_walk")
    env = HumanoidImitationEnv(EnvConfig(clips=["humanoid3d_walk.txt"], task_h=[[0.0]]))
    try:
        port.reset(0.3)
        s_port = np.array(port.env.record_state(0))
        s_ours, _ = env.reset(seed=0, options={"task": 0, "phase": 0.3})
        assert np.abs(s_port - s_ours).max() < 1e-3
        for _ in range(30):
            port.env.set_action(0, actor.act(s_port))
            for _ in range(8):
                port.env.update(port.time_step)
            s_port = np.array(port.env.record_state(0))
            s_ours, *_ = env.step(actor.act(s_ours))
        assert np.abs(s_port - s_ours).max() < 1e-3
    finally:
        env.close()


def test_video_of_the_first_episode(tmp_path):
    imageio = pytest.importorskip("imageio.v2")
    pytest.importorskip("imageio_ffmpeg")
    cfg = EnvConfig(render_width=64, render_height=48)
    out = tmp_path / "walk.mp4"
    rows = run_play("deepmimic:humanoid3d_walk", episodes=2, seconds=0.3, seed=0, video_path=out, env_config=cfg)
    assert len(rows) == 2 and out.is_file()
    frames = [f for f in imageio.get_reader(out)]  # list() would trust its len(), which is inf
    assert len(frames) == rows[0]["steps"] + 1  # the reset frame plus one per control step
    assert frames[0].shape[:2] == (48, 64)
    assert np.std(frames[0]) > 5  # a rendered scene, not a blank image
