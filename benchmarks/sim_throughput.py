"""Control steps per second, one process: our env vs pybullet's DeepMimic port vs bare stepSimulation.

    PYTHONPATH=. .venv/bin/python benchmarks/sim_throughput.py [--steps 600] [--rounds 3] [--profile]
    /usr/bin/time -v ...   # for the peak RSS

All variants: the humanoid3d_walk clip, 240 Hz physics, 30 Hz control (8 physics steps per control
step), episodes of at most 60 control steps from a reference-state start, actions from DeepMimic's
own walk policy (dishctl.rl.deepmimic; the clip's key-frame poses as PD targets if it is missing),
so the character walks as in training. Only environment time is counted (policy inference is not).
  ours        HumanoidImitationEnv, stable PD every physics step (as the port); the policy's actions
              are recorded here and replayed in `bare*`, which then follow the same trajectory
  ours_pd120  HumanoidImitationEnv with pd_hz=120 (each stable-PD torque held for 2 physics steps)
  port        pybullet_envs.deep_mimic PyBulletDeepMimicEnv stepped as its gym wrapper does
              (the policy closes the loop on the port's own state)
  bare        only the stepSimulation calls of the replay: the ceiling
  bare_spd    stepSimulation + pybullet's C++ stable PD every physics step, no state, reward or
              contact check: the floor of any DeepMimic-faithful env on pybullet
Rounds interleave the variants so that load from other processes hits all of them alike; the
median over rounds is reported, with ratios against `port` and `bare` taken within each round
(median over rounds). Times are process CPU time by default (--clock wall for wall time), so that
other processes on a shared machine move the figures little.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import random
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import pybullet as pb  # noqa: E402

from benchmarks._pybullet_port import make_port_env, port_control_step  # noqa: E402
from dishctl.sim import layout  # noqa: E402
from dishctl.sim.clips import load_clip  # noqa: E402
from dishctl.sim.config import EnvConfig  # noqa: E402
from dishctl.sim.env import HumanoidImitationEnv  # noqa: E402
from dishctl.sim.kinematics import load_humanoid, set_pose  # noqa: E402

CLIP = "humanoid3d_walk"
EPISODE = 60
# Timer for the variants: process CPU time by default (other processes on a shared machine then
# barely move the figures), or wall time (--clock wall).
_clock = time.process_time


def action_table() -> np.ndarray:
    clip = load_clip(CLIP)
    return np.stack([layout.action_from_pose(clip.joints[k]) for k in range(clip.n_frames - 1)])


def make_policy():
    """DeepMimic's walk actor s -> a, or None when the conversion module is not there."""
    try:
        import torch

        from dishctl.rl.deepmimic import load_actor

        torch.set_num_threads(1)
        return load_actor("deepmimic:humanoid3d_walk").act
    except Exception:  # noqa: BLE001 - the benchmark still runs with open-loop actions
        return None


class Ours:
    """Runs the policy in our env and records (phase, actions) per episode for the bare replays."""

    def __init__(self, policy, table, **kw):
        self.env = HumanoidImitationEnv(EnvConfig(clips=[CLIP], task_h=[[0.0]], **kw))
        self.policy, self.table = policy, table
        self.rng = np.random.default_rng(0)
        self.episodes: list[tuple[float, list[np.ndarray]]] = []

    def run(self, n) -> float:
        env, el, k = self.env, 0.0, 0
        self.episodes = []
        while k < n:
            phase = float(self.rng.random())
            t = _clock()
            obs, _ = env.reset(options={"task": 0, "phase": phase})
            el += _clock() - t
            acts = []
            self.episodes.append((phase, acts))
            for j in range(min(EPISODE, n - k)):
                a = self.policy(obs) if self.policy else self.table[j % len(self.table)]
                acts.append(a)
                t = _clock()
                obs, _, term, trunc, _ = env.step(a)
                el += _clock() - t
                k += 1
                if term or trunc:
                    break
        return el


class Port:
    def __init__(self, policy, table):
        random.seed(0)  # the port's RSI uses Python's global RNG
        self.env = make_port_env(CLIP)
        self.policy, self.table = policy, table

    def run(self, n) -> float:
        env, el, k = self.env, 0.0, 0
        while k < n:
            t = _clock()
            env.reset()
            s = env.record_state(0)
            el += _clock() - t
            for j in range(min(EPISODE, n - k)):
                a = self.policy(s) if self.policy else self.table[j % len(self.table)]
                t = _clock()
                _, done = port_control_step(env, a, substeps=8)
                s = env.record_state(0)
                el += _clock() - t
                k += 1
                if done:
                    break
        return el


