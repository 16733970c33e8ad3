"""The map built into pybullet matches the planner's planar geometry, and the env reports contact
with it."""

import numpy as np
import pybullet as pb
import pytest
import torch

from dishctl.planning.maps import load_map, parse_map
from dishctl.planning.scene import build_obstacles

torch.set_num_threads(1)


@pytest.fixture
def client():
    c = pb.connect(pb.DIRECT)
    yield c
    pb.disconnect(c)


@pytest.mark.parametrize("name", ["bugtrap", "cluttered"])
def test_pybullet_bodies_match_the_planar_signed_distance(client, name):
    spec = load_map(name)
    ids = build_obstacles(client, spec)
    r = 0.01
    probe = pb.createMultiBody(0.0, pb.createCollisionShape(pb.GEOM_SPHERE, radius=r, physicsClientId=client), -1, [0, 0.5, 0], physicsClientId=client)
    rng = np.random.default_rng(0)
    b = spec.bounds
    pts = np.stack([rng.uniform(b.x_min, b.x_max, 300), rng.uniform(b.y_min, b.y_max, 300)], axis=1)
    sdf = spec.obstacle_set().distance(torch.tensor(pts, dtype=torch.float32)).numpy()
    bullet = []
    for X, Y in pts:
        pb.resetBasePositionAndOrientation(probe, [X, 0.5, -Y], [0, 0, 0, 1], physicsClientId=client)
        d = [cp[8] for i in ids for cp in pb.getClosestPoints(probe, i, 20.0, physicsClientId=client)]
        bullet.append(min(d) + r)
    bullet = np.array(bullet)
    near = sdf < 3.0
    assert near.sum() > 50
    assert np.abs(bullet[near] - sdf[near]).max() < 1e-3, np.abs(bullet - sdf).max()


def test_env_reports_contact_with_map_obstacles():
    from dishctl.planning.scene import attach_map, reset_at
    from dishctl.rl.playback import c_stdout_to_stderr
    from dishctl.sim.config import EnvConfig
    from dishctl.sim.env import HumanoidImitationEnv

    spec = parse_map({"bounds": {"x_min": -5, "x_max": 5, "y_min": -5, "y_max": 5}, "start": {"x": 0, "y": 0},
                      "goal": {"x": 4, "y": 0}, "body_radius": 0.0,
                      "obstacles": [{"type": "box", "center": [0.35, 0.0], "size": [0.2, 2.0]}]}, "wall-in-front")
    with c_stdout_to_stderr():
        env = HumanoidImitationEnv(EnvConfig())
    try:
        ids = attach_map(env, spec)
        assert set(ids) == set(env.obstacle_bodies)
        obs, info = reset_at(env, (0.0, 0.0, 0.0), seed=0, task=1, phase=0.0)
        hits = [env.step(np.zeros(36))[4]["collision"] for _ in range(15)]
        assert any(hits)
        env.clear_obstacle_bodies()
        reset_at(env, (0.0, 0.0, 0.0), seed=0, task=1, phase=0.0)
        assert not any(env.step(np.zeros(36))[4]["collision"] for _ in range(15))
    finally:
        env.close()


def test_place_reference_puts_the_clip_on_the_walker_pose():
    """After a lead-in the evaluation re-places the reference on the walker: its path starts at
    the walker's planar position, and turns by the walker's heading minus the clip's."""
    from dishctl.planning.scene import reference_path, reset_at
    from dishctl.rl.playback import c_stdout_to_stderr
    from dishctl.sim.config import EnvConfig
    from dishctl.sim.env import HumanoidImitationEnv

    with c_stdout_to_stderr():
        env = HumanoidImitationEnv(EnvConfig())
    try:
        reset_at(env, (0.0, 0.0, 0.0), seed=0, task=1, phase=0.3)
        for _ in range(20):  # zero actions: the root drifts off the clip's path
            info = env.step(np.zeros(36))[4]
        pose = np.asarray(info["planar_pose"], dtype=float)
        before = reference_path(env, 2.0)
        env.place_reference(pose)
        after = reference_path(env, 2.0)
        assert np.linalg.norm(after[0] - pose[:2]) < 1e-9 < np.linalg.norm(before[0] - pose[:2]) - 1e-3
        # the same path, turned: from the clip's heading now to the walker's
        clip_yaw = env.reference.planar_pose(env.clip_time, None)[2]
        d = pose[2] - clip_yaw
        c, s = np.cos(d), np.sin(d)
        own = np.array([env.reference.planar_pose(env.clip_time + 0.1 * k, None)[:2] for k in range(21)])
        rel = own - own[0]
        expect = np.stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1]], axis=1) + pose[:2]
        assert np.abs(after - expect).max() < 1e-6
    finally:
        env.close()


