"""Running a policy on the humanoid for evaluation: episodes, and what they measured.

A *policy function* maps (s (197,), h (n_h,)) to a (36,), the raw DeepMimic action (PD targets).
DeepMimic's converted policies ignore h; DISH's low-level policy pi(a | s, h) uses it. Loaders turn a
policy reference into such a function: the sources of `dishctl.registry.POLICY_SOURCES` that name
a file ('deepmimic:<name>', an imitate checkpoint); imitate artifacts are resolved to their checkpoint
by the stages, which own the artifact store.

Per episode we report what the issue asks for: seconds survived, whether it fell, the mean
imitation reward per control step, the distance walked (net horizontal displacement of the root)
and the mean yaw rate (total unwrapped heading change / time, left turn positive).
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dishctl.errors import ConfigError, NotBuiltError
from dishctl.registry import POLICY_SOURCES, parse_policy

PolicyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (s (197,), h (n_h,)) -> a (36,)

@contextlib.contextmanager
def c_stdout_to_stderr():
    """Send what C code writes to file descriptor 1 to stderr meanwhile.

    pybullet's URDF importer prints its warnings on fd 1 from C, which would corrupt a JSON report on
    stdout; C's stdio buffer is flushed before fd 1 is restored so nothing leaks out later."""
    import ctypes

    try:
        libc_fflush = ctypes.CDLL(None).fflush
    except (OSError, AttributeError):  # no C library to flush: leave stdout alone
        yield
        return
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        libc_fflush(None)
        os.dup2(saved, 1)
        os.close(saved)


def deepmimic_policy(spec: str) -> PolicyFn:
    """A converted DeepMimic checkpoint ('deepmimic:humanoid3d_walk') as a policy function."""
    import torch

    from dishctl.rl.deepmimic import load_actor

    actor = load_actor(spec)

    def act(s: np.ndarray, h: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(s, dtype=np.float32)).reshape(1, -1)
            return actor(x)[0].double().numpy()

    return act


def checkpoint_policy(path: str | Path) -> PolicyFn:
    """The learned actor of an imitate checkpoint file (or a folder holding latest.pt), mean action."""
    from dishctl.rl.checkpoint import load_policy as load_checkpoint_policy

    return load_checkpoint_policy(path).act


def load_policy(spec: str | PolicyFn) -> PolicyFn:
    """A policy function from a spec: a callable passes through; 'deepmimic:<name>' and a checkpoint
    file load through their `POLICY_SOURCES` entry."""
    if callable(spec):
        return spec
    ref = parse_policy(str(spec))
    if ref.source == "artifact":
        raise ConfigError(f"policy {spec!r}: no loader for it (known: {POLICY_SOURCES['deepmimic'].summary}; "
                          f"{POLICY_SOURCES['checkpoint'].summary}; imitate artifacts are resolved by the stages)")
    loader: Callable[[str], PolicyFn] = POLICY_SOURCES.load(ref.source)
    return loader(ref.ref)


def episode_phases(seed: int, episodes: int) -> np.ndarray:
    """The random start phases of `episodes` episodes for `seed` (shared with the port benchmark,
    so both sides of a comparison start from the same phases)."""
    return np.random.default_rng(seed).uniform(0.0, 1.0, size=episodes)


def run_episode(
    env: Any,
    policy: PolicyFn,
    seconds: float,
    seed: int,
    task: int = 0,
    h: np.ndarray | None = None,
    phase: float | None = None,
    on_step: Callable[[Any], None] | None = None,
) -> dict[str, Any]:
    """One episode of at most `seconds` on a `HumanoidImitationEnv`-like env.

    The env is reset with options {'task', 'h', 'phase'} and stepped until it terminates (fall) or
    `seconds` of simulated time have passed (the env's own truncation also ends it).
    `on_step(env)` is called after reset and after every step (for video frames)."""
    options: dict[str, Any] = {"task": int(task), "phase": phase}
    if h is not None:
        options["h"] = np.asarray(h, dtype=np.float64).reshape(-1)
    s, info = env.reset(seed=int(seed), options=options)
    phase0 = float(s[0])  # s[0] is the clip phase
    h_used = np.asarray(info.get("h", options.get("h", np.zeros(1))), dtype=np.float64).reshape(-1)
    pose0 = np.asarray(info["planar_pose"], dtype=np.float64)
    t0 = float(info.get("time", 0.0))
    yaw_prev, yaw_total = pose0[2], 0.0
    rewards: list[float] = []
    fell = False
    t = t0
    pose = pose0
    if on_step is not None:
        on_step(env)
    while t - t0 < seconds - 1e-9:
        a = policy(s, h_used)
        s, r, terminated, truncated, info = env.step(a)
        rewards.append(float(r))
        pose = np.asarray(info["planar_pose"], dtype=np.float64)
        yaw_total += math.remainder(pose[2] - yaw_prev, 2 * math.pi)
        yaw_prev = pose[2]
        t = float(info["time"])
        if on_step is not None:
            on_step(env)
        if terminated or truncated:
            fell = bool(info.get("fell", terminated))
            break
    elapsed = t - t0
    return {
        "task": int(task),
        "h": h_used.tolist() if h_used.size > 1 else float(h_used[0]),
        "phase": phase0,
        "seconds": float(elapsed),
        "fell": fell,
        "mean_reward": float(np.mean(rewards)) if rewards else 0.0,
        "distance": float(np.hypot(*(pose[:2] - pose0[:2]))),
        "yaw_rate": float(yaw_total / elapsed) if elapsed > 0 else 0.0,
        "steps": len(rewards),
    }


def summarise(rows: list[dict[str, Any]], seconds: float) -> dict[str, float]:
    """Survival count and means over episodes."""
    if not rows:
        return {}
    return {
        "episodes": len(rows),
        "survived_full": int(sum(r["seconds"] >= seconds - 1e-6 for r in rows)),
        "mean_seconds": float(np.mean([r["seconds"] for r in rows])),
        "mean_reward": float(np.mean([r["mean_reward"] for r in rows])),
        "mean_distance": float(np.mean([r["distance"] for r in rows])),
        "mean_yaw_rate": float(np.mean([r["yaw_rate"] for r in rows])),
    }


def write_video(frames: list[np.ndarray], path: str | Path, fps: float) -> Path:
    """Write RGB frames (H, W, 3) uint8 to an mp4 (imageio + imageio-ffmpeg, an optional extra)."""
    try:
        import imageio.v2 as imageio
    except ImportError:
        raise NotBuiltError(
            f"--video {path}: writing mp4 needs the optional packages imageio and imageio-ffmpeg "
            "(pip install imageio imageio-ffmpeg)"
        ) from None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=8) as w:
            for f in frames:
                w.append_data(np.ascontiguousarray(f[..., :3], dtype=np.uint8))
    except (ImportError, RuntimeError, ValueError) as e:
        raise NotBuiltError(f"--video {path}: could not write the mp4 ({e}); is imageio-ffmpeg installed?") from None
    return path