class Bare:
    """A scene built exactly like ours, replaying `ours`' episodes (same start states and actions,
    so the same trajectories); returns (time in stepSimulation, time in stepSimulation + stable PD)."""

    def __init__(self):
        import math

        import pybullet_data

        from dishctl.sim.kinematics import ReferenceMotion

        c = self.client = pb.connect(pb.DIRECT)
        pb.setGravity(0, -9.8, 0, physicsClientId=c)
        pb.setPhysicsEngineParameter(numSolverIterations=10, physicsClientId=c)
        pb.setPhysicsEngineParameter(fixedTimeStep=1 / 240, numSubSteps=1, physicsClientId=c)
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        z2y = pb.getQuaternionFromEuler([-math.pi * 0.5, 0, 0])
        plane = pb.loadURDF("plane_implicit.urdf", [0, 0, 0], z2y, useMaximalCoordinates=True, physicsClientId=c)
        pb.changeDynamics(plane, -1, lateralFriction=0.9, physicsClientId=c)
        self.body = load_humanoid(c)
        self.ref = ReferenceMotion(CLIP)
        self.kp, self.kd = layout.KP.tolist(), layout.KD.tolist()
        self.force = [[f] * (3 if d == 4 else 1) for f, d in zip(layout.MAX_FORCE, layout.JOINT_DOFS)]
        self.vel = [[0.0] * (3 if d == 4 else 1) for d in layout.JOINT_DOFS]

    def targets(self, a):
        q, rev = layout.action_to_targets(a)
        t = [None] * 12
        for i, k in enumerate(layout.SPHERICAL):
            t[k] = q[i].tolist()
        for i, k in enumerate(layout.REVOLUTE):
            t[k] = [float(rev[i])]
        return t

    def run(self, episodes) -> tuple[float, float]:
        c, body, J = self.client, self.body, layout.JOINT_INDICES.tolist()
        t_step = t_all = 0.0
        for phase, acts in episodes:
            fr = self.ref.frame(phase * self.ref.cycle_time)
            set_pose(c, body, fr.root_pos, fr.root_orn, fr.joints, fr.root_vel, fr.root_ang_vel, fr.joint_vel)
            for a in acts:
                t0 = _clock()
                tg = self.targets(a)
                for _ in range(8):
                    pb.setJointMotorControlMultiDofArray(
                        body, J, pb.STABLE_PD_CONTROL, targetPositions=tg, targetVelocities=self.vel,
                        forces=self.force, positionGains=self.kp, velocityGains=self.kd, physicsClientId=c,
                    )  # fmt: skip
                    t1 = _clock()
                    pb.stepSimulation(physicsClientId=c)
                    t_step += _clock() - t1
                t_all += _clock() - t0
        self.last_base = pb.getBasePositionAndOrientation(body, physicsClientId=c)[0]
        return t_step, t_all


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=300, help="control steps per variant per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--profile", action="store_true", help="cProfile our env and print where the time goes")
    ap.add_argument("--skip", nargs="*", default=[], help="variants to leave out")
    ap.add_argument("--clock", choices=["cpu", "wall"], default="cpu", help="process CPU time (default) or wall time")
    args = ap.parse_args(argv)
    global _clock
    _clock = time.process_time if args.clock == "cpu" else time.perf_counter

    table = action_table()
    policy = make_policy()
    print("actions:", "DeepMimic walk policy" if policy else "clip key-frame PD targets (open loop)")
    ours = Ours(policy, table)
    runners = {"ours": ours}
    if "ours_pd120" not in args.skip:
        runners["ours_pd120"] = Ours(policy, table, pd_hz=120)
    if "port" not in args.skip:
        runners["port"] = Port(policy, table)
    bare = Bare()
    for r in runners.values():
        r.run(30)  # warm-up (caches, first contacts)
    rates: dict[str, list[float]] = {k: [] for k in [*runners, "bare", "bare_spd"]}
    for _ in range(args.rounds):
        for k, r in runners.items():
            rates[k].append(args.steps / r.run(args.steps))
            if k == "ours":
                t_step, t_all = bare.run(ours.episodes)
                n = sum(len(a) for _, a in ours.episodes)
                rates["bare"].append(n / t_step)
                rates["bare_spd"].append(n / t_all)
    rates = {k: v for k, v in rates.items() if v}
    med = {k: float(np.median(v)) for k, v in rates.items()}
    n_ep = len(ours.episodes)
    print(f"control steps/s ({args.clock} time; median of {args.rounds} rounds x {args.steps} steps in {n_ep} episodes, 8 physics steps each):")
    for k, v in med.items():
        print(f"  {k:12s} {v:8.0f}   rounds: {', '.join(f'{x:.0f}' for x in rates[k])}")
    end = pb.getBasePositionAndOrientation(ours.env.humanoid, physicsClientId=ours.env.client)[0]
    print(f"  (replay check: |ours - bare| final base position = {np.linalg.norm(np.subtract(end, bare.last_base)):.2e} m)")
    # Ratios are taken within each round (the variants of a round ran back to back, under about
    # the same load) and then the median over rounds is reported: steadier than a ratio of medians
    # when other processes come and go.
    def ratio(a, b):
        return float(np.median(np.divide(rates[a], rates[b])))

    for name in ("ours", "ours_pd120"):
        if name not in med:
            continue
        if "port" in med:
            print(f"  {name} / port     = {ratio(name, 'port'):.2f}x")
        print(f"  {name} / bare     = {ratio(name, 'bare'):.0%}")
        print(f"  {name} / bare_spd = {ratio(name, 'bare_spd'):.0%}")
    if "port" in med:
        print(f"  ceiling with stable PD every physics step: bare_spd / port = {ratio('bare_spd', 'port'):.2f}x, "
              f"bare_spd / bare = {ratio('bare_spd', 'bare'):.0%}")
    if args.profile and "ours" in runners:
        pr = cProfile.Profile()
        pr.enable()
        ours.run(args.steps)
        pr.disable()
        buf = io.StringIO()
        pstats.Stats(pr, stream=buf).sort_stats("tottime").print_stats(15)
        print(buf.getvalue())


if __name__ == "__main__":
    main()
