"""The env reproduces its recorded trajectories: a regression check for any change to dishctl.sim
that must not change what the simulator computes (speed work, refactoring).

`tests/data/sim_trajectories.npz` holds, per scenario (DeepMimic's walk policy, seeded random
actions that make the humanoid fall, both reward formulas and end-effector frames, stable PD at
120 Hz, an obstacle, a kinematic replay with perturbations, planar-pose resets), the actions and
every step's reward, reward terms, flags and info entries, and every 10th step's observation,
features and physics state. The test
replays the stored actions open loop (so the physics sees the same inputs) and compares every
quantity: float32 observations and features to 1e-6, float64 quantities to 1e-9, flags exactly.

A change that is meant to change the trajectories (a new reward, another physics setting) records
them again, and says so in its commit:

    .venv/bin/python -m tests.test_sim_trajectories
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet as pb
import pytest

from dishctl.sim.config import EnvConfig
from dishctl.sim.env import HumanoidImitationEnv

DATA = Path(__file__).resolve().parent / "data" / "sim_trajectories.npz"
N_STEPS = 120  # control steps per scenario (4 s), resets every 100 steps and on each fall

SCENARIOS: dict[str, tuple[dict, str, dict]] = {
    # name: (EnvConfig fields, action source, reset options)
    "walk_policy_dish": (dict(clips=["humanoid3d_walk"], task_h=[[0.0]]), "policy", {}),
    "walk_policy_deepmimic_reward": (dict(clips=["humanoid3d_walk"], task_h=[[0.0]], reward="deepmimic"), "policy", {}),
    "walk_policy_ee_world": (dict(clips=["humanoid3d_walk"], task_h=[[0.0]], ee_frame="world"), "policy", {}),
    "walker_tasks_policy": (dict(), "policy", {"planar_pose": (1.0, -2.0, 0.7)}),
    "walker_random_actions": (dict(), "random", {}),
    "walk_policy_pd120": (dict(clips=["humanoid3d_walk"], task_h=[[0.0]], pd_hz=120), "policy", {}),
    "obstacle": (dict(clips=["humanoid3d_walk"], task_h=[[0.0]], terminate_on_collision=True), "policy", {"obstacle": True}),
}
KEYS = ("obs", "reward", "flags", "features", "planar_pose", "terms", "misc", "physics", "action")
#: the large per-step arrays are kept every STRIDE-th record (a difference in the physics carries on
#: into later records), the rest at every record; observations and features are float32 in the env
SPARSE, STRIDE = ("obs", "features", "physics"), 10
FLOAT32 = ("obs", "features", "action")
TOL = {"obs": 1e-6, "features": 1e-6, "reward": 1e-9, "terms": 1e-9, "planar_pose": 1e-9, "misc": 1e-12, "physics": 1e-9}


def _record(env, obs, r, term, trunc, info, a, out) -> None:
    out["obs"].append(np.asarray(obs, dtype=np.float64))
    out["reward"].append(float(r))
    out["flags"].append([bool(term), bool(trunc), bool(info["fell"]), bool(info["collision"])])
    out["features"].append(np.asarray(info["features"], dtype=np.float64))
    out["planar_pose"].append(np.asarray(info["planar_pose"], dtype=np.float64))
    out["terms"].append([info["reward_terms"][k] for k in ("root", "pose", "vel", "ee", "com")])
    out["misc"].append([info["time"], info["phase"], float(info["task"]), *np.asarray(info["h"], float)])
    pos, orn = pb.getBasePositionAndOrientation(env.humanoid, physicsClientId=env.client)
    js = pb.getJointStatesMultiDof(env.humanoid, list(range(15)), physicsClientId=env.client)
    out["physics"].append(np.array(list(pos) + list(orn) + [x for j in js for x in j[0]] + [x for j in js for x in j[1]]))
    out["action"].append(np.zeros(36) if a is None else np.asarray(a, dtype=np.float64))


def run_scenario(name: str, actions: np.ndarray | None = None, policy=None) -> dict[str, np.ndarray]:
    """One scenario's records; with `actions` (one row per record, as stored) they are replayed,
    else they come from the scenario's source (`policy`, or seeded uniform random actions)."""
    kw, source, opts = SCENARIOS[name]
    env = HumanoidImitationEnv(EnvConfig(**kw))
    opts = dict(opts)
    if opts.pop("obstacle", False):
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[0.1, 1.0, 1.0], physicsClientId=env.client)
        box = pb.createMultiBody(0, col, basePosition=[1.2, 1.0, 0.0], physicsClientId=env.client)
        env.add_obstacle_bodies([box])
    rng = np.random.default_rng(123)
    out: dict[str, list] = {k: [] for k in KEYS}
    try:
        ep = 0
        obs, info = env.reset(seed=ep, options=dict(opts))
        _record(env, obs, 0.0, False, False, info, None, out)
        k = 0
        while k < N_STEPS:
            if actions is not None:
                a = actions[len(out["action"])]
            elif source == "policy":
                a = policy(obs)
            else:
                a = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float64)
            obs, r, term, trunc, info = env.step(a)
            _record(env, obs, r, term, trunc, info, a, out)
            k += 1
            if term or trunc or k % 100 == 0:
                ep += 1
                obs, info = env.reset(seed=ep, options=dict(opts))
                _record(env, obs, 0.0, False, False, info, None, out)
        if name == "walker_random_actions":  # kinematic replay with perturbations
            obs, info = env.reset(seed=99, options={"task": 2})
            for j in range(40):
                obs, r, _, trunc, info = env.replay_step(joint_offset=0.01 * j, root_offset=(0.002 * j, 0.0, 0.0))
                _record(env, obs, r, False, trunc, info, None, out)
    finally:
        env.close()
    res = {k: np.asarray(v) for k, v in out.items()}
    for k in SPARSE:
        res[k] = res[k][::STRIDE]
    return res


