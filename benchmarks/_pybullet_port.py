"""Import pybullet's own DeepMimic port (`pybullet_envs.deep_mimic`) without its package __init__.

`pybullet_envs/__init__.py` registers gym environments with the *old* `gym` API and fails with
current gym or without it. The port's modules themselves only need pybullet, pybullet_utils and
numpy, so a stub `pybullet_envs` package whose `__path__` points at the real folder is put into
`sys.modules` first; `import pybullet_envs.deep_mimic...` then finds the real submodules and the
real `__init__` never runs. Benchmarks and side-by-side checks only — package code must not do this.

    from benchmarks._pybullet_port import make_port_env, port_control_step
    env = make_port_env("humanoid3d_walk")        # PyBulletDeepMimicEnv, RSI at a random phase
    s = env.record_state(0)
    r, done = port_control_step(env, action, substeps=8)
"""

from __future__ import annotations

import contextlib
import importlib
import io
import sys
import types
from pathlib import Path


def _install_stub() -> None:
    mod = sys.modules.get("pybullet_envs")
    if mod is not None and getattr(mod, "__path__", None):
        return
    import pybullet_data

    real = Path(pybullet_data.__file__).resolve().parents[1] / "pybullet_envs"
    stub = types.ModuleType("pybullet_envs")
    stub.__path__ = [str(real)]
    sys.modules["pybullet_envs"] = stub


def import_deep_mimic_env():
    """The module `pybullet_envs.deep_mimic.env.pybullet_deep_mimic_env` (PyBulletDeepMimicEnv,
    InitializationStrategy)."""
    _install_stub()
    return importlib.import_module("pybullet_envs.deep_mimic.env.pybullet_deep_mimic_env")


def import_port_module(name: str):
    """Any module of the port, e.g. 'deep_mimic.env.humanoid_stable_pd'."""
    _install_stub()
    return importlib.import_module(f"pybullet_envs.{name}")


def make_port_env(clip: str = "humanoid3d_walk", time_step: float = 1.0 / 240.0, random_init: bool = True):
    """pybullet's PyBulletDeepMimicEnv for a clip under pybullet_data/data/motions (its own RSI
    draws the phase from Python's global `random`), with the walk args file (fall bodies etc.)."""
    import pybullet_data

    env_mod = import_deep_mimic_env()
    ArgParser = importlib.import_module("pybullet_utils.arg_parser").ArgParser
    parser = ArgParser()
    parser.load_file(str(Path(pybullet_data.getDataPath()) / "args" / "train_humanoid3d_walk_args.txt"))
    clip_rel = clip if clip.endswith(".txt") else f"{clip}.txt"
    parser._table["motion_file"] = [f"data/motions/{clip_rel}"]
    strategy = env_mod.InitializationStrategy.RANDOM if random_init else env_mod.InitializationStrategy.START
    with contextlib.redirect_stdout(io.StringIO()):  # the port prints while loading
        return env_mod.PyBulletDeepMimicEnv(parser, enable_draw=False, time_step=time_step, init_strategy=strategy)


def port_control_step(env, action, substeps: int = 8, time_step: float = 1.0 / 240.0) -> tuple[float, bool]:
    """One control step the way the port's gym wrapper does it (deep_mimic/gym_env): set the action,
    `substeps` physics updates (each re-poses the kinematic character, applies stable PD and steps),
    then the reward and the fall / time-limit check. Returns (reward, done)."""
    env.set_action(0, action)
    for _ in range(substeps):
        env.update(time_step)
    return env.calc_reward(0), env.is_episode_end()
