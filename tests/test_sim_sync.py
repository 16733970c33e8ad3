"""DeepMimic's reference placement in the env: per-cycle root sync, root-rotation failure, switching
the task inside an episode. A straight-walking policy (DeepMimic's humanoid3d_walk, which ignores h)
on a turning clip is the lagging character: its motion is the same with or without the sync, only
the reference (and so the reward) differs."""

import math

import numpy as np
import pytest

from dishctl.rl.playback import deepmimic_policy
from dishctl.sim.config import EnvConfig
from dishctl.sim.env import HumanoidImitationEnv
from dishctl.sim.kinematics import heading_of

LEFT, STRAIGHT = "walker/turn_left1.txt", "walker/0walk_forward.txt"


@pytest.fixture(scope="module")
def walk():
    return deepmimic_policy("deepmimic:humanoid3d_walk")


def _run(cfg: EnvConfig, policy, steps: int, task: int = 0, phase: float = 0.0):
    """Per step: (root term, reward, |reference root - character root| horizontally, fell, info)."""
    env = HumanoidImitationEnv(cfg)
    try:
        s, info = env.reset(seed=0, options={"task": task, "phase": phase})
        out = []
        for _ in range(steps):
            s, r, term, trunc, info = env.step(policy(s, info["h"]))
            r_pos = env.reference.targets(env.clip_time, env._placement)[0]
            import pybullet as pb

            c_pos = np.asarray(pb.getBasePositionAndOrientation(env.humanoid, physicsClientId=env.client)[0])
            gap = float(np.hypot(*(r_pos - c_pos)[[0, 2]]))
            out.append((info["reward_terms"]["root"], r, gap, info["fell"], info, env._cycle_of(env.clip_time)))
            if term or trunc:
                break
        return out
    finally:
        env.close()


def test_position_sync_keeps_the_lagging_character_on_its_reference(walk):
    cfg = dict(clips=[LEFT], task_h=[[0.0]], random_phase_init=False)
    synced = _run(EnvConfig(**cfg, sync_root_pos=True), walk, 240)
    free = _run(EnvConfig(**cfg, sync_root_pos=False), walk, 240)
    assert len(synced) == len(free) == 240  # same motion: the walk policy does not see the reference
    # right after each cycle start the synced reference sits on the character; the free one drifts
    starts = [k for k in range(1, 240) if synced[k][5] != synced[k - 1][5]]
    assert len(starts) == 6  # 8 s of a 1.233 s cycle
    gaps_synced = [synced[k][2] for k in starts]
    gaps_free = [free[k][2] for k in starts]
    assert max(gaps_synced) < 1e-6, gaps_synced
    assert gaps_free[-1] > 1.0, gaps_free
    # the root term stays informative cycle after cycle (not ~0 as without the sync)
    late = slice(90, 240)
    root_synced = np.mean([x[0] for x in synced[late]])
    root_free = np.mean([x[0] for x in free[late]])
    assert root_synced > 3 * root_free and root_synced > 0.04, (root_synced, root_free)


def test_sync_leaves_a_good_policy_on_its_own_clip_scoring_as_before(walk):
    cfg = dict(clips=["humanoid3d_walk.txt"], task_h=[[0.0]], random_phase_init=False)
    synced = _run(EnvConfig(**cfg, sync_root_pos=True), walk, 300)
    free = _run(EnvConfig(**cfg, sync_root_pos=False), walk, 300)
    assert len(synced) == len(free) == 300 and not any(x[3] for x in synced)
    r_s, r_f = np.mean([x[1] for x in synced]), np.mean([x[1] for x in free])
    assert r_s > 0.5 and r_s >= r_f - 0.02, (r_s, r_f)


def test_heading_sync_turns_the_reference_to_the_character(walk):
    cfg = dict(clips=[LEFT], task_h=[[0.0]], random_phase_init=False)
    pos_only = _run(EnvConfig(**cfg, sync_root_pos=True), walk, 240)
    both = _run(EnvConfig(**cfg, sync_root_pos=True, sync_root_rot=True), walk, 240)
    # heading sync forgives the missing turn (why it is off in the paper profile)
    assert np.mean([x[0] for x in both[90:]]) > np.mean([x[0] for x in pos_only[90:]]) + 0.1


def test_root_rotation_failure_ends_an_under_turning_episode(walk):
    cfg = dict(clips=[LEFT], task_h=[[0.0]], random_phase_init=False)
    failing = _run(EnvConfig(**cfg, root_rot_fail_deg=90.0), walk, 400)
    free = _run(EnvConfig(**cfg), walk, 400)
    last = failing[-1][4]
    assert last["fell"] and last["root_rot_fail"] and last["root_rot_err"] > math.pi / 2
    assert 1.5 < last["time"] < 8.0  # the clip turns ~45 deg/s: 90 deg apart after ~2-4 s
    assert len(free) == 400 and not any(x[4]["root_rot_fail"] for x in free)
    assert max(x[4]["root_rot_err"] for x in free) > math.pi / 2  # measured, just not a failure