def record(path: Path = DATA) -> None:
    """Record every scenario: actions from its source, rounded to float32 so that the file holds
    them exactly, then replayed to record what the env computes from them."""
    import torch

    from dishctl.rl.deepmimic import load_actor

    torch.set_num_threads(1)
    policy = load_actor("deepmimic:humanoid3d_walk").act
    data = {}
    for name in SCENARIOS:
        actions = run_scenario(name, policy=policy)["action"].astype(np.float32)
        res = run_scenario(name, actions=actions.astype(np.float64))
        data.update({f"{name}/{k}": v.astype(np.float32) if k in FLOAT32 else v for k, v in res.items()})
        print(f"{name}: {len(res['reward'])} records, {int(res['flags'][:, 0].sum())} terminations")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **data)
    print(f"wrote {path}")


@pytest.fixture(scope="module")
def recorded():
    return np.load(DATA)


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_replayed_actions_give_the_recorded_trajectory(recorded, name):
    res = run_scenario(name, actions=recorded[f"{name}/action"].astype(np.float64))
    for k, v in res.items():
        if k == "action":
            continue
        ref = recorded[f"{name}/{k}"].astype(v.dtype)
        assert v.shape == ref.shape, f"{name}/{k}: {v.shape} records, {ref.shape} recorded"
        if k == "flags":
            steps = np.flatnonzero((v != ref).any(axis=1))
            assert steps.size == 0, f"{name}: termination / truncation / fall / collision flags differ at records {steps[:5]}"
        else:
            d = np.abs(v - ref).max(axis=tuple(range(1, v.ndim))) if v.ndim > 1 else np.abs(v - ref)
            first = int(np.argmax(d > TOL[k]))
            assert d.max() <= TOL[k], f"{name}/{k}: differs by {d.max():.1e} (> {TOL[k]:g}), first at record {first}"


if __name__ == "__main__":
    record()
