"""Regression check for speed work on dishctl.sim: the env must produce the same trajectories.

    PYTHONPATH=. .venv/bin/python benchmarks/sim_trajectory_check.py save  REF.npz   # before a change
    PYTHONPATH=. .venv/bin/python benchmarks/sim_trajectory_check.py check REF.npz   # after it

`save` runs a fixed set of scenarios (DeepMimic's walk policy in closed loop, seeded random actions
that make the humanoid fall, both reward formulas and end-effector frames, an obstacle, kinematic
replay with perturbations, planar-pose resets) and stores every step's observation, reward, flags
and info entries together with the actions used. `check` replays the stored actions open loop
(so the physics sees the same inputs even if an observation differs in its last float32 bit) and
reports the largest difference per quantity; it also reruns the policy in closed loop. Exit status
1 if anything differs by more than the tolerances (obs 1e-6 abs — they are float32 —, float64
quantities 1e-9, flags exactly).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import pybullet as pb  # noqa: E402

from dishctl.sim.config import EnvConfig  # noqa: E402
from dishctl.sim.env import HumanoidImitationEnv  # noqa: E402

N_STEPS = 300


def _policy():
    import torch

    from dishctl.rl.deepmimic import load_actor

    torch.set_num_threads(1)
    return load_actor("deepmimic:humanoid3d_walk").act


SCENARIOS = {
    # name: (config kwargs, action source, reset options per episode)
    "walk_policy_dish": (dict(clips=["humanoid3d_walk"], task_h=[[0.0]]), "policy", {}),
    "walk_policy_deepmimic_reward": (dict(clips=["humanoid3d_walk"], task_h=[[0.0]], reward="deepmimic"), "policy", {}),
    "walk_policy_ee_world": (dict(clips=["humanoid3d_walk"], task_h=[[0.0]], ee_frame="world"), "policy", {}),
    "walker_tasks_policy": (dict(), "policy", {"planar_pose": (1.0, -2.0, 0.7)}),
    "walker_random_actions": (dict(), "random", {}),
    "walk_policy_pd120": (dict(clips=["humanoid3d_walk"], task_h=[[0.0]], pd_hz=120), "policy", {}),
    "obstacle": (dict(clips=["humanoid3d_walk"], task_h=[[0.0]], terminate_on_collision=True), "policy", {"obstacle": True}),
}


def _record(env, obs, r, term, trunc, info, a, out):
    out["obs"].append(np.asarray(obs, dtype=np.float64))
    out["reward"].append(float(r))
    out["flags"].append([bool(term), bool(trunc), bool(info["fell"]), bool(info["collision"])])
    out["features"].append(np.asarray(info["features"], dtype=np.float64))
    out["planar_pose"].append(np.asarray(info["planar_pose"], dtype=np.float64))
    out["terms"].append([info["reward_terms"][k] for k in ("root", "pose", "vel", "ee", "com")])
    out["misc"].append([info["time"], info["phase"], float(info["task"]), *np.asarray(info["h"], float)])
    pos, orn = pb.getBasePositionAndOrientation(env.humanoid, physicsClientId=env.client)
    js = pb.getJointStatesMultiDof(env.humanoid, list(range(15)), physicsClientId=env.client)
    phys = list(pos) + list(orn) + [x for j in js for x in j[0]] + [x for j in js for x in j[1]]
    out["physics"].append(np.array(phys))
    out["action"].append(np.zeros(36) if a is None else np.asarray(a, dtype=np.float64))


def run_scenario(name, actions=None, policy=None):
    """Run one scenario; with `actions` (n, 36) replay them, else use the scenario's source."""
    kw, source, opts = SCENARIOS[name]
    env = HumanoidImitationEnv(EnvConfig(**kw))
    opts = dict(opts)
    if opts.pop("obstacle", False):
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[0.1, 1.0, 1.0], physicsClientId=env.client)
        box = pb.createMultiBody(0, col, basePosition=[1.2, 1.0, 0.0], physicsClientId=env.client)
        env.add_obstacle_bodies([box])
    rng = np.random.default_rng(123)
    out = {k: [] for k in ("obs", "reward", "flags", "features", "planar_pose", "terms", "misc", "physics", "action")}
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
        if term or trunc or (k % 100 == 0):
            ep += 1
            obs, info = env.reset(seed=ep, options=dict(opts))
            _record(env, obs, 0.0, False, False, info, None, out)
    # kinematic replay with perturbations
    if name == "walker_random_actions":
        obs, info = env.reset(seed=99, options={"task": 2})
        for j in range(40):
            obs, r, _, trunc, info = env.replay_step(joint_offset=0.01 * j, root_offset=(0.002 * j, 0.0, 0.0))
            _record(env, obs, r, False, trunc, info, None, out)
    env.close()
    return {k: np.asarray(v) for k, v in out.items()}


TOL = {"obs": 1e-6, "features": 1e-6, "reward": 1e-9, "terms": 1e-9, "planar_pose": 1e-9, "misc": 1e-12, "physics": 1e-9}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2 or argv[0] not in ("save", "check"):
        print(__doc__)
        return 2
    mode, path = argv
    policy = _policy()
    if mode == "save":
        data = {}
        for name in SCENARIOS:
            res = run_scenario(name, policy=policy)
            for k, v in res.items():
                data[f"{name}/{k}"] = v
            print(f"{name}: {len(res['reward'])} records, {int(res['flags'][:, 0].sum())} terminations")
        np.savez(path, **data)
        return 0
    ref = np.load(path)
    ok = True
    for name in SCENARIOS:
        for loop in ("open", "closed"):
            if loop == "open":
                res = run_scenario(name, actions=ref[f"{name}/action"], policy=policy)
            else:
                res = run_scenario(name, policy=policy)
            diffs = []
            for k, v in res.items():
                r = ref[f"{name}/{k}"]
                if r.shape != v.shape:
                    diffs.append(f"{k}: shape {v.shape} != {r.shape}")
                    ok = False
                    continue
                if k == "flags":
                    bad = int(np.sum(r != v))
                    if bad:
                        ok = False
                    diffs.append(f"flags {bad} differ")
                elif k != "action":
                    d = float(np.max(np.abs(r - v))) if v.size else 0.0
                    if d > TOL[k]:
                        ok = False
                    diffs.append(f"{k} {d:.1e}")
            print(f"{name:30s} {loop:6s} " + ", ".join(diffs))
    print("IDENTICAL within tolerances" if ok else "DIFFERENCES ABOVE TOLERANCE")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
