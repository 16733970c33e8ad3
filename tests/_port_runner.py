"""pybullet's own DeepMimic port driven episode by episode, for the tests that compare the converted
walk policy and our env with it (tests/test_policy_port.py, tests/test_policy_play.py).

    port = PortRunner("humanoid3d_walk")
    r = port.episode(actor.act, phase=0.1, seconds=3.0)   # {"fell", "seconds", "distance", ...}

The port is imported without pybullet_envs/__init__.py (benchmarks/_pybullet_port.py says why).
"""

from __future__ import annotations

import contextlib
import importlib
import io
import math
from pathlib import Path

import numpy as np

from benchmarks._pybullet_port import import_deep_mimic_env


def planar_pose(p, body) -> tuple[float, float, float]:
    """(X, Y, yaw) of the root: X = x, Y = -z, yaw = heading about +y (left turn positive)."""
    pos, orn = p.getBasePositionAndOrientation(body)
    m = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
    fwd = m[:, 0]  # the root's x axis in the world
    return pos[0], -pos[2], math.atan2(-fwd[2], fwd[0])


class PortRunner:
    """One port environment, reused across episodes (loading it prints and takes ~1 s)."""

    def __init__(self, clip: str = "humanoid3d_walk", time_step: float = 1.0 / 240.0):
        import pybullet_data

        env_mod = import_deep_mimic_env()
        ArgParser = importlib.import_module("pybullet_utils.arg_parser").ArgParser
        parser = ArgParser()
        parser.load_file(str(Path(pybullet_data.getDataPath()) / "args" / "run_humanoid3d_walk_args.txt"))
        clip_rel = clip if clip.endswith(".txt") else f"{clip}.txt"
        parser._table["motion_file"] = [f"data/motions/{clip_rel}"]
        with contextlib.redirect_stdout(io.StringIO()):  # the port prints while loading
            self.env = env_mod.PyBulletDeepMimicEnv(
                parser, enable_draw=False, time_step=time_step, init_strategy=env_mod.InitializationStrategy.START
            )
        self.time_step = time_step
        self.humanoid = self.env._humanoid
        self.p = self.env._pybullet_client

    def reset(self, phase: float) -> None:
        """The port's own reset, with the phase chosen by us instead of Python's global RNG."""
        env, hum = self.env, self.humanoid
        env.reset()
        t0 = phase * hum.getCycleTime()
        env.t = t0
        hum.setSimTime(t0)
        hum.resetPose()
        hum.resetPose()
        env.needs_update_time = t0 - 1
        env.desiredPose = None

    def episode(self, policy, phase: float, seconds: float, fixed_substeps: int | None = None) -> dict:
        """Run one episode from `phase`. fixed_substeps=None follows the port's own action timing
        (`need_new_action`: a new action once 1/30 s has elapsed, which with float time gives 8 or 9
        substeps of 1/240 s); an integer n gives exactly n substeps per action, as the port's gym
        wrapper does."""
        env, hum = self.env, self.humanoid
        self.reset(phase)
        t0 = env.t
        X0, Y0, yaw0 = planar_pose(self.p, hum._sim_model)
        yaw_prev, yaw_total = yaw0, 0.0
        rewards = []
        fell = False
        n_sub = 0
        first = True
        while env.t - t0 < seconds - 1e-9:
            if (n_sub % fixed_substeps == 0) if fixed_substeps else env.need_new_action(0):
                if not first:
                    rewards.append(env.calc_reward(0))  # reward of the interval just ended, as rl_agent
                first = False
                s = env.record_state(0)
                env.set_action(0, policy(s))
            env.update(self.time_step)
            n_sub += 1
            _, _, yaw = planar_pose(self.p, hum._sim_model)
            yaw_total += math.remainder(yaw - yaw_prev, 2 * math.pi)
            yaw_prev = yaw
            if hum.terminates():
                fell = True
                break
        X, Y, _ = planar_pose(self.p, hum._sim_model)
        elapsed = env.t - t0
        return {
            "phase": float(phase),
            "seconds": float(elapsed),
            "fell": fell,
            "mean_reward": float(np.mean(rewards)) if rewards else 0.0,
            "distance": float(math.hypot(X - X0, Y - Y0)),
            "yaw_rate": float(yaw_total / max(elapsed, 1e-9)),
            "control_steps": len(rewards) + 1,
            "substeps": n_sub,
        }