def test_switch_task_keeps_the_phase_and_replaces_the_reference_on_the_character(walk):
    env = HumanoidImitationEnv(EnvConfig(clips=[LEFT, STRAIGHT], task_h=[[-1.0], [0.0]], random_phase_init=False))
    try:
        s, info = env.reset(seed=0, options={"task": 0, "phase": 0.3})
        for _ in range(50):
            s, r, term, trunc, info = env.step(walk(s, info["h"]))
        ph_before = info["phase"]
        old_heading = heading_of(env.reference.targets(env.clip_time, env._placement)[1])
        env.switch_task(1)
        assert env.task == 1 and np.allclose(env.h, [0.0])
        r_pos, r_orn = env.reference.targets(env.clip_time, env._placement)[:2]
        import pybullet as pb

        c_pos = np.asarray(pb.getBasePositionAndOrientation(env.humanoid, physicsClientId=env.client)[0])
        assert np.hypot(*(r_pos - c_pos)[[0, 2]]) < 1e-6
        assert abs(math.remainder(heading_of(r_orn) - old_heading, 2 * math.pi)) < 1e-6
        s, r, term, trunc, info = env.step(walk(s, info["h"]))
        assert info["task"] == 1 and abs(info["phase"] - (ph_before + env.dt / env.reference.cycle_time) % 1.0) < 1e-6
        assert not term and r > 0.2  # the character is on its new reference: the reward does not collapse
        with pytest.raises(Exception, match="out of range"):
            env.switch_task(5)
    finally:
        env.close()


def test_sync_every_n_cycles_lets_the_lag_build_and_then_resets_it(walk):
    """sync_every_cycles = 3: the reference is re-placed at cycles 3 and 6 only, so the gap to a
    character slower than its clip grows over three cycles, and the root term pays for it."""
    cfg = dict(clips=[STRAIGHT], task_h=[[0.0]], random_phase_init=False)
    every1 = _run(EnvConfig(**cfg), walk, 240)
    every3 = _run(EnvConfig(**cfg, sync_every_cycles=3), walk, 240)
    assert len(every1) == len(every3) == 240  # same motion: the walk policy does not see the reference
    starts = [k for k in range(1, 240) if every1[k][5] != every1[k - 1][5]]
    assert len(starts) == 6
    g1 = [every1[k][2] for k in starts]
    g3 = [every3[k][2] for k in starts]
    assert max(g1) < 1e-6, g1
    assert g3[2] < 1e-6 and g3[5] < 1e-6, g3  # cycles 3 and 6
    # between syncs the gap only grows: DeepMimic's walk policy is slower than this clip
    assert g3[1] > g3[0] > 0.02 and g3[4] > g3[3] > 0.02, g3
    late = slice(60, 240)
    assert np.mean([x[0] for x in every3[late]]) < np.mean([x[0] for x in every1[late]]) - 0.01


def test_sync_every_cycles_is_validated():
    with pytest.raises(ValueError):
        EnvConfig(sync_every_cycles=0)


def test_lateral_sync_carries_the_along_track_lag_and_removes_the_sideways_gap(walk):
    """sync_axes 'lateral' (a pace arm): at each cycle start the reference moves onto the character only
    across its own heading, so the gap left is along the reference's heading (a lag that the root term
    keeps charging) and it is never smaller than the horizontal sync's (zero)."""
    cfg = dict(clips=[STRAIGHT], task_h=[[0.0]], random_phase_init=False)
    env = HumanoidImitationEnv(EnvConfig(**cfg, sync_axes="lateral"))
    try:
        s, info = env.reset(seed=0, options={"task": 0, "phase": 0.0})
        import pybullet as pb

        cycle, seen = env._cycle_of(env.clip_time), 0
        for _ in range(240):
            s, r, term, trunc, info = env.step(walk(s, info["h"]))
            if env._cycle_of(env.clip_time) != cycle:
                cycle = env._cycle_of(env.clip_time)
                r_pos, r_orn = env.reference.targets(env.clip_time, env._placement)[:2]
                c_pos = np.asarray(pb.getBasePositionAndOrientation(env.humanoid, physicsClientId=env.client)[0])
                yaw = heading_of(r_orn)
                d = (c_pos - r_pos)[[0, 2]]
                lateral = abs(float(d @ np.array([math.sin(yaw), math.cos(yaw)])))
                assert lateral < 1e-6, lateral
                seen += 1
            if term or trunc:
                break
        assert seen >= 5
    finally:
        env.close()


def test_deepmimic_velocity_scales_charge_a_com_velocity_error_ten_times_harder():
    from dishctl.sim.reward import DEEPMIMIC_VEL_SCALES, dish_reward

    z3, q = np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0])
    from dishctl.sim import layout

    jvel, ee = np.zeros(28), np.zeros((4, 3))
    joints = np.zeros(int(layout.JOINT_OFFSETS[-1] + layout.JOINT_DOFS[-1]))
    args = (z3, q, z3, z3, joints, jvel, ee, np.array([0.1, 0.0, 0.0]),
            z3, q, z3, z3, joints, jvel, ee, z3)
    _, paper = dish_reward(*args)
    _, dm = dish_reward(*args, root_vel_scale=DEEPMIMIC_VEL_SCALES["root_vel"],
                        com_vel_scale=DEEPMIMIC_VEL_SCALES["com_vel"])
    assert math.isclose(math.log(paper["com"]), -0.01) and math.isclose(math.log(dm["com"]), -0.1)
