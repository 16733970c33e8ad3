"""DeepMimic's walk policy, converted to torch, run in pybullet's own DeepMimic port.

This is the reference half of the side-by-side with `dishctl play`: if the converted policy walks
here (DeepMimic's walk: ~17 m in 20 s, mean reward ~0.6), the checkpoint reader and the conversion
are right, and a failure in our environment is the environment's.

The port lives in ``pybullet_envs.deep_mimic``; ``pybullet_envs/__init__.py`` imports the old `gym`,
so the port is imported in isolation: a stub ``pybullet_envs`` package whose ``__path__`` points at
the real folder is put in ``sys.modules`` first, so the real ``__init__`` never runs.

    PYTHONPATH=. .venv/bin/python benchmarks/deepmimic_walk_port.py --episodes 10 --seconds 20

Episodes start at phases seeded by --seed (the same phases `dishctl play` uses for that seed), run
the port's own loop (a new action whenever the port asks, 1/240 s physics steps), and end at
--seconds of elapsed time or at the port's fall check (`HumanoidStablePD.terminates`).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import json
import math
import sys
import time
import types
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from dishctl.rl.deepmimic import load_actor  # noqa: E402
from dishctl.rl.playback import episode_phases  # noqa: E402


def import_port():
    """(PyBulletDeepMimicEnv module, ArgParser class) without running pybullet_envs/__init__.py."""
    try:  # the ENV engineer's shared helper, if present
        from benchmarks import _pybullet_port  # type: ignore

        if hasattr(_pybullet_port, "import_deep_mimic_env"):
            return _pybullet_port.import_deep_mimic_env(), importlib.import_module("pybullet_utils.arg_parser").ArgParser
    except ImportError:
        pass
    if "pybullet_envs" not in sys.modules:
        import pybullet_data

        real = Path(pybullet_data.__file__).resolve().parents[1] / "pybullet_envs"
        stub = types.ModuleType("pybullet_envs")
        stub.__path__ = [str(real)]
        sys.modules["pybullet_envs"] = stub
    env_mod = importlib.import_module("pybullet_envs.deep_mimic.env.pybullet_deep_mimic_env")
    arg_parser = importlib.import_module("pybullet_utils.arg_parser").ArgParser
    return env_mod, arg_parser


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

        env_mod, ArgParser = import_port()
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

    def episode(
        self, policy, phase: float, seconds: float, fixed_substeps: int | None = None, frames=None, render=None
    ) -> dict:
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
                    if render is not None:
                        frames.append(render(self.p, hum._sim_model))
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


def _line(name: str, r: dict) -> str:
    return (
        f"{name:5s} survived {r['seconds']:5.2f} s  reward {r['mean_reward']:.3f}  "
        f"distance {r['distance']:5.2f} m  yaw rate {math.degrees(r['yaw_rate']):+6.1f} deg/s"
    )


def _summary(name: str, rows: list[dict], seconds: float) -> str:
    full = sum(r["seconds"] >= seconds - 1e-6 for r in rows)
    surv = [r for r in rows if r["seconds"] >= seconds - 1e-6]
    tail = (
        f"; survivors: {np.mean([r['distance'] for r in surv]):.2f} m, reward {np.mean([r['mean_reward'] for r in surv]):.3f}"
        if surv else ""
    )
    return (
        f"{name}: {full}/{len(rows)} episodes survived {seconds:g} s; mean survival "
        f"{np.mean([r['seconds'] for r in rows]):.2f} s, mean reward {np.mean([r['mean_reward'] for r in rows]):.3f}, "
        f"mean distance {np.mean([r['distance'] for r in rows]):.2f} m{tail}"
    )


def main(argv: list[str] | None = None) -> dict[str, list[dict]]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="deepmimic:humanoid3d_walk")
    ap.add_argument("--clip", default="humanoid3d_walk")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--fixed-substeps", type=int, default=None,
        help="exactly this many 1/240 s substeps per action (the port's gym wrapper: 8); "
        "default: the port's own need_new_action timing (8 or 9)",
    )
    ap.add_argument(
        "--ours", action="store_true",
        help="also run the same episodes (same phases) in dishctl's env, with the port's reward formula "
        "and position-only clip looping (reward='deepmimic', loop_heading=False) so rewards compare",
    )
    ap.add_argument("--json", action="store_true", help="print the per-episode dicts as JSON")
    args = ap.parse_args(argv)

    torch.set_num_threads(1)
    actor = load_actor(args.policy)
    runner = PortRunner(args.clip)
    phases = episode_phases(args.seed, args.episodes)
    out: dict[str, list[dict]] = {"port": []}
    wall = time.perf_counter()
    for i, phase in enumerate(phases):
        r = runner.episode(actor.act, float(phase), args.seconds, fixed_substeps=args.fixed_substeps)
        out["port"].append(r)
        if not args.json:
            print(f"episode {i:2d}  phase {r['phase']:.3f}  " + _line("port", r), flush=True)
    wall_port = time.perf_counter() - wall
    if args.ours:
        from dishctl.sim.config import EnvConfig
        from stages.play import run_play

        wall = time.perf_counter()
        cfg = EnvConfig(reward="deepmimic", loop_heading=False)
        out["ours"] = run_play(args.policy, clip=args.clip, episodes=args.episodes, seconds=args.seconds,
                               seed=args.seed, env_config=cfg)
        wall_ours = time.perf_counter() - wall
        if not args.json:
            for i, r in enumerate(out["ours"]):
                print(f"episode {i:2d}  phase {r['phase']:.3f}  " + _line("ours", r), flush=True)
    if args.json:
        print(json.dumps(out, indent=1))
        return out
    steps = sum(r["control_steps"] for r in out["port"])
    print(_summary("port", out["port"], args.seconds) + f"; {steps / wall_port:.0f} control steps/s incl. policy")
    if args.ours:
        steps = sum(r["steps"] for r in out["ours"])
        print(_summary("ours", out["ours"], args.seconds) + f"; {steps / wall_ours:.0f} control steps/s incl. policy")
    return out


if __name__ == "__main__":
    main()