class _LeadModel:
    """The two attributes of an internal model that a running start reads."""

    dt, control = 0.1, "h"


def _env_recording_resets():
    """A humanoid env whose reset records each planar_pose it is given: (env, list of poses)."""
    from dishctl.rl.playback import c_stdout_to_stderr
    from dishctl.sim.config import EnvConfig
    from dishctl.sim.env import HumanoidImitationEnv

    with c_stdout_to_stderr():
        env = HumanoidImitationEnv(EnvConfig())
    resets = []
    reset = env.reset

    def spy(seed=None, options=None):
        resets.append(tuple(options["planar_pose"]))
        return reset(seed=seed, options=options)

    env.reset = spy
    return env, resets


def test_a_running_start_begins_behind_the_start_by_the_clip_s_own_walk():
    """navigate.lead_in_s: the reset moves back along the start heading by the straight clip's
    displacement over the lead-in, which is then walked (10 model steps of history for 1 s)."""
    from dishctl.planning.navigate import running_start

    env, resets = _env_recording_resets()
    try:
        start = (2.0, 1.0, np.pi)  # facing -X
        obs, info, history = running_start(env, lambda o, h: np.zeros(36), start, 0, 0.25, 0.0, _LeadModel())
        assert history is None and resets == [start]
        resets.clear()
        obs, info, (x, u) = running_start(env, lambda o, h: np.zeros(36), start, 0, 0.25, 1.0, _LeadModel())
        assert len(resets) == 2 and resets[0] == start
        back = np.asarray(resets[1])
        d = np.asarray(start[:2]) - back[:2]  # the clip's walk over 1 s, along the start heading (-X)
        assert back[2] == start[2] and 0.6 < -d[0] < 1.0 and abs(d[1]) < 0.15
        assert x.shape == (10, len(info["features"])) and u.shape == (10, 1) and np.all(u == 0.0)
        with pytest.raises(ValueError, match="lead_in_s"):
            running_start(env, None, start, 0, 0.25, 1.0, _LeadModel())
    finally:
        env.close()


def test_a_running_start_is_shortened_to_the_room_behind_the_start():
    """In the bug trap the start faces the mouth with the closed end 0.95 m behind: a 1 s running
    start (~0.9 m of the clip's walk) would reset the walker against the wall. With the map it is cut
    to the free length (body_radius from the wall) and its time with it, to whole model steps."""
    from dishctl.planning.maps import load_map
    from dishctl.planning.navigate import free_run_fraction, running_start

    trap, clutter = load_map("bugtrap"), load_map("cluttered")
    s0 = trap.start.pose
    assert free_run_fraction(trap, s0[:2], s0[:2] + np.array([0.9, 0.0])) == pytest.approx(0.5 / 0.9, abs=0.03)
    assert free_run_fraction(trap, s0[:2], s0[:2] + np.array([0.4, 0.0])) == 1.0
    assert free_run_fraction(trap, s0[:2], s0[:2] + np.array([0.0, 0.0])) == 1.0
    c0 = clutter.start.pose
    assert free_run_fraction(clutter, c0[:2], c0[:2] - np.array([0.9, 0.0])) == 1.0  # room behind the clutter's start

    env, resets = _env_recording_resets()
    try:
        obs, info, (x, u) = running_start(env, lambda o, h: np.zeros(36), s0, 0, 0.25, 1.0, _LeadModel(), trap)
        back = np.asarray(resets[-1])
        assert 0.3 < back[0] <= 0.5 + 1e-6 and abs(back[1]) < 0.1  # behind the start (+X), clear of the wall at 0.95
        assert 3 <= len(x) <= 6 and u.shape == (len(x), 1)
        resets.clear()
        obs, info, (x, u) = running_start(env, lambda o, h: np.zeros(36), c0, 0, 0.25, 1.0, _LeadModel(), clutter)
        assert len(x) == 10  # nothing in the way: the full second
    finally:
        env.close()
